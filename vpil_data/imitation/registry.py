"""The training methods of ``vpil train``, one :class:`~vpil_data.imitation.method.Method` record each.

The stage, the API, sweeps, reports and the demo ask this registry what a method reads,
what must exist before it, which settings it fingerprints and how it builds its reward;
no other file compares a method's name. A new method is one module with its build and one
:func:`register` call (docs/architecture.md, "Adding a method").
"""

from __future__ import annotations

from vpil_data.errors import InputError
from vpil_data.imitation import airl, bc, cail, noise_ranking, objectives, preferences, ssrr
from vpil_data.imitation.discriminator import on_demonstrations
from vpil_data.imitation.method import (ESTIMATED, EXPERT_TIER, GAMMA_MINUS, GAMMA_PLUS, GIVEN, QUALITY_LABELS, Batch,
                                        Method)
from vpil_data.kinds import Transitions

_METHODS: dict[str, Method] = {}

NOISY_ALPHA = "compiler"
"""Figure 4's method: trained given α + ε beside itself given α (the paper's COMPILER)."""


def register(method: Method) -> Method:
    """Add ``method`` to the registry (its name must be new); returns it."""
    if method.name in _METHODS:
        raise InputError(f"a method named {method.name!r} is registered already")
    if method.starts_from is not None and method.starts_from not in _METHODS:
        raise InputError(f"method {method.name} starts from {method.starts_from!r}, which is not registered")
    _METHODS[method.name] = method
    return method


def unregister(name: str) -> None:
    """Remove a registered method (for tests that register a toy one)."""
    _METHODS.pop(name, None)


def get(name: str) -> Method:
    """The record of method ``name``, or a one-line error naming the choices."""
    try:
        return _METHODS[name]
    except KeyError:
        raise InputError(f"unknown method {name!r}: choose from {', '.join(_METHODS)}") from None


def names() -> tuple[str, ...]:
    """Every registered method's name, in registration order."""
    return tuple(_METHODS)


def methods() -> tuple[Method, ...]:
    return tuple(_METHODS.values())


# -- vpil's own methods ----------------------------------------------------------------------------

GAMMA = frozenset({GAMMA_PLUS, GAMMA_MINUS})


def _gamma_both(batch: Batch) -> dict[str, Transitions]:
    return {objectives.GAMMA_PLUS: batch.data.plus, objectives.GAMMA_MINUS: batch.data.minus}


def _expert_tier(batch: Batch) -> dict[str, Transitions]:
    """As many of the pool's expert-tier episodes as Γ+ has trajectories, drawn by the seed."""
    return {objectives.EXPERT: batch.data.expert_episodes(batch.data.plus_count, batch.config.seed)}


def _compiler(form: str, alpha: float | None) -> objectives.Objective:
    return objectives.compiler(alpha) if form == "paper" else objectives.compiler_reference(alpha)


_COMPILER = dict(reads=GAMMA, build=on_demonstrations(_gamma_both), objective=_compiler,
                 objectives=("paper", "reference"))
_LEARNED = dict(reads=GAMMA, reward_option=False, learned_reward=True, sampling="transition")

register(Method("compiler", "COMPILER: eq. 8 with α known (default: the α the annotation was simulated with)",
                alpha=GIVEN, **_COMPILER))
register(Method("compiler-e", "COMPILER-E: eq. 8 with α̂ from an alpha-estimate of the annotation (BBE by default)",
                alpha=ESTIMATED, **_COMPILER))
register(Method("compiler-e-km", "COMPILER-E with α̂ from the kernel-mean estimator (the paper's second row)",
                alpha=ESTIMATED, estimators=("km1", "km2"), **_COMPILER))
register(Method("gail", "GAIL with Γ+ as the demonstrations (the paper's main baseline)", reads=GAMMA,
                build=on_demonstrations(_gamma_both), objective=lambda form, alpha: objectives.gail(objectives.GAMMA_PLUS)))
register(Method("gail-expert", "GAIL on as many expert-tier episodes as Γ+ has trajectories: the skyline",
                reads=frozenset({GAMMA_PLUS, EXPERT_TIER}), build=on_demonstrations(_expert_tier),
                objective=lambda form, alpha: objectives.gail(objectives.EXPERT), trains_alone=True, skyline=True))
register(Method("airl", "AIRL on Γ+: the disentangled discriminator exp f / (exp f + π), reward f − log π",
                reads=GAMMA, build=airl.build, objective=lambda form, alpha: objectives.airl(), settings=("airl",)))
register(Method("cail", "CAIL on Γ+ and Γ−, with 5 % of their trajectories labelled with their true return",
                reads=GAMMA | {QUALITY_LABELS}, build=cail.build, objective=lambda form, alpha: objectives.cail(),
                settings=("airl", "cail")))
register(Method("bc", "behaviour cloning on Γ+", reads=frozenset({GAMMA_PLUS}), build=bc.build, takes_env_steps=False))
register(Method("trex", "T-REX: a reward learned from every Γ+ trajectory ranked above every Γ− one, then PPO",
                build=preferences.build_trex, settings=("preference",), **_LEARNED))
register(Method("drex", "D-REX: a clone of Γ+ rolled out at injected noise, ranked by it, T-REX, then PPO",
                build=noise_ranking.build_drex, settings=("preference", "noise_ranking"), **_LEARNED))
register(Method("ssrr", "SSRR: a reward regressed onto the noise-performance curve of an AIRL run, then PPO",
                build=ssrr.build, starts_from="airl", settings=("preference", "noise_ranking", "airl", "initial_reward"),
                **_LEARNED))
