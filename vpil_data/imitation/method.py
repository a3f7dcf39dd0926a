"""What a training method is: one :class:`Method` record, the :class:`Batch` it builds from,
and what its build gives back (:class:`Online` for a reward source that PPO trains on,
:class:`Offline` for policies learned without env steps).

A method declares what it reads (:data:`READS`), and the :class:`MethodData` it is given
holds it to that: the pool's expert tier and the episodes' true returns are ground truth,
and a method that has not declared them cannot read them. The records of vpil's own
methods, and :func:`~vpil_data.imitation.registry.register` for new ones, are in
:mod:`vpil_data.imitation.registry`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Callable, Sequence

import numpy as np

from vpil_data.envs.spec import EnvInfo, EnvSpec
from vpil_data.errors import InputError
from vpil_data.imitation.objectives import GAMMA_MINUS, GAMMA_PLUS, Objective
from vpil_data.kinds import Annotation, Gamma, Policy, Transitions

EXPERT_TIER = "expert_tier"  # ground truth: which pool episodes the expert made
QUALITY_LABELS = "quality_labels"  # ground truth: episodes' true returns (CAIL's labelled few)
READS = (GAMMA_PLUS, GAMMA_MINUS, EXPERT_TIER, QUALITY_LABELS)
GIVEN, ESTIMATED = "given", "estimated"  # where a method's α comes from


class MethodData:
    """The annotation's data as one method may read it (its :attr:`Method.reads`).

    Γ+ and Γ− are read once and shared; the expert tier and true returns come from the pool
    only for a method that declared them, and only what it asks for.
    """

    def __init__(self, annotation: Annotation, reads: frozenset[str], method: str) -> None:
        self._annotation, self._reads, self._method = annotation, reads, method

    def _check(self, what: str) -> None:
        if what not in self._reads:
            raise InputError(f"method {self._method} reads {what}, which its record does not declare")

    @cached_property
    def _gamma(self) -> Gamma:
        return self._annotation.gamma()

    @property
    def gamma(self) -> Gamma:
        """Γ+ and Γ−, their transitions and episode ids."""
        self._check(GAMMA_PLUS)
        self._check(GAMMA_MINUS)
        return self._gamma

    @property
    def plus(self) -> Transitions:
        self._check(GAMMA_PLUS)
        return self._gamma.plus

    @property
    def minus(self) -> Transitions:
        self._check(GAMMA_MINUS)
        return self._gamma.minus

    @property
    def plus_count(self) -> int:
        """How many trajectories Γ+ holds (an episode drawn twice counts twice)."""
        self._check(GAMMA_PLUS)
        return len(self._gamma.plus_episodes)

    def expert_episodes(self, count: int, seed: int) -> Transitions:
        """``count`` episodes of the pool's expert tier (all of them if it has fewer), drawn by ``seed``."""
        self._check(EXPERT_TIER)
        pool = self._annotation.pool()
        ids = pool.expert_ids()
        if not ids:
            raise InputError(f"pool {pool.ref} has no expert tier for {self._method}")
        drawn = np.random.default_rng([seed, 0x5C1]).choice(ids, min(count, len(ids)), replace=False)
        return pool.transitions(sorted(drawn.tolist()))

    def episode_returns(self, episode_ids: list[int]) -> dict[int, float]:
        """The true return of each of ``episode_ids``: the pool's table read for those alone."""
        self._check(QUALITY_LABELS)
        return self._annotation.pool().episode_returns(episode_ids)


@dataclass
class Batch:
    """The members (one per seed) a method trains together, and everything it builds from.

    ``configs`` are the stage's train configs (one per member, differing in the seed only;
    a method reads the settings its record names, as attributes). ``learner``, for the
    methods that take env steps, is the PPO learner of every member, made before the reward
    source; ``states`` are the members' saved trainer states when a run resumes.
    """

    configs: Sequence[Any]
    info: EnvInfo
    spec: EnvSpec
    data: MethodData
    objectives: list[Objective] | None
    progress: Callable[..., None]
    learner: Any = None
    states: list[dict] | None = None
    starts_from: list[Policy] | None = None  # the prerequisite method's policies, per member

    @property
    def config(self) -> Any:
        """The settings every member shares (all but the seed)."""
        return self.configs[0]

    @property
    def seeds(self) -> list[int]:
        return [c.seed for c in self.configs]


@dataclass
class Online:
    """A reward source for the PPO loop (a discriminator, or a learned reward), and what each
    member's artifact records of how it was built."""

    source: Any  # an imitation.adversarial.RewardSource
    reward_kind: str  # the policy reward it gives by default (a key of objectives.REWARDS, or "learned")
    extras: list[dict[str, Any]]


@dataclass
class Offline:
    """Policies learned without env steps (behaviour cloning), one per member, and each one's record."""

    policies: list[Any]
    extras: list[dict[str, Any]]


@dataclass(frozen=True)
class Method:
    """One training method of ``vpil train``: everything the stage, the API, sweeps, reports
    and the demo need to know about it.

    Attributes:
        name: the ``--method`` value.
        description: one line, for help and docs.
        reads: what of the annotation it reads (:data:`READS`); ground truth only if named.
        build: makes the method's reward source (or its offline policies) from a :class:`Batch`.
        objective: the discriminator's game for ``--objective`` ``paper`` / ``reference`` and
            α (``None``: the method has no discriminator objective).
        objectives: the ``--objective`` values it accepts.
        alpha: ``given`` (α known, ``--alpha``), ``estimated`` (α̂ from an alpha-estimate) or None.
        estimators: the estimators its α̂ may come from, the first the one the API estimates with;
            empty: any, and the API uses the protocol's own.
        starts_from: the method whose policy of the same annotation it starts from (SSRR: AIRL).
        settings: the optional train settings it reads (fields of the stage's config beyond those
            every method has); the others stay out of its fingerprint.
        takes_env_steps: False for a method learned offline (``Offline``).
        trains_alone: its seeds cannot share a reward source (their data differ per seed): each is a part
            of its own, beside the others in one learner.
        skyline: it reads which demonstrations are expert to set a ceiling: reports show it,
            never as the best of a column.
        reward_option: it accepts ``--reward`` (a discriminator's reward form).
        learned_reward: its reward is learned before PPO runs, from rankings (T-REX, D-REX, SSRR).
    """

    name: str
    description: str
    reads: frozenset[str]
    build: Callable[[Batch], Online | Offline]
    objective: Callable[[str, float | None], Objective] | None = None
    objectives: tuple[str, ...] = ("paper",)
    alpha: str | None = None
    estimators: tuple[str, ...] = ()
    starts_from: str | None = None
    settings: tuple[str, ...] = ()
    takes_env_steps: bool = True
    trains_alone: bool = False
    skyline: bool = False
    reward_option: bool = True
    learned_reward: bool = False
    sampling: str | None = field(default=None, repr=False)  # the default sampling when no objective names one

    def make_objective(self, form: str, alpha: float | None) -> Objective | None:
        return self.objective(form, alpha) if self.objective is not None else None

    @property
    def default_sampling(self) -> str | None:
        """How its discriminator draws samples by default (the objective's own; learned rewards: transitions)."""
        objective = self.make_objective("paper", 0.5)
        return objective.sampling if objective is not None else self.sampling
