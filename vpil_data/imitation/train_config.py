"""The settings of ``vpil train`` (:class:`TrainConfig`), checked against the method's record
before any work: what each method reads and accepts is in :mod:`vpil_data.imitation.registry`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vpil_data.errors import InputError
from vpil_data.imitation import registry
from vpil_data.imitation.adversarial import AdversarialConfig
from vpil_data.imitation.airl import AIRLConfig
from vpil_data.imitation.bc import BCConfig
from vpil_data.imitation.cail import CAILConfig
from vpil_data.imitation.method import ESTIMATED, GIVEN
from vpil_data.imitation.noise_ranking import NoiseRankingConfig
from vpil_data.imitation.preferences import PreferenceConfig

OPTIONAL_SETTINGS = ("preference", "noise_ranking", "airl", "initial_reward", "cail")
"""Settings that only some methods read (each record names its own); the others'
fingerprints leave them out, so a new method's settings never move an existing artifact."""
OBJECTIVES = ("paper", "reference")


def _listed(names: list[str]) -> str:
    return " and ".join(names) if len(names) < 3 else f"{', '.join(names[:-1])} and {names[-1]}"


@dataclass(frozen=True)
class TrainConfig:
    """Settings of ``vpil train``.

    Attributes:
        annotation: annotation ref: the Γ+ and Γ− to learn from.
        method: a registered method (``vpil train --help`` lists them; each one's record in
            :mod:`vpil_data.imitation.registry` says what it reads and builds): ``compiler``
            (α known), ``compiler-e`` (α estimated: the pair count on pairwise annotations, BBE
            otherwise), ``compiler-e-km`` (by KM1),
            ``gail`` (Γ+ as the demonstrations), ``gail-expert`` (the skyline: as many of the
            pool's expert-tier episodes as Γ+ has trajectories), ``airl``, ``cail`` (with 5 %
            labels), ``bc``, ``trex``, ``drex`` or ``ssrr`` (from an AIRL run).
        env_id: when given, must be the annotation's env (a guard against mix-ups).
        alpha: α for ``compiler`` (default: the annotation's configured α).
        alpha_estimate: ref of an ``alpha-estimate`` of the annotation, for ``compiler-e``
            (``compiler-e-km``: one made with a kernel-mean estimator).
        alpha_protocol: the ``estimate-alpha`` protocol (``measured`` or ``paper``) that
            :func:`vpil_data.api.train` estimates α with when ``alpha_estimate`` is not
            given; ignored with ``alpha_estimate``.
        accept_flagged_alpha: train on an α̂ that its estimate calls a guess (clipped, or Γ±
            barely separated); without it such an estimate is refused. A permission, not a
            setting: it is in no manifest or fingerprint, since it changes whether a run starts,
            not what it computes.
        objective: ``paper`` (eq. 8) or ``reference`` (the authors' coded loss).
        steps: env-step budget (not used by ``bc``, which takes no env steps).
        eval_every: env steps between deterministic evaluations.
        eval_episodes: episodes per deterministic evaluation (on fixed seeds apart from training's).
        checkpoint_every: env steps between resumable checkpoints.
        adversarial: the PPO learner and discriminator of the adversarial methods (the PPO
            learner alone for ``trex`` and ``drex``).
        bc: behaviour cloning settings (``bc``, and ``drex``'s clone).
        preference: T-REX reward learning (``trex``, ``drex``).
        noise_ranking: D-REX's noise schedule (``drex``).
        airl: AIRL's own settings (``airl``, and the AIRL run ``ssrr`` starts from).
        initial_reward: ref of the ``airl`` policy of this annotation that ``ssrr`` starts from.
        cail: CAIL's labels and confidence step (``cail``).
        seed: seeds the learner, the discriminator and the evaluation seeds.
        name: the artifact's name (default: the annotation's name ending in ``-<method>``).
    """

    annotation: str
    method: str = field(default="compiler-e", metadata={"choices": registry.names})
    env_id: str | None = None
    alpha: float | None = None
    alpha_estimate: str | None = None
    alpha_protocol: str = "measured"
    accept_flagged_alpha: bool = False
    objective: str = field(default="paper", metadata={"choices": OBJECTIVES})
    steps: int = 1_000_000
    eval_every: int = 50_000
    eval_episodes: int = 10
    checkpoint_every: int = 100_000
    adversarial: AdversarialConfig = field(default_factory=AdversarialConfig)
    bc: BCConfig = field(default_factory=BCConfig)
    preference: PreferenceConfig = field(default_factory=PreferenceConfig)
    noise_ranking: NoiseRankingConfig = field(default_factory=NoiseRankingConfig)
    airl: AIRLConfig = field(default_factory=AIRLConfig)
    initial_reward: str | None = None
    cail: CAILConfig = field(default_factory=CAILConfig)
    seed: int = 0
    name: str | None = None

    def validate(self) -> None:
        method = registry.get(self.method)
        which = lambda wanted: _listed([m.name for m in registry.methods() if wanted(m)])  # noqa: E731
        if self.objective not in OBJECTIVES:
            raise InputError(f"unknown objective {self.objective!r}: choose from {', '.join(OBJECTIVES)}")
        if self.objective not in method.objectives:
            raise InputError(f"--objective {self.objective} applies to {which(lambda m: self.objective in m.objectives)} only")
        if self.alpha is not None and method.alpha != GIVEN:
            raise InputError(f"--alpha applies to --method {which(lambda m: m.alpha == GIVEN)} only "
                             f"({which(lambda m: m.alpha == ESTIMATED)} estimate it)")
        if self.alpha is not None and not 0 < self.alpha <= 1:
            raise InputError(f"--alpha must be in (0, 1], got {self.alpha}")
        if not method.reward_option and self.adversarial.reward is not None:
            raise InputError(f"--reward applies to the discriminator's reward; {self.method} trains on its learned one")
        if self.initial_reward is not None and method.starts_from is None:
            raise InputError(f"--initial-reward applies to --method {which(lambda m: m.starts_from)} only")
        if self.alpha_estimate is not None and method.alpha != ESTIMATED:
            raise InputError(f"--alpha-estimate applies to --method {which(lambda m: m.alpha == ESTIMATED)} only")
        if min(self.steps, self.eval_every, self.eval_episodes, self.checkpoint_every) < 1:
            raise InputError("steps, eval-every, eval-episodes and checkpoint-every must be positive")
        if self.seed < 0:
            raise InputError(f"--seed must be non-negative, got {self.seed}")
        if not set(method.settings) <= set(OPTIONAL_SETTINGS):
            raise InputError(f"method {self.method} names settings a train config does not have optionally: "
                             f"{', '.join(sorted(set(method.settings) - set(OPTIONAL_SETTINGS)))}")
        for settings in (self.adversarial, self.bc, self.preference, self.noise_ranking, self.cail, self.airl):
            settings.validate()
