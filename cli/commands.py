"""The commands of ``vpil``; each parses options, calls into vpil_data, prints the result."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import click
from rich.table import Table

from vpil_cli.main import cli, err, fail, handle_errors, out, pass_store, print_ref, run_stage
from vpil_data.artifacts.store import KINDS, Store
from vpil_data.errors import InputError
from vpil_data.mpe import ESTIMATORS
from vpil_data.mpe.classifier import OPTIMIZERS
from vpil_data.report import inspect as inspect_report
from vpil_data.report.tables import RowTable, artifacts_table, demonstrators_table, tier_detail_table
from vpil_data.rl import ppo
from vpil_data.imitation.adversarial import AdversarialConfig
from vpil_data.imitation.discriminator import DiscriminatorConfig
from vpil_data.imitation import objectives
from vpil_data.imitation.objectives import REWARDS
from vpil_data.imitation.sampling import SAMPLINGS
from vpil_data.stages import annotate, collect, demo, demonstrators, estimate_alpha, evaluate, export, occupancy, train


def render(table: RowTable, to_stdout: bool = False) -> None:
    rich_table = Table(title=table.title, title_justify="left")
    for column in table.columns:
        rich_table.add_column(column)
    for row in table.rows:
        rich_table.add_row(*(str(cell) for cell in row))
    (out if to_stdout else err).print(rich_table)


# -- demonstrators -------------------------------------------------------------------------


@cli.group("demonstrators")
def demonstrators_group() -> None:
    """Train and look at demonstrator tiers (expert and non-experts)."""


@demonstrators_group.command("train")
@click.option("--env", "env_id", required=True, help="gymnasium env id with a Box action space, e.g. Hopper-v5")
@click.option("--algo", default="ppo", show_default=True, help="RL algorithm (ppo)")
@click.option("--steps", type=int, default=1_000_000, show_default=True, help="env steps of training")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--name", default=None, help="artifact name (default <env>-<algo>)")
@click.option("--preset", "preset_name", type=click.Choice(sorted(ppo.PRESETS)), default="default", show_default=True,
              help="PPO settings: default (CleanRL's), reference (the COMPILER code's PPO2), rl-zoo-hopper")
@click.option("--checkpoints", type=int, default=20, show_default=True, help="checkpoints to choose tiers from")
@click.option("--tier-fractions", default="0.3,0.5", show_default=True,
              help="non-expert targets as fractions of the expert's return")
@click.option("--eval-episodes", type=int, default=20, show_default=True, help="episodes per tier for mean ± std")
@click.option("--deterministic", is_flag=True, help="measure tiers with the mean action")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@pass_store
@handle_errors
def demonstrators_train(store: Store, env_id, algo, steps, seed, name, preset_name, checkpoints, tier_fractions,
                        eval_episodes, deterministic, force) -> None:
    """Train an agent and keep an expert and non-expert tiers from its checkpoints."""
    config = demonstrators.DemonstratorsConfig(
        env_id=env_id, steps=steps, seed=seed, algo=algo, ppo=ppo.preset(preset_name), n_checkpoints=checkpoints,
        tier_fractions=demonstrators.parse_fractions(tier_fractions), eval_episodes=eval_episodes,
        deterministic=deterministic, name=name)
    result = run_stage(demonstrators.run, config, store, force)
    render(demonstrators_table(result.artifact, demonstrators.load_tiers(result.artifact)))
    print_ref(result.artifact)


@demonstrators_group.command("show")
@click.argument("ref")
@pass_store
@handle_errors
def demonstrators_show(store: Store, ref: str) -> None:
    """Print the Table-1-like row of a demonstrators artifact."""
    artifact = store.resolve(ref, demonstrators.KIND)
    tiers = demonstrators.load_tiers(artifact)
    render(demonstrators_table(artifact, tiers), to_stdout=True)
    render(tier_detail_table(tiers), to_stdout=True)


@demonstrators_group.command("list")
@pass_store
@handle_errors
def demonstrators_list(store: Store) -> None:
    """List demonstrators artifacts."""
    render(artifacts_table(store.list(demonstrators.KIND)), to_stdout=True)


# -- collect and export --------------------------------------------------------------------


@cli.command("collect")
@click.option("--demonstrators", "demonstrators_ref", required=True, help="demonstrators ref, e.g. hopper-v5-ppo@1")
@click.option("--episodes", type=int, default=100, show_default=True, help="episodes per tier")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--deterministic", is_flag=True, help="act with the mean action instead of sampling")
@click.option("--mcap", is_flag=True, help="also write trajectories.mcap (Foxglove)")
@click.option("--name", default=None, help="artifact name (default: the demonstrators' name)")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@pass_store
@handle_errors
def collect_command(store: Store, demonstrators_ref, episodes, seed, deterministic, mcap, name, force) -> None:
    """Roll out a pool of trajectories from every tier."""
    config = collect.CollectConfig(demonstrators_ref, episodes, seed, deterministic, mcap, name=name)
    result = run_stage(collect.run, config, store, force)
    render(inspect_report.pool_returns_table(result.artifact))
    print_ref(result.artifact)


@cli.command("export")
@click.argument("format_name", type=click.Choice(["minari", "mcap"]))
@click.argument("ref")
@click.argument("directory", type=click.Path(file_okay=False))
@pass_store
@handle_errors
def export_command(store: Store, format_name: str, ref: str, directory: str) -> None:
    """Export a pool: a Minari dataset (load with minari.load_dataset) or an MCAP log."""
    pool = store.resolve(ref, collect.KIND)
    path = export.export(pool, format_name, Path(directory))
    err.print(f"exported {pool.ref} as {format_name} to {path}")
    out.print(str(path))


# -- annotate -------------------------------------------------------------------------------


@cli.group("annotate", invoke_without_command=True)
@click.option("--pool", "pool_ref", help="pool ref")
@click.option("--alpha", type=float, default=None, help="expert ratio α of the drawn pool, in (0, 1)")
@click.option("--n-trajectories", type=int, default=100, show_default=True, help="size N of the drawn pool")
@click.option("--mode", type=click.Choice(annotate.MODES), default="pairwise", show_default=True,
              help="pairwise: random pairs (the paper's annotator); expected: the paper's dataset formula "
                   "(section 6.1: N per side with the expected counts, drawn with replacement); expected-split: "
                   "the drawn N split N/2 per side with the expected counts, each trajectory once")
@click.option("--flip-rate", type=float, default=0.0, show_default=True,
              help="probability the annotator gets a distinguishable pair wrong")
@click.option("--non-expert-mix", default=None, help="weights of the non-expert tiers, e.g. 1,1 (default equal)")
@click.option("--labels", type=click.Path(), default=None, help="human label file (JSONL or CSV) instead of --alpha")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--name", default=None, help="artifact name (default: the pool's name)")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@click.pass_context
@handle_errors
def annotate_group(ctx, pool_ref, alpha, n_trajectories, mode, flip_rate, non_expert_mix, labels, seed, name, force):
    """Split a pool into Γ+ and Γ− by vague pairwise comparisons (simulated or human)."""
    if ctx.invoked_subcommand is not None:
        return
    if pool_ref is None:
        raise InputError("annotate needs --pool REF")
    store = ctx.find_object(Store)
    mix = demonstrators.parse_fractions(non_expert_mix) if non_expert_mix else None
    config = annotate.AnnotateConfig(pool_ref, alpha, n_trajectories, mode, flip_rate, mix, labels, seed=seed, name=name)
    result = run_stage(annotate.run, config, store, force)
    render(inspect_report.annotation_table(result.artifact))
    print_ref(result.artifact)


@annotate_group.command("export-pairs")
@click.option("--pool", "pool_ref", required=True, help="pool ref")
@click.option("--n", "n_pairs", type=int, default=50, show_default=True, help="number of pairs")
@click.option("--alpha", type=float, default=None, help="draw the episodes with this expert ratio (default: uniformly)")
@click.option("--seed", type=int, default=0, show_default=True)
@pass_store
@handle_errors
def export_pairs_command(store: Store, pool_ref: str, n_pairs: int, alpha: float | None, seed: int) -> None:
    """Write pairs for a human to label, as JSONL on standard output (add a "verdict" to each)."""
    for pair in annotate.export_pairs(store.resolve(pool_ref, "pool"), n_pairs, seed, alpha):
        click.echo(json.dumps(pair))


# -- occupancy ----------------------------------------------------------------------------------


@cli.command("occupancy")
@click.option("--annotation", "annotation_ref", required=True, help="annotation ref")
@click.option("--gamma", type=float, default=0.99, show_default=True, help="discount; 1 = every step of a trajectory the same (trajectories always weigh the same)")
@click.option("--alpha", type=float, default=None, help="α for the recovery plot (default: the annotation's)")
@click.option("--name", default=None, help="artifact name (default: the annotation's name)")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@pass_store
@handle_errors
def occupancy_command(store: Store, annotation_ref, gamma, alpha, name, force) -> None:
    """Occupancy measures of Γ+ and Γ−, normalisation statistics, and Theorem 2's recovery plot."""
    config = occupancy.OccupancyConfig(annotation_ref, gamma, alpha, name=name)
    result = run_stage(occupancy.run, config, store, force)
    m = result.artifact.metrics
    err.print(f"TV distance to the true expert occupancy (2-D PCA histogram): recovered {m['tv_recovered_vs_true_expert']:.3f}, "
              f"Γ+ alone {m['tv_gamma_plus_vs_true_expert']:.3f}; plot: {result.artifact.path / 'recovery.png'}")
    print_ref(result.artifact)


# -- expert-ratio estimation ------------------------------------------------------------------


def _protocol_default(setting: str) -> str:
    """Help text naming each protocol's value of ``setting`` (the values live in estimate_alpha.PROTOCOLS)."""
    values = ", ".join(f"{p} {estimate_alpha.protocol_value(p, setting)}" for p in estimate_alpha.PROTOCOLS)
    return f"[default: the protocol's: {values}]"


@cli.command("estimate-alpha")
@click.option("--annotation", "annotation_ref", required=True, help="annotation ref")
@click.option("--protocol", type=click.Choice(list(estimate_alpha.PROTOCOLS)), default="measured", show_default=True,
              help="named setting: measured (one score per trajectory, one iteration, Adam: the most accurate "
                   "measured) or paper (Algorithm 1 as printed: per-transition scores, 3 iterations, the paper's "
                   "decayed SGD); the flags below override its values")
@click.option("--estimator", type=click.Choice(list(ESTIMATORS)), default=None,
              help="mixture-proportion estimator: bbe (Garg et al.), bbe-reference (BBE as the reference code "
                   "computes it), km1 / km2 (Ramaswamy et al.'s kernel mean, rules b / a), en (Elkan-Noto) "
                   + _protocol_default("estimator"))
@click.option("--direction", default="under", show_default=True,
              help="under (Γ− inside Γ+, the paper's choice), over (Γ+ inside Γ−), or both")
@click.option("--iterations", type=int, default=None,
              help="rounds of Algorithm 1 (classifier, estimate, data selection) " + _protocol_default("iterations"))
@click.option("--selection", type=click.Choice(estimate_alpha.SELECTIONS), default=None,
              help="data selection between iterations (none with --iterations 1): Algorithm 1's, "
                   "or the reference code's swap schedule " + _protocol_default("selection"))
@click.option("--per-episode", type=int, default=None,
              help="transitions drawn from each trajectory so every one weighs the same (0: all, unweighted) "
                   + _protocol_default("per_episode"))
@click.option("--score-level", type=click.Choice(estimate_alpha.SCORE_LEVELS), default=None,
              help="what the estimator sees: every (s, a) score (Algorithm 1) or one mean score per trajectory "
                   + _protocol_default("score_level"))
@click.option("--optimizer", type=click.Choice(OPTIMIZERS), default=None,
              help="classifier training: Adam with early stopping, the reference code's plain SGD, or the paper's "
                   "SGD decayed ×0.99 per step (both SGDs keep early stopping as a guard) "
                   + _protocol_default("optimizer"))
@click.option("--bootstrap", "bootstrap_resamples", type=int, default=None,
              help="bootstrap resamples of trajectories for the α̂ interval (0: none) "
                   + _protocol_default("bootstrap_resamples"))
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--name", default=None, help="artifact name (default: the annotation's name)")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@pass_store
@handle_errors
def estimate_alpha_command(store: Store, annotation_ref, protocol, estimator, direction, iterations, selection,
                           per_episode, score_level, optimizer, bootstrap_resamples, seed, name, force) -> None:
    """Estimate the expert ratio α from Γ+ and Γ− alone (Algorithm 1), with a bootstrap interval."""
    directions = estimate_alpha.DIRECTIONS if direction == "both" else (direction,)
    config = estimate_alpha.protocol_config(
        protocol, annotation_ref, seed, estimator=estimator, directions=directions, iterations=iterations,
        selection=selection, per_episode=per_episode, score_level=score_level, optimizer=optimizer,
        bootstrap_resamples=bootstrap_resamples, name=name)
    result = run_stage(estimate_alpha.run, config, store, force)
    render(inspect_report.alpha_table(result.artifact))
    for flag in result.artifact.metrics["flags"]:
        err.print(f"warning: {flag}", soft_wrap=True)  # one line each, for grep
    print_ref(result.artifact)


@cli.command("train")
@click.option("--annotation", "annotation_ref", required=True, help="annotation ref")
@click.option("--method", type=click.Choice(train.METHODS), default="compiler-e", show_default=True,
              help="compiler (α known), compiler-e (α estimated), gail (Γ+ as demonstrations), "
                   "gail-expert (the skyline, the paper's GAIL_expert: as many of the pool's expert-tier episodes "
                   "as Γ+ has trajectories, the one method that reads which are expert), bc (behaviour cloning on Γ+)")
@click.option("--env", "env_id", default=None, help="expected env id; an annotation of another env is refused")
@click.option("--alpha", type=float, default=None, help="compiler: α (default: the annotation's configured α)")
@click.option("--alpha-estimate", "alpha_estimate", default=None,
              help="compiler-e: alpha-estimate ref of this annotation (default: estimate it now)")
@click.option("--alpha-protocol", type=click.Choice(sorted(estimate_alpha.PROTOCOLS)),
              default=train.TrainConfig.alpha_protocol, show_default=True,
              help="compiler-e without --alpha-estimate: the estimate-alpha protocol that estimates α now "
                   "(measured: the measured-best default; paper: Algorithm 1 as printed)")
@click.option("--objective", type=click.Choice(train.OBJECTIVES), default="paper", show_default=True,
              help="paper: eq. 8's weights; reference: the authors' coded loss (weights 1, 1+α, 1; reward σ)")
@click.option("--reward", type=click.Choice(sorted(REWARDS)), default=None,
              help="policy reward from the discriminator (default: the objective's: neg-log-d, or sigmoid for reference)")
@click.option("--steps", type=int, default=1_000_000, show_default=True, help="env-step budget")
@click.option("--preset", "preset_name", type=click.Choice(sorted(ppo.PRESETS)), default="default", show_default=True,
              help="PPO settings of the learner")
@click.option("--eval-every", type=int, default=50_000, show_default=True, help="env steps between evaluations")
@click.option("--eval-episodes", type=int, default=10, show_default=True, help="deterministic episodes per evaluation")
@click.option("--d-lr", type=float, default=3e-4, show_default=True, help="discriminator learning rate")
@click.option("--d-batch", type=int, default=256, show_default=True, help="discriminator samples per source per update")
@click.option("--d-updates", type=int, default=8, show_default=True, help="discriminator minibatch updates per round")
@click.option("--gradient-penalty", type=float, default=0.0, show_default=True, help="discriminator gradient penalty weight")
@click.option("--d-entropy", type=float, default=1e-3, show_default=True, help="discriminator entropy bonus")
@click.option("--no-d-normalize", is_flag=True, help="feed the discriminator raw inputs (as the reference does)")
@click.option("--d-sampling", type=click.Choice(SAMPLINGS), default=None,
              help="how the discriminator draws every source, the policy's included: episode (each trajectory "
                   "weighs the same, Theorem 2's occupancy) or transition (each transition the same) "
                   f"[default: the objective's own: compiler and compiler-e {objectives.compiler(0.5).sampling}, "
                   f"gail and gail-expert {objectives.gail().sampling}, "
                   f"--objective reference {objectives.compiler_reference(0.5).sampling}]")
@click.option("--policy-updates-per-round", type=int, default=1, show_default=True,
              help="PPO updates per discriminator round (the reference runs 3)")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--name", default=None, help="artifact name (default: <annotation>-<method>)")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@click.option("--resume", is_flag=True, help="continue this config's killed run from its last checkpoint")
@click.option("--resume-from", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="continue from this checkpoint file (it must be of the same config)")
@pass_store
@handle_errors
def train_command(store: Store, annotation_ref, method, env_id, alpha, alpha_estimate, alpha_protocol, objective,
                  reward, steps,
                  preset_name, eval_every, eval_episodes, d_lr, d_batch, d_updates, gradient_penalty, d_entropy,
                  no_d_normalize, d_sampling, policy_updates_per_round, seed, name, force, resume, resume_from) -> None:
    """Learn a policy from an annotation: COMPILER, COMPILER-E or a baseline, with evaluation."""
    discriminator = DiscriminatorConfig(learning_rate=d_lr, batch_size=d_batch, updates=d_updates,
                                        normalize=not no_d_normalize, gradient_penalty=gradient_penalty,
                                        entropy_coef=d_entropy, sampling=d_sampling)
    config = train.TrainConfig(
        annotation_ref, method, env_id=env_id, alpha=alpha, alpha_estimate=alpha_estimate,
        alpha_protocol=alpha_protocol, objective=objective,
        steps=steps, eval_every=eval_every, eval_episodes=eval_episodes,
        adversarial=AdversarialConfig(ppo.preset(preset_name), discriminator, reward, policy_updates_per_round),
        seed=seed, name=name)
    stage = functools.partial(train.run, resume=resume, resume_from=resume_from)
    try:
        result = run_stage(stage, config, store, force)
    except KeyboardInterrupt:
        fail("interrupted; nothing was committed, the last checkpoint is kept: add --resume to continue", 130)
    m = result.artifact.metrics
    if m.get("alpha_protocol"):
        interval = m.get("alpha_interval")
        shown = f" (95 % interval {interval[0]:.3f}–{interval[1]:.3f})" if interval else ""
        err.print(f"α̂ = {m['alpha']:.3f}{shown}, estimated with estimate-alpha's {m['alpha_protocol']} protocol")
        for flag in m.get("alpha_flags", []):
            err.print(f"warning: {flag}", soft_wrap=True)  # one line each, for grep
    render(inspect_report.policy_table([result.artifact]))
    print_ref(result.artifact)


@cli.command("evaluate")
@click.argument("policy_ref")
@click.option("--episodes", type=int, default=10, show_default=True)
@click.option("--seed", type=int, default=None, help="evaluation seed stream (default: the training run's)")
@click.option("--stochastic", is_flag=True, help="sample actions instead of taking the mean")
@click.option("--mcap", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="log the evaluation episodes to this new MCAP file")
@pass_store
@handle_errors
def evaluate_command(store: Store, policy_ref, episodes, seed, stochastic, mcap) -> None:
    """Re-run the evaluation of a trained policy."""
    result = evaluate.run(policy_ref, store, episodes, seed, not stochastic, mcap)
    table = RowTable(f"evaluation of {result.policy} on {result.env_id}",
                     ["episodes", "return", "normalised", "length", "mode"],
                     [[len(result.returns), f"{result.mean:.1f} ± {result.returns.std():.1f}",
                       f"{result.normalised_mean:.2f}", f"{result.lengths.mean():.0f}",
                       "stochastic" if stochastic else "deterministic"]])
    render(table, to_stdout=True)
    if result.mcap:
        out.print(f"wrote {result.mcap}")


# -- looking at things ---------------------------------------------------------------------


@cli.command("inspect")
@click.argument("target")
@click.option("--episode", type=int, default=None, help="print this episode's steps as a table")
@click.option("--max-steps", type=int, default=50, show_default=True, help="steps printed with --episode")
@pass_store
@handle_errors
def inspect_command(store: Store, target: str, episode: int | None, max_steps: int) -> None:
    """Summarise an MCAP log, an HDF5 pool, or any artifact (a path or a ref)."""
    for block in inspect_report.inspect(target, store, episode, max_steps):
        if isinstance(block, RowTable):
            render(block, to_stdout=True)
        else:
            out.print(block)


@cli.command("ls")
@click.argument("kind", required=False, type=click.Choice(KINDS))
@pass_store
@handle_errors
def ls_command(store: Store, kind: str | None) -> None:
    """List artifacts, optionally of one kind."""
    artifacts = store.list(kind)
    if not artifacts:
        err.print(f"no artifacts in {store.root}")
        return
    render(artifacts_table(artifacts), to_stdout=True)


@cli.command("show")
@click.argument("ref")
@click.option("--json", "as_json", is_flag=True, help="print the manifest as JSON")
@pass_store
@handle_errors
def show_command(store: Store, ref: str, as_json: bool) -> None:
    """Show an artifact's manifest."""
    artifact = store.resolve(ref)
    if as_json:
        click.echo(json.dumps(artifact.manifest, indent=2, sort_keys=True))
        return
    for block in inspect_report.manifest_blocks(artifact):
        render(block, to_stdout=True) if isinstance(block, RowTable) else out.print(block)


@cli.command("verify")
@click.argument("ref")
@pass_store
@handle_errors
def verify_command(store: Store, ref: str) -> None:
    """Re-hash every file of an artifact and check its inputs."""
    artifact = store.resolve(ref)
    problems = store.verify(artifact)
    if problems:
        raise InputError(f"{artifact.kind} {artifact.ref} failed verification: " + "; ".join(problems))
    out.print(f"{artifact.kind} {artifact.ref}: {len(artifact.manifest['files'])} files intact, inputs unchanged")


@cli.command("lineage")
@click.argument("ref")
@pass_store
@handle_errors
def lineage_command(store: Store, ref: str) -> None:
    """Show what an artifact was made from, down to the demonstrators."""
    for depth, artifact in store.lineage(store.resolve(ref)):
        out.print(f"{'  ' * depth}{'└─ ' if depth else ''}{artifact.kind} {artifact.ref}  ({artifact.manifest['created']})")


# -- the main job ----------------------------------------------------------------------------


@cli.command("demo")
@click.option("--env", "env_id", default=demo.DEFAULT_ENV, show_default=True, help="gymnasium env id")
@click.option("--steps", type=int, default=None, help="demonstrator training steps (default: per env)")
@click.option("--episodes", type=int, default=None, help="pool episodes per tier (default: per env)")
@click.option("--seed", type=int, default=0, show_default=True)
@pass_store
@handle_errors
def demo_command(store: Store, env_id: str, steps: int | None, episodes: int | None, seed: int) -> None:
    """Run every stage end to end on built-in defaults and summarise."""
    from vpil_cli.main import RichProgress

    with RichProgress() as progress:
        summary = demo.run(demo.DemoConfig(env_id, steps, episodes, seed), store, progress)
    for block in summary.tables:
        render(block, to_stdout=True)
    for line in summary.lines:
        out.print(line)
    print_ref(summary.last)
