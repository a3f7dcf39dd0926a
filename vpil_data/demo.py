"""``vpil demo``: every stage end to end on built-in defaults, then a summary.

demonstrators -> pool -> annotation (α = 0.2, N = 100) -> occupancy and α estimate ->
COMPILER-E (with that estimate), GAIL and BC -> one table of α, α̂ and returns.

The default env, InvertedPendulum-v5, learns in tens of thousands of steps, so the whole
chain runs in a few minutes on two cores and still gives three distinct tiers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vpil_data import api
from vpil_data.artifacts.store import Artifact, Store, slug
from vpil_data.report.inspect import annotation_table, policy_table, pool_returns_table
from vpil_data.report.tables import RowTable, demonstrators_table
from vpil_data.stages.base import Progress, no_progress
from vpil_data.stages.estimate_alpha import DIRECTIONS, protocol_config

DEFAULT_ENV = "InvertedPendulum-v5"
# (demonstrator training steps, pool episodes per tier, imitation steps) for a small but real run
BUDGETS = {"InvertedPendulum-v5": (60_000, 50, 100_000), "Hopper-v5": (300_000, 50, 1_000_000)}
FALLBACK_BUDGET = (200_000, 50, 500_000)
DEMO_METHODS = ("compiler-e", "gail", "bc")
DEMO_ALPHA = 0.2  # the expert ratio the demo annotates with (N = 100, as in the paper)


@dataclass(frozen=True)
class DemoConfig:
    """Settings of ``vpil demo``.

    Attributes:
        env_id: gymnasium env id.
        steps: demonstrator training steps (default: per env, :data:`BUDGETS`).
        episodes: pool episodes per tier (default: per env).
        seed: seeds every stage.
    """

    env_id: str = DEFAULT_ENV
    steps: int | None = None
    episodes: int | None = None
    seed: int = 0


@dataclass
class DemoSummary:
    artifacts: list[Artifact]
    tables: list[RowTable] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)

    @property
    def last(self) -> Artifact:
        return self.artifacts[-1]


def run(config: DemoConfig, store: Store, progress: Progress = no_progress) -> DemoSummary:
    default_steps, default_episodes, imitation_steps = BUDGETS.get(config.env_id, FALLBACK_BUDGET)
    trained = api.run(api.DemonstratorsConfig(env_id=config.env_id, steps=config.steps or default_steps,
                                              seed=config.seed, n_checkpoints=30, screen_episodes=8, eval_episodes=10,
                                              name=f"demo-{slug(config.env_id)}"), store, progress)
    pool = api.run(api.CollectConfig(trained.artifact.ref, config.episodes or default_episodes, seed=config.seed,
                                     mcap=True), store, progress)
    annotated = api.run(api.AnnotateConfig(pool.artifact.ref, DEMO_ALPHA, 100, seed=config.seed), store, progress)
    occupied = api.run(api.OccupancyConfig(annotated.artifact.ref), store, progress)
    estimated = api.run(protocol_config("measured", annotated.artifact.ref, seed=config.seed, directions=DIRECTIONS,
                                        max_train_per_side=2_000), store, progress)  # the paper's network, less data
    policies = [api.run(api.TrainConfig(annotated.artifact.ref, method, steps=imitation_steps,
                                        eval_every=max(1, imitation_steps // 10), seed=config.seed,
                                        alpha_estimate=estimated.artifact.ref if method == "compiler-e" else None),
                        store, progress) for method in DEMO_METHODS]
    results = (trained, pool, annotated, occupied, estimated, *policies)
    summary = DemoSummary([r.artifact for r in results])
    summary.tables.append(demonstrators_table(trained.artifact, trained.artifact.tiers()))
    summary.tables.append(pool_returns_table(pool.artifact))
    summary.tables.append(annotation_table(annotated.artifact))
    truth = annotated.artifact.truth()  # evaluation: the estimate never saw this
    m = estimated.artifact.metrics
    low, high = estimated.artifact.interval
    summary.tables.append(RowTable("expert ratio", ["true α", "realised α", "α̂ under (BBE)", "95 % interval",
                                                    "α̂ over (BBE)"],
                                   [[f"{DEMO_ALPHA:.3f}", f"{truth['realised_alpha']:.3f}", f"{m['alpha_under']:.3f}",
                                     f"{low:.3f}–{high:.3f}", f"{m['alpha_over']:.3f}"]]))
    summary.lines += [f"warning: {flag}" for flag in estimated.artifact.flags]
    summary.tables.append(policy_table([p.artifact for p in policies]))
    summary.tables.append(outcome_table(DEMO_ALPHA, estimated.artifact.alpha, [p.artifact for p in policies],
                                        trained.artifact.tiers()))
    o = occupied.artifact.metrics
    summary.lines.append(f"Theorem 2 on a 2-D projection: TV(recovered p_E, true expert) = "
                         f"{o['tv_recovered_vs_true_expert']:.3f} vs TV(p+, true expert) = {o['tv_gamma_plus_vs_true_expert']:.3f}"
                         f"  ({occupied.artifact.path / 'recovery.png'})")
    for result in results:
        verb = "reused" if result.reused else "wrote"
        summary.lines.append(f"{verb} {result.artifact.kind:<14} {store.display_ref(result.artifact):<36} "
                             f"{result.artifact.path}")
    summary.lines.append(f"inspect the log:  vpil --store {store.root} inspect {pool.artifact.path / 'trajectories.mcap'}")
    return summary


def outcome_table(alpha: float, alpha_hat: float, policies: list[Artifact], tiers: list[dict]) -> RowTable:
    """The demo's last word: α, α̂, each learner's return with the mean action, and the
    demonstrator tiers' returns with the mean action and, after the slash, with sampled actions
    (the mode their pool was collected in; on easy tasks only that mode tells the tiers apart)."""
    learners = [p.metrics["method"] for p in policies]
    tier_names = [f"{t['tier']} (mean / sampled)" for t in reversed(tiers)]  # expert first
    row = [f"{alpha:.2f}", f"{alpha_hat:.3f}"]
    row += [f"{p.metrics['final_return_mean']:.1f} ({p.metrics['final_normalised_return']:.2f})" for p in policies]
    row += [f"{t['deterministic_return_mean']:.1f} / {t['stochastic_return_mean']:.1f}" for t in reversed(tiers)]
    return RowTable("outcome: returns with the mean action (normalised: random 0, the expert tier on the "
                    "evaluation seeds 1)", ["true α", "α̂", *learners, *tier_names], [row])
