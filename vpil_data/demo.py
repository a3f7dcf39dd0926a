"""``vpil demo``: the paper's point, end to end, on a shipped demonstrator.

shipped demonstrators -> pool -> annotation (α = 0.1, N = 100) -> occupancy and α
estimate -> COMPILER-E (with that estimate, never the truth), GAIL and BC on Γ+ -> the
outcome table, the learning curves as a PNG, and whether COMPILER-E ended nearer the
expert tier than both baselines.

At α = 0.1 only a tenth of the demonstrations are expert; Γ+ is mostly non-expert, so a
learner that imitates Γ+ (GAIL, BC) learns a non-expert, while COMPILER-E recovers the
expert's occupancy from Γ± (Theorem 2) with an α it estimated itself. The paper's four
envs use the demonstrators that ship with vpil (``builtin/<env>``); any other env trains
small PPO demonstrators first, as the demo always did.

The default env is HalfCheetah: its episodes all last 1,000 steps, so Γ+'s transitions
are as non-expert as its trajectories. On Hopper the expert's episodes are two to three
times longer than the non-experts' (they fall), most of Γ+'s transitions are the
expert's, and GAIL reaches the expert too (docs/benchmarks.md, "The demo").
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from vpil_data import api
from vpil_data.artifacts.store import Artifact, Store, slug
from vpil_data.errors import InputError
from vpil_data.imitation.method import ESTIMATED
from vpil_data.kinds import Policy
from vpil_data.mpe.algorithm1 import DIRECTIONS
from vpil_data.report import plots
from vpil_data.report.inspect import annotation_table, policy_table, pool_returns_table
from vpil_data.report.tables import RowTable, demonstrators_table
from vpil_data.stages.base import Progress, no_progress
from vpil_data.stages.estimate_alpha import protocol_config

DEFAULT_ENV = "HalfCheetah-v5"
HEADLINE = "compiler-e"  # the method the demo shows, beside the two baselines
DEMO_METHODS = (HEADLINE, "gail", "bc")


@dataclass(frozen=True)
class Budget:
    """How much the demo does on one env.

    Attributes:
        episodes: pool episodes per tier.
        imitation_steps: env steps of each adversarial learner.
        demonstrator_steps: PPO steps to train demonstrators, for envs none ship for.
    """

    episodes: int
    imitation_steps: int
    demonstrator_steps: int = 200_000


BUDGETS: dict[str, Budget] = {
    "HalfCheetah-v5": Budget(100, 800_000),
    "Hopper-v5": Budget(100, 400_000),
    "Walker2d-v5": Budget(100, 400_000),
    "Swimmer-v5": Budget(100, 400_000),
    "InvertedPendulum-v5": Budget(50, 100_000, demonstrator_steps=60_000),
}
"""Per-env budgets; other envs get :data:`FALLBACK_BUDGET`."""
FALLBACK_BUDGET = Budget(50, 500_000)


@dataclass(frozen=True)
class DemoConfig:
    """Settings of ``vpil demo``.

    Attributes:
        env_id: gymnasium env id; the paper's four use the shipped demonstrators.
        alpha: the expert ratio of the annotated demonstrations (N = 100, as in the paper).
        steps: env steps of each adversarial learner (default: per env, :data:`BUDGETS`).
        episodes: pool episodes per tier (default: per env).
        seed: seeds every stage.
        plot: where the learning-curve PNG goes (default ``vpil-demo-<env>-seed<seed>.png``
            in the current folder).
    """

    env_id: str = DEFAULT_ENV
    alpha: float = 0.1
    steps: int | None = None
    episodes: int | None = None
    seed: int = 0
    plot: str | None = None

    @property
    def budget(self) -> Budget:
        return BUDGETS.get(self.env_id, FALLBACK_BUDGET)

    @property
    def plot_path(self) -> Path:
        return Path(self.plot or f"vpil-demo-{slug(self.env_id)}-seed{self.seed}.png")


@dataclass
class DemoSummary:
    artifacts: list[Artifact]
    tables: list[RowTable] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)
    compiler_e_nearest: bool | None = None

    @property
    def last(self) -> Artifact:
        return self.artifacts[-1]


def demonstrators(config: DemoConfig, store: Store, progress: Progress) -> api.StageResult:
    """The demo's demonstrators: :func:`vpil_data.api.demonstrators_for` its env, budget and seed."""
    return api.demonstrators_for(config.env_id, config.budget.demonstrator_steps, config.seed, store, progress)


def alpha_stages(config: DemoConfig, store: Store, progress: Progress = no_progress) -> tuple[api.StageResult, ...]:
    """The demo's demonstrators, pool, annotation and α estimate (what benchmarks/demo_alpha.py checks)."""
    trained = demonstrators(config, store, progress)
    pool = api.run(api.CollectConfig(trained.artifact.ref, config.episodes or config.budget.episodes, seed=config.seed),
                   store, progress)
    annotated = api.run(api.AnnotateConfig(pool.artifact.ref, config.alpha, 100, seed=config.seed), store, progress)
    estimated = api.run(protocol_config("measured", annotated.artifact.ref, seed=config.seed, directions=DIRECTIONS,
                                        max_train_per_side=2_000), store, progress)  # Algorithm 1's network, less data
    return trained, pool, annotated, estimated


def run(config: DemoConfig, store: Store, progress: Progress = no_progress) -> DemoSummary:
    store.refuse_output_inside(config.plot_path, "--plot")
    if config.plot_path.exists():
        raise InputError(f"--plot {config.plot_path} already exists: give another path or remove it")
    steps = config.steps or config.budget.imitation_steps
    trained, pool, annotated, estimated = alpha_stages(config, store, progress)
    occupied = api.run(api.OccupancyConfig(annotated.artifact.ref), store, progress)
    policies = [api.run(api.TrainConfig(annotated.artifact.ref, method, steps=steps,
                                        eval_every=max(1, steps // 10), seed=config.seed,
                                        alpha_estimate=estimated.artifact.ref if api.method(method).alpha == ESTIMATED
                                        else None),
                        store, progress) for method in DEMO_METHODS]
    results = (trained, pool, annotated, occupied, estimated, *policies)
    tiers = trained.artifact.tiers()
    learned = [p.artifact for p in policies]
    summary = DemoSummary([r.artifact for r in results])
    summary.tables.append(demonstrators_table(trained.artifact, tiers))
    summary.tables.append(pool_returns_table(pool.artifact))
    summary.tables.append(annotation_table(annotated.artifact))
    truth = annotated.artifact.truth()  # evaluation: the estimate never saw this
    m = estimated.artifact.metrics
    interval = "—" if m.alpha_interval is None else "–".join(f"{end:.3f}" for end in m.alpha_interval)
    over = [] if m.alpha_over is None else [("α̂ over", f"{m.alpha_over:.3f}")]  # Algorithm 1's second reading
    columns = [("true α", f"{config.alpha:.3f}"), ("realised α", f"{truth['realised_alpha']:.3f}"),
               (f"α̂ ({estimated.artifact.estimator})", f"{m.alpha:.3f}"), ("95 % interval", interval), *over]
    summary.tables.append(RowTable("expert ratio", [c for c, _ in columns], [[v for _, v in columns]]))
    summary.lines += [f"warning: {flag}" for flag in estimated.artifact.flags]
    summary.tables.append(policy_table(learned))
    summary.tables.append(outcome_table(config.alpha, estimated.artifact.alpha, learned, tiers))
    o = occupied.artifact.metrics
    summary.lines.append(f"Theorem 2 on a 2-D projection: TV(recovered p_E, true expert) = "
                         f"{o.tv_recovered_vs_true_expert:.3f} vs TV(p+, true expert) = {o.tv_gamma_plus_vs_true_expert:.3f}"
                         f"  ({occupied.artifact.path / 'recovery.png'})")
    for result in results:
        verb = "reused" if result.reused else "wrote"
        summary.lines.append(f"{verb} {result.artifact.kind:<14} {store.display_ref(result.artifact):<36} "
                             f"{result.artifact.path}")
    staged = config.plot_path.with_name(f".{config.plot_path.name}.{os.getpid()}.png")  # whole or not at all
    plots.methods_curves(staged, {p.metrics.method: p.curve() for p in learned},
                         {t["tier"]: t["deterministic_return_mean"] for t in tiers},
                         f"{config.env_id}, α = {config.alpha:g} (α̂ = {estimated.artifact.alpha:.3f}), seed {config.seed}")
    os.replace(staged, config.plot_path)
    summary.lines.append(f"learning curves: {config.plot_path.absolute()}")
    summary.compiler_e_nearest = nearest_is_compiler_e(learned, tiers)
    summary.lines.append("COMPILER-E, which never saw which demonstrations are expert, ended "
                         + ("nearer the expert tier than GAIL and BC on Γ+" if summary.compiler_e_nearest
                            else "NOT nearer the expert tier than both GAIL and BC on Γ+ this time")
                         + " (final returns with the mean action)")
    return summary


def nearest_is_compiler_e(policies: list[Policy], tiers: list[dict]) -> bool:
    """Whether COMPILER-E's final mean-action return is nearer the expert tier's (same mode)
    than every other learner's."""
    expert = next(t for t in tiers if t["tier"] == "expert")["deterministic_return_mean"]
    gaps = {p.metrics.method: abs(expert - p.metrics.final_return_mean) for p in policies}
    return all(gaps[HEADLINE] < gap for method, gap in gaps.items() if method != HEADLINE)


def outcome_table(alpha: float, alpha_hat: float, policies: list[Policy], tiers: list[dict]) -> RowTable:
    """The demo's last word: α, α̂, each learner's return with the mean action, and the
    demonstrator tiers' returns with the mean action and, after the slash, with sampled actions
    (the mode their pool was collected in; on easy tasks only that mode tells the tiers apart)."""
    learners = [p.metrics.method for p in policies]
    tier_names = [f"{t['tier']} (mean / sampled)" for t in reversed(tiers)]  # expert first
    row = [f"{alpha:.2f}", f"{alpha_hat:.3f}"]
    row += [f"{p.metrics.final_return_mean:.1f} ({p.metrics.final_normalised_return:.2f})" for p in policies]
    row += [f"{t['deterministic_return_mean']:.1f} / {t['stochastic_return_mean']:.1f}" for t in reversed(tiers)]
    return RowTable("outcome: returns with the mean action (normalised: random 0, the expert tier on the "
                    "evaluation seeds 1)", ["true α", "α̂", *learners, *tier_names], [row])
