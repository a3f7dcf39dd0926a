"""The commands of ``vpil``; each parses options, calls the Python API (vpil_data.api), prints the result.

Options that set a config field take their default, help and choices from the config
dataclass (``config_option``), so ``--help`` and the config cannot drift.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path
from typing import Callable

import click
from rich.table import Table

from vpil_cli.main import (INTERRUPTED, RichProgress, cli, config_from, config_option, describe_help, err, fail, handle_errors, out,
                           parameter_option, pass_store, print_ref, run_stage, seed_list)
from vpil_data import api, builtin
from vpil_data.artifacts.store import Artifact, Store
from vpil_data.demo import DemoConfig
from vpil_data.demo import run as run_demo
from vpil_data.errors import InputError
from vpil_data.kinds import Demonstrators, Policy, Pool
from vpil_data.kinds.alpha_estimate import ERROR_COST as ALPHA_ERROR_COST
from vpil_data.report import inspect as inspect_report
from vpil_data.sweeps import carry as sweep_carry
from vpil_data.sweeps import report as sweep_report
from vpil_data.sweeps.report import plan_table, tasks_table
from vpil_data.report.tables import RowTable, artifacts_table, demonstrators_table, table1, tier_detail_table
from vpil_data.sweeps import runner as sweep_runner
from vpil_data.sweeps import spec as sweep_spec

SEEDS_HELP = ("one artifact per seed (--seeds 0 1 2 3 4, or 0-4), the seeds' learners trained together in one "
              "process; each seed's artifact is the one --seed makes")


def _preset(ctx, param, name: str):
    """``--preset NAME`` as the PPO settings it names."""
    return api.ppo_preset(name)


def _fractions(ctx, param, value):
    """``0.3,0.5`` (or the field's tuple default) as a tuple of floats."""
    return api.parse_fractions(value) if isinstance(value, str) else value


def _label_files(ctx, param, files: tuple[str, ...]) -> tuple[str, ...] | None:
    """Repeated ``--labels`` as a tuple of files, or None when not given (the simulated annotator)."""
    return tuple(files) or None



MCAP_SCENE_FIELDS = ("poses", "frames", "frame_width", "frame_height", "frame_stride")


def mcap_scene_options(config_class: type, prefix: str = "") -> Callable[[Callable], Callable]:
    """``--mcap-poses``, ``--mcap-frames`` and the frames' size and stride, as options for the
    McapScene fields under ``prefix`` of ``config_class`` (collect's and evaluate's are the same)."""
    options = [config_option(config_class, prefix + name, "--mcap-" + name.replace("_", "-"),
                             **({"type": int, "metavar": "STEPS"} if name == "frame_stride" else {}))
               for name in MCAP_SCENE_FIELDS]

    def decorate(command: Callable) -> Callable:
        for option in reversed(options):
            command = option(command)
        return command

    return decorate


def render(table: RowTable, to_stdout: bool = False) -> None:
    rich_table = Table(title=table.title, title_justify="left")
    for column in table.columns:
        rich_table.add_column(column, overflow="fold")  # wrap long refs rather than cut them
    for row in table.rows:
        rich_table.add_row(*(str(cell) for cell in row))
    (out if to_stdout else err).print(rich_table)


# -- demonstrators -------------------------------------------------------------------------


@cli.group("demonstrators")
def demonstrators_group() -> None:
    """Train and look at demonstrator tiers (expert and non-experts)."""


@demonstrators_group.command("train")
@config_option(api.DemonstratorsConfig, "env_id", "--env", required=True, show_default=False,
               help="gymnasium env id with a Box action space, e.g. Hopper-v5")
@config_option(api.DemonstratorsConfig, "algo", "--algo")
@config_option(api.DemonstratorsConfig, "steps", "--steps")
@config_option(api.DemonstratorsConfig, "seed", "--seed")
@click.option("--seeds", "seeds", default=None, callback=seed_list, metavar="SEED...", help=SEEDS_HELP)
@config_option(api.DemonstratorsConfig, "name", "--name")
@config_option(api.DemonstratorsConfig, "ppo", "--preset", type=click.Choice(api.PPO_PRESETS), default="default",
               callback=_preset, help="PPO settings: default (CleanRL's), reference (the COMPILER code's PPO2), "
                                      "rl-zoo-hopper")
@config_option(api.DemonstratorsConfig, "n_checkpoints", "--checkpoints")
@config_option(api.DemonstratorsConfig, "tier_fractions", "--tier-fractions", type=str, callback=_fractions)
@config_option(api.DemonstratorsConfig, "screen_episodes", "--screen-episodes")
@config_option(api.DemonstratorsConfig, "expert_score", "--expert-score")
@config_option(api.DemonstratorsConfig, "eval_episodes", "--eval-episodes")
@config_option(api.DemonstratorsConfig, "deterministic", "--deterministic")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@pass_store
@handle_errors
def demonstrators_train(store: Store, force: bool, seeds: list[int] | None, **options) -> None:
    """Train an agent and keep an expert and non-expert tiers from its checkpoints."""
    config = config_from(api.DemonstratorsConfig, options)
    if seeds is not None:
        _run_seeds(config, seeds, store, force, _table1_warning_tiers)
        return
    result = run_stage(api.run, config, store, force)
    render(demonstrators_table(result.artifact, result.artifact.tiers()))
    _warn_tiers([result.artifact])
    print_ref(result.artifact)


def _table1_warning_tiers(artifacts: list[Demonstrators]):
    _warn_tiers(artifacts)
    return table1(artifacts)


def _warn_tiers(artifacts: list[Demonstrators]) -> None:
    for artifact in artifacts:
        for warning in artifact.tier_warnings():
            err.print(f"warning: {artifact.ref}: {warning}", soft_wrap=True)  # one line each, for grep


@demonstrators_group.command("show")
@click.argument("ref")
@pass_store
@handle_errors
def demonstrators_show(store: Store, ref: str) -> None:
    """Print the Table-1-like row of a demonstrators artifact."""
    artifact = Demonstrators.resolve(store, ref)
    tiers = artifact.tiers()
    render(demonstrators_table(artifact, tiers), to_stdout=True)
    render(tier_detail_table(tiers), to_stdout=True)


@demonstrators_group.command("list")
@pass_store
@handle_errors
def demonstrators_list(store: Store) -> None:
    """Table 1 of every demonstrators artifact: the store's and those shipped with vpil
    (builtin-*, usable anywhere as builtin/NAME, e.g. --demonstrators builtin/hopper)."""
    listed = [Demonstrators.of(a) for a in store.list(Demonstrators.KIND, shipped=True)]
    render(table1(listed), to_stdout=True)
    for artifact in listed:
        ref = builtin.typed_ref(artifact.name, artifact.version) if artifact.path.is_relative_to(builtin.ROOT) \
            else store.display_ref(artifact)
        measured = ", ".join(f"{p} {artifact.measured_with[p]}" for p in api.PHYSICS if p in artifact.measured_with)
        out.print(f"{ref}: measured with {measured or 'unrecorded versions'}")
        drift = artifact.physics_drift()
        if drift:
            err.print(f"warning: {ref} was measured with "
                      + ", ".join(f"{p} {was}" for p, (was, _) in drift.items()) + "; this machine runs "
                      + ", ".join(f"{p} {now}" for p, (_, now) in drift.items())
                      + ": its episodes and returns may differ (scripts/setup.sh installs the measured versions)",
                      soft_wrap=True)


# -- collect and export --------------------------------------------------------------------


@cli.command("collect")
@config_option(api.CollectConfig, "demonstrators", "--demonstrators", required=True,
               help="demonstrators ref, e.g. hopper-v5-ppo@1")
@config_option(api.CollectConfig, "episodes", "--episodes")
@config_option(api.CollectConfig, "seed", "--seed")
@config_option(api.CollectConfig, "deterministic", "--deterministic/--sampled", default=None)
@config_option(api.CollectConfig, "mcap", "--mcap")
@mcap_scene_options(api.CollectConfig, "mcap_scene.")
@config_option(api.CollectConfig, "name", "--name")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@pass_store
@handle_errors
def collect_command(store: Store, force: bool, **options) -> None:
    """Roll out a pool of trajectories from every tier."""
    result = run_stage(api.run, config_from(api.CollectConfig, options), store, force)
    render(inspect_report.pool_returns_table(result.artifact))
    print_ref(result.artifact)


@cli.command("export")
@click.argument("format_name", type=click.Choice(["minari", "mcap"]))
@click.argument("ref")
@click.argument("directory", type=click.Path(file_okay=False))
@mcap_scene_options(api.McapScene)
@pass_store
@handle_errors
def export_command(store: Store, format_name: str, ref: str, directory: str, **scene) -> None:
    """Export a pool: a Minari dataset (load with minari.load_dataset) or an MCAP log (with the
    robot's poses and frames for Foxglove, if asked)."""
    pool = Pool.resolve(store, ref)
    path = api.export(store, pool, format_name, directory, mcap_scene=config_from(api.McapScene, scene))
    err.print(f"exported {pool.ref} as {format_name} to {path}")
    out.print(str(path))


# -- annotate -------------------------------------------------------------------------------


@cli.group("annotate", invoke_without_command=True)
@config_option(api.AnnotateConfig, "pool", "--pool")
@config_option(api.AnnotateConfig, "alpha", "--alpha", type=float)
@config_option(api.AnnotateConfig, "n_trajectories", "--n-trajectories")
@config_option(api.AnnotateConfig, "mode", "--mode")
@config_option(api.AnnotateConfig, "flip_rate", "--flip-rate")
@config_option(api.AnnotateConfig, "non_expert_mix", "--non-expert-mix", type=str, callback=_fractions,
               help="weights of the non-expert tiers in the drawn pool, e.g. 1,1 (default equal)")
@config_option(api.AnnotateConfig, "labels", "--labels", type=click.Path(), multiple=True, callback=_label_files)
@config_option(api.AnnotateConfig, "seed", "--seed")
@config_option(api.AnnotateConfig, "name", "--name")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@click.pass_context
@handle_errors
def annotate_group(ctx, force: bool, **options):
    """Split a pool into Γ+ and Γ− by vague pairwise comparisons (simulated or human)."""
    if ctx.invoked_subcommand is not None:
        return
    if options["pool"] is None:
        raise InputError("annotate needs --pool REF")
    result = run_stage(api.run, config_from(api.AnnotateConfig, options), ctx.find_object(Store), force)
    for table in inspect_report.annotation_tables(result.artifact):
        render(table)
    print_ref(result.artifact)


@annotate_group.command("export-pairs")
@click.option("--pool", "pool_ref", required=True, help="pool ref")
@parameter_option(api.export_pairs, "n_pairs", "--n", help="number of pairs")
@parameter_option(api.export_pairs, "alpha", "--alpha", type=float,
                  help="draw the episodes with this expert ratio (default: uniformly)")
@parameter_option(api.export_pairs, "seed", "--seed")
@pass_store
@handle_errors
def export_pairs_command(store: Store, pool_ref: str, n_pairs: int, alpha: float | None, seed: int) -> None:
    """Write pairs for a human to label, as JSONL on standard output (add a "verdict" to each)."""
    for pair in api.export_pairs(Pool.resolve(store, pool_ref), n_pairs, seed, alpha):
        click.echo(json.dumps(pair))


# -- label -------------------------------------------------------------------------------------


def _size(ctx, param, value):
    """``320x240`` as (width, height)."""
    if isinstance(value, tuple):
        return value
    try:
        width, height = (int(part) for part in str(value).lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"give WIDTHxHEIGHT, e.g. 320x240, not {value!r}") from None
    return width, height


@cli.group("label")
def label_group() -> None:
    """Vague labels from people: a page that plays two rollouts side by side."""


@label_group.command("serve")
@config_option(api.LabelServeConfig, "pool", "--pool", required=True, help="pool ref")
@config_option(api.LabelServeConfig, "annotator", "--annotator", required=True)
@config_option(api.LabelServeConfig, "out", "--out", type=click.Path(dir_okay=False))
@config_option(api.LabelServeConfig, "pairs", "--pairs", type=click.Path(dir_okay=False))
@config_option(api.LabelServeConfig, "n_pairs", "--n", type=int)
@config_option(api.LabelServeConfig, "seed", "--seed")
@config_option(api.LabelServeConfig, "alpha", "--alpha", type=float)
@config_option(api.LabelServeConfig, "host", "--host")
@config_option(api.LabelServeConfig, "port", "--port")
@config_option(api.LabelServeConfig, "token", "--token")
@click.option("--size", default="320x240", show_default=True, callback=_size, help="image size of the rendered episodes")
@config_option(api.LabelServeConfig, "frames.fps", "--fps")
@pass_store
@handle_errors
def label_serve(store: Store, size: tuple[int, int], **options) -> None:
    """Serve a local page on which a person labels pairs of pool episodes (← → space, U undoes).

    Every answer is appended to --out at once (fsynced), in the format annotate --labels reads;
    restarting with the same --out resumes where the person stopped."""
    config = config_from(api.LabelServeConfig, options, **{"frames.width": size[0], "frames.height": size[1]})
    api.serve_labels(config, store, on_stop=err.print, on_warning=lambda text: err.print(f"warning: {text}", soft_wrap=True),
                     on_ready=lambda url: err.print(
        f"labelling {config.pool} as {config.annotator} into {config.out_path}\nopen {url}\n(Ctrl-C stops; answers are kept)"))


# -- occupancy ----------------------------------------------------------------------------------


@cli.command("occupancy")
@config_option(api.OccupancyConfig, "annotation", "--annotation", required=True, help="annotation ref")
@config_option(api.OccupancyConfig, "gamma", "--gamma")
@config_option(api.OccupancyConfig, "alpha", "--alpha", type=float)
@config_option(api.OccupancyConfig, "name", "--name")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@pass_store
@handle_errors
def occupancy_command(store: Store, force: bool, **options) -> None:
    """Occupancy measures of Γ+ and Γ−, normalisation statistics, and Theorem 2's recovery plot."""
    result = run_stage(api.run, config_from(api.OccupancyConfig, options), store, force)
    m = result.artifact.metrics
    err.print(f"TV distance to the true expert occupancy (2-D PCA histogram): recovered {m.tv_recovered_vs_true_expert:.3f}, "
              f"Γ+ alone {m.tv_gamma_plus_vs_true_expert:.3f}; plot: {result.artifact.path / 'recovery.png'}")
    print_ref(result.artifact)


# -- expert-ratio estimation ------------------------------------------------------------------


def _protocol_option(path: str, *declarations: str, **overrides) -> click.Option:
    """An estimate-alpha option whose default is the protocol's value (named in its help)."""
    setting = path.rsplit(".", 1)[-1]
    values = ", ".join(f"{p} {api.protocol_value(p, setting)}" for p in api.PROTOCOLS)
    return config_option(api.EstimateAlphaConfig, path, *declarations, default=None, show_default=False,
                         help=f"{describe_help(api.EstimateAlphaConfig, path)} [default: the protocol's: {values}]",
                         **overrides)


@cli.command("estimate-alpha")
@config_option(api.EstimateAlphaConfig, "annotation", "--annotation", required=True, help="annotation ref")
@config_option(api.EstimateAlphaConfig, "protocol", "--protocol",
               help="named setting: measured (the most accurate measured: the pair count where the annotation "
                    "records pairs, else Algorithm 1 on one score per trajectory, one iteration, Adam) or paper "
                    "(Algorithm 1 as printed: BBE on per-transition scores, 3 iterations, the paper's decayed "
                    "SGD); the flags below override its values")
@_protocol_option("estimator", "--estimator")
@click.option("--direction", default="under", show_default=True,
              help="under (Γ− inside Γ+, the paper's choice), over (Γ+ inside Γ−), or both; the first is the "
                   "reported α̂")
@_protocol_option("iterations", "--iterations")
@_protocol_option("selection", "--selection")
@_protocol_option("per_episode", "--per-episode")
@_protocol_option("score_level", "--score-level")
@_protocol_option("classifier.optimizer", "--optimizer")
@_protocol_option("bootstrap_resamples", "--bootstrap")
@config_option(api.EstimateAlphaConfig, "seed", "--seed")
@config_option(api.EstimateAlphaConfig, "name", "--name")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@pass_store
@handle_errors
def estimate_alpha_command(store: Store, annotation, protocol, direction, seed, force, **settings) -> None:
    """Estimate the expert ratio α, with an interval: from the annotation's pairs (the pair count,
    the default where it has them) or from Γ+ and Γ− alone (Algorithm 1)."""
    directions = api.DIRECTIONS if direction == "both" else (direction,)
    overrides = {key.rsplit("__", 1)[-1]: value for key, value in settings.items()}
    config = api.estimate_alpha_config(protocol, annotation, seed, directions=directions, **overrides)
    result = run_stage(api.run, config, store, force)
    render(inspect_report.alpha_table(result.artifact))
    for flag in result.artifact.flags:
        err.print(f"warning: {flag}", soft_wrap=True)  # one line each, for grep
    print_ref(result.artifact)


def _sampling_help() -> str:
    defaults = ", ".join(f"{methods} {sampling}" for methods, sampling in api.default_samplings().items())
    return (f"{describe_help(api.TrainConfig, 'adversarial.discriminator.sampling')} "
            f"[default: the objective's own: {defaults}]")


@cli.command("train")
@config_option(api.TrainConfig, "annotation", "--annotation", required=True, multiple=True,
               help=describe_help(api.TrainConfig, "annotation") + " Give several to train on each, together.")
@config_option(api.TrainConfig, "method", "--method", multiple=True, default=("compiler-e",),
               help=describe_help(api.TrainConfig, "method") + " Give several to train each, together.")
@config_option(api.TrainConfig, "env_id", "--env")
@config_option(api.TrainConfig, "alpha", "--alpha", type=float)
@config_option(api.TrainConfig, "alpha_estimate", "--alpha-estimate")
@config_option(api.TrainConfig, "alpha_protocol", "--alpha-protocol", type=click.Choice(api.PROTOCOLS))
@config_option(api.TrainConfig, "accept_flagged_alpha", "--accept-flagged-alpha")
@config_option(api.TrainConfig, "initial_reward", "--initial-reward")
@config_option(api.TrainConfig, "objective", "--objective")
@config_option(api.TrainConfig, "adversarial.reward", "--reward")
@config_option(api.TrainConfig, "steps", "--steps")
@config_option(api.TrainConfig, "adversarial.ppo", "--preset", type=click.Choice(api.PPO_PRESETS), default="default",
               callback=_preset, help="PPO settings of the learner")
@config_option(api.TrainConfig, "eval_every", "--eval-every")
@config_option(api.TrainConfig, "eval_episodes", "--eval-episodes")
@config_option(api.TrainConfig, "checkpoint_every", "--checkpoint-every")
@config_option(api.TrainConfig, "adversarial.discriminator.learning_rate", "--d-lr")
@config_option(api.TrainConfig, "adversarial.discriminator.batch_size", "--d-batch")
@config_option(api.TrainConfig, "adversarial.discriminator.updates", "--d-updates")
@config_option(api.TrainConfig, "adversarial.discriminator.gradient_penalty", "--gradient-penalty")
@config_option(api.TrainConfig, "adversarial.discriminator.entropy_coef", "--d-entropy")
@config_option(api.TrainConfig, "adversarial.discriminator.normalize", "--d-normalize/--no-d-normalize")
@config_option(api.TrainConfig, "adversarial.discriminator.sampling", "--d-sampling", help=_sampling_help())
@config_option(api.TrainConfig, "adversarial.policy_updates_per_round", "--policy-updates-per-round")
@config_option(api.TrainConfig, "seed", "--seed")
@click.option("--seeds", "seeds", default=None, callback=seed_list, metavar="SEED...",
              help=SEEDS_HELP)
@config_option(api.TrainConfig, "name", "--name")
@click.option("--force", is_flag=True, help="make a new version even if this config was run before")
@click.option("--resume", is_flag=True, help="continue this config's killed run from its last checkpoint")
@click.option("--resume-from", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="continue from this checkpoint file (it must be of the same config)")
@pass_store
@handle_errors
def train_command(store: Store, force: bool, resume: bool, resume_from: Path | None, seeds: list[int] | None,
                  **options) -> None:
    """Learn a policy from an annotation: COMPILER, COMPILER-E or a baseline, with evaluation.

    Several --annotation and --method values (with --seeds) train every combination together,
    as a sweep's row: one learner, one set of env workers, each artifact its solo run."""
    annotations, methods = options.pop("annotation"), options.pop("method")
    config = config_from(api.TrainConfig, options, annotation=annotations[0], method=methods[0])
    try:
        if len(annotations) > 1 or len(methods) > 1:
            if resume or resume_from is not None:
                raise InputError("--resume applies to one annotation and method; several train as a row, whose "
                                 "members continue from their checkpoints when run again")
            configs = [dataclasses.replace(config, annotation=a, method=m, seed=seed) for a in annotations
                       for m in methods for seed in (seeds if seeds is not None else [config.seed])]
            with RichProgress() as progress:
                _print_results(api.train_together(configs, store, progress, force, continue_saved=True),
                               inspect_report.policy_table)
            return
        if seeds is not None:
            if resume_from is not None:
                raise InputError("--resume-from names one seed's checkpoint; use --resume with --seeds")
            _run_seeds(config, seeds, store, force, inspect_report.policy_table, resume=resume)
            return
        result = run_stage(functools.partial(api.run, resume=resume, resume_from=resume_from), config, store, force)
    except KeyboardInterrupt as stop:
        kept = getattr(stop, "checkpoint", None)  # where --resume would continue, if a checkpoint was written
        fail("interrupted; nothing was committed; " + (f"the last checkpoint is kept ({kept}): add --resume to continue"
                                                       if kept else "no checkpoint was written yet"), INTERRUPTED)
    _report_alpha(result.artifact)
    render(inspect_report.policy_table([result.artifact]))
    print_ref(result.artifact)


def _run_seeds(config, seeds: list[int], store: Store, force: bool, table, **options) -> None:
    """Run a stage once per seed, the seeds together; print each artifact, then fail if any diverged."""
    with RichProgress() as progress:
        _print_results(api.run_seeds(config, seeds, store, progress, force, **options), table)


def _print_results(results: list, table) -> None:
    """Print each artifact of a batch (a run's seeds, or a row), then fail if any member diverged."""
    written = [r for r in results if not isinstance(r, api.Diverged)]
    for result in written:
        verb = "found existing" if result.reused else "wrote"
        err.print(f"{verb} {result.artifact.kind} {result.artifact.ref} (seed {result.artifact.config['seed']})")
        _report_alpha(result.artifact)
    if written:
        render(table([r.artifact for r in written]))
    for result in written:
        print_ref(result.artifact)
    failed = [r for r in results if isinstance(r, api.Diverged)]
    if failed:
        fail("; ".join(str(f) for f in failed), 1)


def _report_alpha(artifact: Artifact) -> None:
    """α̂ a policy was trained on, with its interval and warnings (nothing for other kinds, or a given α)."""
    m = artifact.metrics if isinstance(artifact, Policy) else None
    if m is not None and m.alpha_protocol:
        interval = m.alpha_interval
        shown = f" (95 % interval {interval[0]:.3f}–{interval[1]:.3f})" if interval else ""
        err.print(f"α̂ = {m.alpha:.3f}{shown}, estimated with estimate-alpha's {m.alpha_protocol} protocol")
        for flag in m.alpha_flags:
            err.print(f"warning: {flag}", soft_wrap=True)  # one line each, for grep
        if m.alpha_flags:
            err.print(f"note: {ALPHA_ERROR_COST}", soft_wrap=True)


@cli.command("evaluate")
@click.argument("policy_ref")
@parameter_option(api.evaluate, "episodes", "--episodes", help="evaluation episodes")
@parameter_option(api.evaluate, "seed", "--seed", type=int, help="evaluation seed stream (default: the training run's)")
@click.option("--stochastic", is_flag=True, help="sample actions instead of taking the mean")
@click.option("--mcap", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="log the evaluation episodes to this new MCAP file")
@mcap_scene_options(api.McapScene)
@pass_store
@handle_errors
def evaluate_command(store: Store, policy_ref, episodes, seed, stochastic, mcap, **scene) -> None:
    """Re-run the evaluation of a trained policy."""
    result = api.evaluate(store, policy_ref, episodes=episodes, seed=seed, deterministic=not stochastic, mcap=mcap,
                          mcap_scene=config_from(api.McapScene, scene))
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
@parameter_option(inspect_report.inspect, "max_steps", "--max-steps", help="steps printed with --episode")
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
@click.argument("kind", required=False, type=click.Choice(api.KINDS))
@pass_store
@handle_errors
def ls_command(store: Store, kind: str | None) -> None:
    """List artifacts, optionally of one kind."""
    broken: list[str] = []
    artifacts = store.list(kind, broken)
    if artifacts:
        render(artifacts_table(artifacts), to_stdout=True)
    elif not broken:
        err.print(f"no artifacts in {store.root}")
    for problem in broken:
        err.print(f"broken: {problem}", soft_wrap=True)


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
@click.option("--shallow", is_flag=True, help="check this artifact only, not the inputs it was made from")
@pass_store
@handle_errors
def verify_command(store: Store, ref: str, shallow: bool) -> None:
    """Re-hash every file of an artifact and of its whole lineage, recompute fingerprints, check inputs."""
    artifact = store.resolve(ref)
    checked: set[tuple[str, str]] = set()
    problems = store.verify(artifact, deep=not shallow, checked=checked)
    if problems:
        raise InputError(f"{artifact.kind} {artifact.ref} failed verification ({len(problems)} problem"
                         f"{'s' if len(problems) > 1 else ''}): " + "; ".join(problems))
    scope = "this artifact only (--shallow)" if shallow else f"and its {len(checked) - 1} inputs down the lineage"
    out.print(f"{artifact.kind} {artifact.ref}: {len(artifact.manifest['files'])} files intact, fingerprint matches, "
              f"{scope}")


@cli.command("gc")
@pass_store
@handle_errors
def gc_command(store: Store) -> None:
    """Remove drafts that killed stages left behind, and killed sweeps' markers (a live one's are kept)."""
    removed = store.remove_stale_drafts()
    markers = sweep_runner.remove_stale_markers(store)
    for path in [*removed, *markers]:
        err.print(f"removed {path}")
    out.print(f"{len(removed)} stale draft{'s' if len(removed) != 1 else ''} and {len(markers)} stale sweep "
              f"marker{'s' if len(markers) != 1 else ''} removed from {store.root}")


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
@config_option(DemoConfig, "env_id", "--env")
@config_option(DemoConfig, "alpha", "--alpha")
@config_option(DemoConfig, "steps", "--steps", type=int)
@config_option(DemoConfig, "episodes", "--episodes", type=int)
@config_option(DemoConfig, "seed", "--seed")
@config_option(DemoConfig, "plot", "--plot")
@pass_store
@handle_errors
def demo_command(store: Store, **options) -> None:
    """The paper's point end to end on a shipped demonstrator: at α = 0.1, COMPILER-E (α
    estimated, never the truth) against GAIL and BC on Γ+; the outcome table and a PNG."""
    from vpil_cli.main import RichProgress

    with RichProgress() as progress:
        summary = run_demo(config_from(DemoConfig, options), store, progress)
    for block in summary.tables:
        render(block, to_stdout=True)
    for line in summary.lines:
        out.print(line)
    print_ref(summary.last)


# -- sweeps ----------------------------------------------------------------------------------


@cli.command("sweep")
@click.argument("spec_file", required=False, type=click.Path(dir_okay=False))
@click.option("--example", "example_name", type=click.Choice(sorted(sweep_spec.EXAMPLES)), default=None,
              help="a built-in spec: small (this 2-core machine, under an hour) or paper (the paper's grid)")
@click.option("--dry-run", is_flag=True, help="print the tasks, what the store holds and the cost left; run nothing")
@click.option("--backend", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local processes, or a Ray cluster (pip install 'vpil[ray]')")
@click.option("--address", default=None,
              help="the Ray cluster's HOST:PORT (default: start Ray on this machine, listening on 127.0.0.1 only). "
                   "A cluster's Ray has no authentication: anyone who reaches that address can run code on its nodes, "
                   "so keep it on a network only you use")
@click.option("--workers", type=int, default=None, help="tasks at once (default: one per two cores)")
@click.option("--one-cell-per-process", "cells", is_flag=True,
              help="train each cell (one method at one α, its seeds) in a process of its own, not an env's cells "
                   "together as rows: for comparison and debugging")
@click.option("--row-members", type=int, default=None,
              help="members a row holds at most (default: what memory allows): smaller rows end sooner")
@click.option("--hours", type=float, default=None,
              help="start no training that would end past this many hours from now (at the rate the dry run "
                   "prices): what is left waits for the next run")
@click.option("--amend", is_flag=True,
              help="the spec replaces another one the store holds under its name (a budget raised, an env's "
                   "settings changed, a method added): the finished tasks it changes run again, their "
                   "artifacts stay in the store; without it another spec is refused")
@pass_store
@handle_errors
def sweep_command(store: Store, spec_file: str | None, example_name: str | None, dry_run: bool, backend: str,
                  address: str | None, workers: int | None, cells: bool, row_members: int | None,
                  hours: float | None, amend: bool) -> None:
    """Run a grid of cells (TOML spec, docs/guide.md "Sweeps"): shared upstream work once, an
    env's cells trained together as rows (every method, α and seed in one learner), resumable;
    the sweep's name is the last line."""
    spec = sweep_spec.choose(spec_file, example_name)
    if dry_run:
        tasks, outcomes, changed = sweep_runner.plan(spec, store, amend)
        _print_amendment(changed)
        render(tasks_table(tasks, outcomes), to_stdout=True)
        render(plan_table(tasks, outcomes), to_stdout=True)
        seconds = sweep_runner.estimate_seconds(spec, tasks, outcomes, store, rows=not cells)
        rate, source = sweep_runner.training_rate(store, rows=not cells)
        out.print(f"training left: about {seconds / 3600:,.1f} hours on one process, "
                  f"{'one cell per process' if cells else 'in rows'}, at {rate:,.0f} env steps/s ({source}; "
                  "pools, estimates and evaluation not counted)")
        out.print(spec.name)
        return
    if workers is not None and workers < 1:
        raise InputError(f"--workers must be positive, got {workers}")
    sweep_runner.check_limits(row_members, hours)
    if amend:  # recorded before the run starts, so that it is said before hours of training (run() finds it so)
        _print_amendment(sweep_runner.Journal(store, spec.name).start(spec, amend_on=store))
    runner = (sweep_runner.LocalBackend(workers) if backend == "local"
              else sweep_runner.RayBackend(address, workers))
    try:
        with RichProgress() as progress:
            result = sweep_runner.run(spec, store, runner, progress, rows=not cells, row_members=row_members,
                                      hours=hours, amend=amend)
    except KeyboardInterrupt:
        fail(f"interrupted: the finished tasks are in the store (journal {store.root / 'sweeps' / spec.name}); "
             "run the sweep again to continue", INTERRUPTED)
    render(plan_table(result.tasks, result.outcomes))
    if result.failed:
        render(tasks_table(result.tasks, result.outcomes, only_open=True))
    if result.postponed:
        err.print(f"{len(result.postponed)} train tasks left for the next run (--hours {hours:g}): run the sweep again")
    err.print(f"journal: {result.journal / 'journal.jsonl'}; report: vpil report {spec.name}")
    out.print(spec.name)
    if result.failed:
        raise SystemExit(1)


def _print_amendment(changed: list[str]) -> None:
    if changed:
        err.print(f"--amend: {len(changed)} finished tasks change and run again (their artifacts stay in the "
                  f"store), the first: {changed[0]}")


@cli.command("report")
@click.argument("sweep")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="the new folder to write (default: vpil-report-SWEEP)")
@pass_store
@handle_errors
def report_command(store: Store, sweep: str, out_dir: str | None) -> None:
    """The report of a sweep from the store alone (nothing is re-run): Tables 1 and 2 beside the
    paper's, learning curves, Figures 3 and 4, as Markdown, CSV, PNG and one HTML page."""
    report = sweep_report.gather(store, sweep)
    folder = sweep_report.write(report, Path(out_dir or f"vpil-report-{sweep}"))
    if report.missing or report.failures:
        err.print(f"the sweep is not complete: {len(report.missing)} tasks not run yet, {len(report.failures)} failed "
                  "(listed in the report)")
    out.print(str((folder / "report.html").absolute()))


def _amended(carried: sweep_carry.Carried) -> str:
    return f", the spec of {', '.join(carried.amended)} amended" if carried.amended else ""


@cli.command("pack")
@click.argument("sweep")
@click.argument("folder", type=click.Path(file_okay=False))
@pass_store
@handle_errors
def pack_command(store: Store, sweep: str, folder: str) -> None:
    """Carry a sweep's results to another store: add its finished artifacts, what they were
    made from, its spec and its journal to the pack FOLDER (made, or grown). Pools travel as
    their manifests alone: `vpil unpack` collects them again and checks every byte."""
    carried = sweep_carry.pack(store, sweep, Path(folder))
    out.print(f"{len(carried.placed)} artifacts packed, {len(carried.present)} already in the pack, "
              f"{carried.journal_lines} journal lines added{_amended(carried)}: {Path(folder).absolute()}")


@cli.command("unpack")
@click.argument("folder", type=click.Path(file_okay=False, exists=True))
@pass_store
@handle_errors
def unpack_command(store: Store, folder: str) -> None:
    """Place a pack's artifacts in this store (its pools collected again, and placed only where
    every file is byte for byte the packed one), and its sweeps' specs and journals; then
    `vpil sweep` goes on where the packed store left off and `vpil report` sees it all."""
    with RichProgress() as progress:
        carried = sweep_carry.unpack(store, Path(folder), progress)
    out.print(f"{len(carried.placed)} artifacts placed ({len(carried.rebuilt)} pools collected again and identical), "
              f"{len(carried.present)} already in the store, {carried.journal_lines} journal lines added"
              f"{_amended(carried)}: {store.root}")
