"""A sweep spec: the grid of a study (envs × α × methods × seeds, Figure 3's estimators,
Figure 4's α noise), read from TOML into a frozen dataclass.

    name = "small"
    envs = ["Hopper-v5", "HalfCheetah-v5"]
    alphas = [0.1, 0.3]
    methods = ["compiler", "compiler-e", "gail"]
    seeds = [0, 1]
    steps = 50000                  # env steps of each adversarial learner
    episodes = 30                  # pool episodes per demonstrator tier

    [steps_per_env]                # budgets that differ from `steps`
    "HalfCheetah-v5" = 100000

    [figure3]                      # α̂ against α: each estimator, both directions, every α
    estimators = ["bbe", "km1"]
    seeds = 20                     # annotations per α (seeds data_seed, data_seed + 1, ...)
    options = { max_epochs = 30 }  # estimate-alpha settings over the measured protocol (its classifier's too)

    [figure4]                      # COMPILER given α + ε
    alphas = [0.3]
    noise = [-0.1, -0.05, 0.05, 0.1]

    [method_options.compiler-e]    # TrainConfig fields per method
    alpha_protocol = "paper"

    [env_options."Walker2d-v5"]    # TrainConfig fields for every method on one env
    adversarial.discriminator.gradient_penalty = 10.0

    [ppo]                          # PPO settings of every adversarial method (the default preset's otherwise)
    n_envs = 8

    [demonstrators]                # demonstrators refs to use instead of the shipped (or trained) ones
    "Hopper-v5" = "my-hopper@2"

Every field and its default is :class:`SweepSpec`'s; an unknown key is an error that names it.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vpil_data.errors import InputError
from vpil_data.mpe import ESTIMATORS
from vpil_data.rl.ppo import PPOConfig, preset
from vpil_data.imitation.adversarial import AdversarialConfig
from vpil_data.stages.annotate import MODES, AnnotateConfig
from vpil_data.configs import build, check_types
from vpil_data.imitation import registry
from vpil_data.stages.train import TrainConfig
from vpil_data.mpe.algorithm1 import DIRECTIONS
from vpil_data.stages.estimate_alpha import PAIRS, EstimateAlphaConfig, protocol_config

MAX_ESTIMATE_SEEDS = 200
"""Figure 3's annotations per α at most (each an annotation and its estimates)."""

# TrainConfig fields a spec may set per method (the rest the sweep sets itself).
_TRAIN_OPTIONS = {f.name for f in dataclasses.fields(TrainConfig)} - {
    "annotation", "method", "alpha", "alpha_estimate", "steps", "seed", "name", "env_id", "adversarial", "bc"}
# ... and per env: those, and the adversarial learner's (its discriminator, its PPO over [ppo]), which every
# method of an env shares, so an env's comparison stays like with like.
_ENV_OPTIONS = _TRAIN_OPTIONS | {"adversarial"}


@dataclass(frozen=True)
class SweepSpec:
    """The grid of one study.

    Attributes:
        name: the sweep's name in the store (its journal lives in ``<store>/sweeps/<name>/``).
        envs: gymnasium env ids; the paper's four use the shipped demonstrators.
        alphas: expert ratios α of the annotated pools.
        methods: ``vpil train`` methods, each trained at every env and α.
        seeds: training seeds; the seeds of one cell train together (the many-seeds path).
        steps: env steps of each adversarial learner.
        steps_per_env: per-env budgets overriding ``steps``.
        episodes: pool episodes per demonstrator tier.
        n_trajectories: N, the annotated pool size.
        mode: the annotator (``pairwise``, ``expected``, ``expected-split``).
        flip_rate: probability that the annotator gets a distinguishable pair wrong.
        estimators: Figure 3: estimators run at every α: Algorithm 1's mixture-proportion
            estimators (both directions) or ``pairs`` (the pair count).
        estimate_seeds: Figure 3: annotations per α it estimates (``[figure3] seeds``), with
            annotation seeds ``data_seed``, ``data_seed + 1``, …; the first is the one the
            learners train on. The figure shows their mean and spread.
        estimate_options: Figure 3: ``vpil estimate-alpha`` settings for every estimate
            (``[figure3] options``: :func:`~vpil_data.stages.estimate_alpha.protocol_config`
            overrides of the ``measured`` protocol, the classifier's ``hidden``,
            ``max_epochs``, … included); the estimator and both directions are the grid's.
        noise: Figure 4: ε of COMPILER trained with α + ε.
        noise_alphas: the α that Figure 4's runs use (the paper: 0.5); default every α.
        method_options: per method, :class:`TrainConfig` fields (``alpha_protocol``, ``objective``, ...).
        env_options: per env, :class:`TrainConfig` fields for every method of that env, the
            adversarial learner's included (``adversarial.discriminator.gradient_penalty``):
            settings that one env needs (its learners do not converge otherwise) and the others
            do not. A method's own options go on top.
        ppo: :class:`~vpil_data.rl.ppo.PPOConfig` fields over the ``default`` preset, for every
            adversarial method alike.
        demonstrators: per env, the demonstrators ref to use (default: the shipped ones, or
            small PPO ones trained with ``demonstrator_steps`` where none ship).
        eval_points: deterministic evaluations along each training (the learning curves).
        demonstrator_steps: PPO steps of the demonstrators of envs none ship for.
        data_seed: seeds the demonstrators, pools, annotations and Figure 3's estimates.
    """

    name: str
    envs: tuple[str, ...]
    alphas: tuple[float, ...]
    methods: tuple[str, ...] = ("compiler", "compiler-e", "gail", "bc")
    seeds: tuple[int, ...] = (0,)
    steps: int = 1_000_000
    steps_per_env: tuple[tuple[str, int], ...] = ()
    episodes: int = 100
    n_trajectories: int = 100
    mode: str = "pairwise"
    flip_rate: float = 0.0
    estimators: tuple[str, ...] = ()
    estimate_seeds: int = 1
    estimate_options: tuple[tuple[str, Any], ...] = ()
    noise: tuple[float, ...] = ()
    noise_alphas: tuple[float, ...] = ()
    method_options: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = field(default=())
    env_options: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...] = field(default=())
    ppo: tuple[tuple[str, Any], ...] = ()
    demonstrators: tuple[tuple[str, str], ...] = ()
    eval_points: int = 10
    demonstrator_steps: int = 200_000
    data_seed: int = 0

    def steps_for(self, env_id: str) -> int:
        return dict(self.steps_per_env).get(env_id, self.steps)

    def options_for(self, method: str, env_id: str | None = None) -> dict[str, Any]:
        """The TrainConfig fields the spec sets for ``method`` on ``env_id``: the env's, then the method's."""
        return {**dict(dict(self.env_options).get(env_id, ())), **dict(dict(self.method_options).get(method, ()))}

    def estimate_config(self, annotation: str, estimator: str, seed: int) -> EstimateAlphaConfig:
        """The config of one Figure-3 estimate: the measured protocol, both directions, ``estimate_options`` on top."""
        options = {key: tuple(value) if isinstance(value, list) else value for key, value in self.estimate_options}
        return protocol_config("measured", annotation, seed=seed, estimator=estimator, directions=DIRECTIONS, **options)

    def same_grid(self, other: "SweepSpec") -> bool:
        """Whether ``other`` makes the same tasks: equal but for the order of its lists (methods,
        envs, α, seeds, estimators, noise), which orders the report and nothing else."""
        return _unordered(self) == _unordered(other)

    def ppo_config(self) -> PPOConfig:
        """The learners' PPO settings: the default preset with the spec's ``[ppo]`` table on top
        (``[ppo.policy]`` for the network), checked as the CLI checks its options."""
        base = preset("default")
        for key, value in self.ppo:
            if isinstance(value, dict) and not dataclasses.is_dataclass(getattr(base, key, None)):
                raise InputError(f"sweep {self.name}: ppo.{key} is a setting, not a table: give it one value")
        try:
            config = build(PPOConfig, _dotted(dict(self.ppo)), base=base)
            config.validate()
        except TypeError as error:
            raise InputError(f"sweep {self.name}: [ppo]: {error}") from None
        except InputError as error:
            raise InputError(f"sweep {self.name}: {error}") from None
        return config

    @property
    def figure4_alphas(self) -> tuple[float, ...]:
        return self.noise_alphas or self.alphas

    def validate(self) -> None:
        check_name(self.name)
        for what, values in (("envs", self.envs), ("alphas", self.alphas), ("methods", self.methods),
                             ("seeds", self.seeds)):
            if not values:
                raise InputError(f"sweep {self.name}: {what} is empty")
        # α and ε name their tasks as printed (%g): two values that print alike would share a task
        for what, values in (("envs", self.envs), ("alphas", [f"{a:g}" for a in self.alphas]),
                             ("methods", self.methods), ("seeds", self.seeds), ("figure3.estimators", self.estimators),
                             ("figure4.noise", [f"{e:g}" for e in self.noise]),
                             ("figure4.alphas", [f"{a:g}" for a in self.noise_alphas])):
            if len(set(values)) != len(values):
                raise InputError(f"sweep {self.name}: {what} repeats a value: {list(values)}")
        if min(self.seeds) < 0 or min(self.data_seed, 0) < 0:
            raise InputError(f"sweep {self.name}: seeds must be non-negative")
        if not 0 <= self.flip_rate <= 1:
            raise InputError(f"sweep {self.name}: flip_rate must be in [0, 1], got {self.flip_rate}")
        if self.noise and registry.NOISY_ALPHA not in self.methods:
            raise InputError(f"sweep {self.name}: figure4 compares {registry.NOISY_ALPHA} given α + ε with "
                             f"{registry.NOISY_ALPHA} given α: add {registry.NOISY_ALPHA} to methods")
        for alpha in self.alphas:
            if not 0 < alpha < 1:
                raise InputError(f"sweep {self.name}: α must be in (0, 1), got {alpha}")
        for method in self.methods:
            if method not in registry.names():
                raise InputError(f"sweep {self.name}: unknown method {method!r}: choose from {', '.join(registry.names())}")
        figure3_estimators = (PAIRS, *ESTIMATORS)
        for estimator in self.estimators:
            if estimator not in figure3_estimators:
                raise InputError(f"sweep {self.name}: unknown estimator {estimator!r}: choose from "
                                 f"{', '.join(figure3_estimators)}")
        if not 1 <= self.estimate_seeds <= MAX_ESTIMATE_SEEDS:
            raise InputError(f"sweep {self.name}: figure3.seeds must be from 1 to {MAX_ESTIMATE_SEEDS}, "
                             f"got {self.estimate_seeds}")
        taken = sorted(set(dict(self.estimate_options)) & {"estimator", "directions", "annotation", "seed", "protocol"})
        if taken:
            raise InputError(f"sweep {self.name}: figure3.options.{taken[0]} is the grid's to set (figure3.estimators, "
                             "both directions, data_seed)")
        for estimator in self.estimators if self.estimate_options else ():
            try:
                estimate = self.estimate_config("annotation", estimator, self.data_seed)
                check_types(estimate)
                estimate.validate()
            except (InputError, TypeError) as error:
                raise InputError(f"sweep {self.name}: figure3.options: {error}") from None
        if self.mode not in MODES:
            raise InputError(f"sweep {self.name}: unknown mode {self.mode!r}: choose from {', '.join(MODES)}")
        for alpha in self.noise_alphas:
            if alpha not in self.alphas:
                raise InputError(f"sweep {self.name}: figure4 α {alpha} is not among the sweep's alphas")
        for alpha in self.figure4_alphas if self.noise else ():
            for epsilon in self.noise:
                if not 0 < alpha + epsilon <= 1:
                    raise InputError(f"sweep {self.name}: α + ε = {alpha + epsilon:g} is outside (0, 1]")
        for table, pairs in (("steps_per_env", self.steps_per_env), ("demonstrators", self.demonstrators),
                             ("env_options", self.env_options)):
            for env_id, _ in pairs:
                if env_id not in self.envs:
                    raise InputError(f"sweep {self.name}: {table} names {env_id!r}, which is not among envs")
        unknown_ppo = sorted(set(dict(self.ppo)) - {f.name for f in dataclasses.fields(PPOConfig)} - {"policy"})
        if unknown_ppo:
            raise InputError(f"sweep {self.name}: ppo.{unknown_ppo[0]} is not a PPO setting")
        adversarial = AdversarialConfig(ppo=self.ppo_config())
        if min(self.steps, self.episodes, self.n_trajectories, self.eval_points, self.demonstrator_steps,
               *(s for _, s in self.steps_per_env)) < 1:
            raise InputError(f"sweep {self.name}: steps, episodes, n_trajectories and eval_points must be positive")
        for method, options in self.method_options:
            if method not in self.methods:
                raise InputError(f"sweep {self.name}: method_options names {method!r}, which is not among methods")
            for key, _ in options:
                if key.partition(".")[0] not in _TRAIN_OPTIONS:
                    raise InputError(f"sweep {self.name}: method_options.{method}.{key!r} is not a setting a sweep "
                                     f"may change (choose from {', '.join(sorted(_TRAIN_OPTIONS))})")
        for env_id, options in self.env_options:
            for key, _ in options:
                if key.partition(".")[0] not in _ENV_OPTIONS:
                    raise InputError(f"sweep {self.name}: env_options.{env_id}.{key!r} is not a setting a sweep "
                                     f"may change (choose from {', '.join(sorted(_ENV_OPTIONS))})")
        # every cell's stage configs checked now, not after hours of upstream work
        for alpha in self.alphas:
            try:
                annotate = AnnotateConfig("pool", alpha, self.n_trajectories, mode=self.mode, flip_rate=self.flip_rate)
                check_types(annotate)
                annotate.validate()
            except InputError as error:
                raise InputError(f"sweep {self.name}: {error}") from None
        for env_id in self.envs:
            for method in self.methods:
                on_env = f" on {env_id} (env_options)" if env_id in dict(self.env_options) else ""
                try:
                    config = train_config(self, "annotation", method, self.steps, adversarial, env_id)
                    check_types(config)
                    config.validate()
                except TypeError as error:
                    raise InputError(f"sweep {self.name}: method_options.{method}{on_env}: {error}") from None
                except InputError as error:
                    raise InputError(f"sweep {self.name}: {method}{on_env}: {error}") from None

    def to_dict(self) -> dict[str, Any]:  # noqa: D102 - its inverse is from_dict
        data = dataclasses.asdict(self)
        data["steps_per_env"] = dict(self.steps_per_env)
        data["method_options"] = {m: dict(o) for m, o in self.method_options}
        data["env_options"] = {e: dict(o) for e, o in self.env_options}
        data["estimate_options"] = dict(self.estimate_options)
        data["ppo"], data["demonstrators"] = dict(self.ppo), dict(self.demonstrators)
        return data


def _unordered(spec: SweepSpec) -> dict[str, Any]:
    data = spec.to_dict()
    for key in ("envs", "alphas", "methods", "seeds", "estimators", "noise", "noise_alphas"):
        data[key] = sorted(data[key])
    return data


_TOP = {f.name for f in dataclasses.fields(SweepSpec)} - {"estimators", "estimate_seeds", "estimate_options", "noise",
                                                          "noise_alphas"}
NAME_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,100}")
"""A sweep's name: it names a folder of the store (``sweeps/NAME``) and the artifacts' prefixes."""


def check_name(name: str) -> None:
    """A one-line error unless ``name`` is a sweep name (:data:`NAME_PATTERN`)."""
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        shown = name if not isinstance(name, str) or len(name) <= 40 else name[:40] + "…"
        raise InputError(f"sweep name {shown!r}: use 1 to 100 ASCII letters, digits, '-' and '_'")


_TABLES = {"figure3": {"estimators", "seeds", "options"}, "figure4": {"alphas", "noise"}}


def from_dict(data: dict[str, Any], origin: str = "spec") -> SweepSpec:
    """A spec from the TOML's tables (``figure3`` and ``figure4`` as sub-tables)."""
    unknown = sorted(set(data) - _TOP - set(_TABLES))
    if unknown:
        raise InputError(f"{origin}: unknown key {unknown[0]!r} (keys: {', '.join(sorted(_TOP | set(_TABLES)))})")
    for table, keys in _TABLES.items():
        extra = sorted(set(data.get(table, {}) if isinstance(data.get(table, {}), dict) else ()) - keys)
        if extra:
            raise InputError(f"{origin}: unknown key {table}.{extra[0]!r} (keys: {', '.join(sorted(keys))})")
    for key in ("name", "envs", "alphas"):
        if key not in data:
            raise InputError(f"{origin}: the spec needs {key!r}")
    try:
        figure3, figure4 = _table(data.get("figure3", {}), "figure3"), _table(data.get("figure4", {}), "figure4")
        method_options = _table(data.get("method_options", {}), "method_options")
        env_options = _table(data.get("env_options", {}), "env_options")
        spec = SweepSpec(
            name=_string(data["name"], "name"), envs=_strings(data["envs"], "envs"),
            alphas=_floats(data["alphas"], "alphas"),
            **{k: _strings(data[k], k) for k in ("methods",) if k in data},
            **{k: _integers(data[k], k) for k in ("seeds",) if k in data},
            **{k: _integer(data[k], k) for k in ("steps", "episodes", "n_trajectories", "eval_points",
                                                  "demonstrator_steps", "data_seed") if k in data},
            **{k: _string(data[k], k) for k in ("mode",) if k in data},
            **{k: _number(data[k], k) for k in ("flip_rate",) if k in data},
            steps_per_env=tuple(sorted((e, _integer(s, f"steps_per_env.{e}"))
                                       for e, s in _table(data.get("steps_per_env", {}), "steps_per_env").items())),
            estimators=_strings(figure3.get("estimators", []), "figure3.estimators"),
            estimate_seeds=_integer(figure3.get("seeds", 1), "figure3.seeds"),
            estimate_options=tuple(sorted(_table(figure3.get("options", {}), "figure3.options").items())),
            noise=_floats(figure4.get("noise", []), "figure4.noise"),
            noise_alphas=_floats(figure4.get("alphas", []), "figure4.alphas"),
            method_options=tuple(sorted((m, tuple(sorted(_dotted(_table(o, f"method_options.{m}")).items())))
                                        for m, o in method_options.items())),
            env_options=tuple(sorted((e, tuple(sorted(_dotted(_table(o, f"env_options.{e}")).items())))
                                     for e, o in env_options.items())),
            ppo=tuple(sorted(_table(data.get("ppo", {}), "ppo").items())),
            demonstrators=tuple(sorted((e, _string(r, f"demonstrators.{e}"))
                                       for e, r in _table(data.get("demonstrators", {}), "demonstrators").items())),
        )
    except _Malformed as error:
        raise InputError(f"{origin}: {error}") from None
    except (TypeError, ValueError, AttributeError, OverflowError, RecursionError) as error:
        raise InputError(f"{origin}: {type(error).__name__.lower()}: {error}") from None
    spec.validate()
    return spec


def train_config(spec: SweepSpec, annotation: str, method: str, steps: int, adversarial: AdversarialConfig,
                 env_id: str | None = None, **settings: Any) -> TrainConfig:
    """The :class:`TrainConfig` of one method's cells on ``env_id``: the sweep's settings, then the
    env's and the method's options (dotted paths into nested configs) on top."""
    return build(TrainConfig, {"annotation": annotation, "method": method, "steps": steps, "adversarial": adversarial,
                               **settings, **spec.options_for(method, env_id)})


def _dotted(options: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested option tables as dotted field paths (``preference.iterations``), lists as tuples."""
    flat: dict[str, Any] = {}
    for key, value in options.items():
        if isinstance(value, dict):
            flat.update(_dotted(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = tuple(value) if isinstance(value, list) else value
    return flat


def load(path: str | Path) -> SweepSpec:
    """Read a spec file (TOML); bad input raises :class:`InputError` naming the problem."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise InputError(f"sweep spec {path} does not exist") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"sweep spec {path} is not valid TOML: {error}") from None
    except RecursionError:
        raise InputError(f"sweep spec {path} nests its arrays or tables too deeply to read") from None
    except OSError as error:
        raise InputError(f"cannot read the sweep spec {path}: {error.strerror}") from None
    return from_dict(data, str(path))


class _Malformed(ValueError):
    """A spec value of the wrong type: one line, naming the key."""


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:40] + "…"


def _list(value: Any, key: str) -> list:
    if not isinstance(value, list):
        raise _Malformed(f"{key} must be a list, got {_shown(value)}")
    return value


def _table(value: Any, key: str) -> dict:
    if not isinstance(value, dict):
        raise _Malformed(f"{key} must be a table, got {_shown(value)}")
    return value


def _string(value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise _Malformed(f"{key} must be a string, got {_shown(value)}")
    return value


def _integer(value: Any, key: str) -> int:
    """A whole number as TOML writes one: 1.9, "8192" and true are refused, not rounded or parsed."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise _Malformed(f"{key} must be a whole number, got {_shown(value)}")
    return value


def _number(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise _Malformed(f"{key} must be a finite number, got {_shown(value)}")
    return float(value)


def _strings(value: Any, key: str) -> tuple[str, ...]:
    return tuple(_string(v, f"{key}[{i}]") for i, v in enumerate(_list(value, key)))


def _floats(value: Any, key: str) -> tuple[float, ...]:
    return tuple(_number(v, f"{key}[{i}]") for i, v in enumerate(_list(value, key)))


def _integers(value: Any, key: str) -> tuple[int, ...]:
    return tuple(_integer(v, f"{key}[{i}]") for i, v in enumerate(_list(value, key)))


PAPER_STEPS = 40_000_000
"""Env steps the paper ran each method for (section 6.1, "Each method ran 4e7 steps")."""

EXAMPLES: dict[str, dict[str, Any]] = {
    # Runs on a 2-core machine in well under an hour (docs/benchmarks.md, "Sweeps").
    "small": {
        "name": "example-small", "envs": ["Hopper-v5", "HalfCheetah-v5"], "alphas": [0.1, 0.3],
        "methods": ["compiler", "compiler-e", "gail"], "seeds": [0, 1], "steps": 50_000, "episodes": 50,
        "figure3": {"estimators": ["bbe"]},
    },
    # The paper's grid at its budgets (section 6.1: 100 trajectories, five α, five seeds, 4e7 steps a
    # method; Figure 3's BBE and KM; Figure 4's α = 0.5 with noise) over the methods vpil has.
    "paper": {
        "name": "example-paper", "envs": ["HalfCheetah-v5", "Hopper-v5", "Swimmer-v5", "Walker2d-v5"],
        "alphas": [0.1, 0.2, 0.3, 0.4, 0.5], "methods": ["gail-expert", "bc", "gail", "compiler", "compiler-e"],
        "seeds": [0, 1, 2, 3, 4], "steps": PAPER_STEPS, "episodes": 100,
        "figure3": {"estimators": ["bbe", "km1"]},
        "figure4": {"alphas": [0.5], "noise": [-0.2, -0.1, 0.1, 0.2]},
    },
}
"""Built-in specs (``vpil sweep --example NAME``)."""


def example(name: str) -> SweepSpec:
    if name not in EXAMPLES:
        raise InputError(f"unknown example sweep {name!r}: choose from {', '.join(EXAMPLES)}")
    return from_dict(EXAMPLES[name], f"example {name}")


def choose(path: str | Path | None, example_name: str | None) -> SweepSpec:
    """The spec of ``vpil sweep``: a file or a built-in example, exactly one of them."""
    if (path is None) == (example_name is None):
        raise InputError("give a sweep spec file or --example NAME (one of them)")
    return load(path) if path is not None else example(example_name)
