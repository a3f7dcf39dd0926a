"""``vpil inspect``: what is inside an MCAP log, an HDF5 pool, or an artifact.

Returns blocks for the CLI to print: strings (preformatted lines) and :class:`RowTable`s.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Union

import numpy as np

from vpil_data.artifacts.store import Artifact, Store
from vpil_data.errors import InputError
from vpil_data.formats import mcap_log, mcap_scene, pool_hdf5
from vpil_data.formats.episode import Episode
from vpil_data.kinds import AlphaEstimate, Annotation, Policy, Pool
from vpil_data.report.tables import RowTable, mean_std

Block = Union[str, RowTable]


def inspect(target: str, store: Store, episode: int | None = None, max_steps: int = 50) -> list[Block]:
    """Blocks describing ``target``: a path to a .mcap, .h5 or artifact folder, or a ref."""
    if max_steps < 1:
        raise InputError(f"--max-steps must be positive, got {max_steps}")
    path = Path(target)
    if path.is_dir():
        if not (path / "manifest.json").is_file():
            raise InputError(f"{path} is a folder but not an artifact (it has no manifest.json)")
        return _artifact_blocks(_artifact_at(path), episode, max_steps)
    if path.is_file():
        suffix = path.suffix.lower()
        if suffix == ".mcap":
            summary = mcap_log.summarise(path)
            blocks: list[Block] = [mcap_log.format_summary(summary)]
            drawn = scene_table(summary)
            if drawn.rows:
                blocks.append(drawn)
            if episode is not None:
                blocks.append(episode_table(mcap_log.read_episode(path, episode), max_steps))
            return blocks
        if suffix in (".h5", ".hdf5"):
            return pool_blocks(path, episode, max_steps)
        raise InputError(f"cannot inspect {path}: expected a .mcap or .h5 file, an artifact folder, or a ref")
    if path.suffix.lower() in (".mcap", ".h5", ".hdf5"):
        raise InputError(f"cannot inspect {path}: not a regular file (a pipe, a device)" if path.exists()
                         else f"no such file {path}")
    return _artifact_blocks(store.resolve(target), episode, max_steps)


def scene_table(summary: dict[str, Any]) -> RowTable:
    """The channels of an MCAP log that Foxglove draws the robot from (body poses, frames), each
    with its schema, message count and meaning; no rows when the log has none.

    :param summary: :func:`~vpil_data.formats.mcap_log.summarise` of the log.
    """
    table = RowTable("robot for Foxglove", ["topic", "schema", "messages", "meaning"])
    for channel in summary["channels"]:
        if mcap_scene.TOPICS.get(channel["topic"]) == channel["schema"]:
            table.rows.append([channel["topic"], channel["schema"], f"{channel['messages']:,}",
                               mcap_scene.MEANINGS[channel["topic"]]])
    return table


def _artifact_at(folder: Path) -> Artifact:
    """The artifact in ``<store>/<kind>/<name>/<version>/``."""
    folder = folder.resolve()
    version, name, kind = folder.name, folder.parent.name, folder.parent.parent.name
    return Store(folder.parent.parent.parent).resolve(f"{kind}/{name}@{version}")


def _artifact_blocks(artifact: Artifact, episode: int | None, max_steps: int) -> list[Block]:
    blocks = manifest_blocks(artifact)
    if artifact.kind == "pool":
        blocks += pool_blocks(Pool.of(artifact).trajectories_file, episode, max_steps)
    elif episode is not None:
        raise InputError(f"--episode needs a pool or a trajectory file, not a {artifact.kind}")
    return blocks


def manifest_blocks(artifact: Artifact) -> list[Block]:
    m = artifact.manifest
    lines = [f"{'kind:':<14}{m['kind']}", f"{'ref:':<14}{m['ref']}", f"{'path:':<14}{artifact.path}",
             f"{'created:':<14}{m['created']}", f"{'vpil:':<14}{m['vpil_version']}",
             f"{'fingerprint:':<14}{m['fingerprint'][:16]}…"]
    lines += [f"{'input:':<14}{i['kind']} {i['ref']}" for i in m["inputs"]]
    config = RowTable("config", ["key", "value"], [[k, json.dumps(v)] for k, v in sorted(m["config"].items())])
    files = RowTable("files", ["file", "size", "sha256"],
                     [[name, f"{f['size']:,}", f["sha256"][:16] + "…"] for name, f in sorted(m["files"].items())])
    metrics = RowTable("metrics", ["key", "value"], [[k, json.dumps(v)] for k, v in sorted(m["metrics"].items())])
    blocks: list[Block] = ["\n".join(lines), config, files, metrics]
    if artifact.kind == "annotation":
        blocks += annotation_tables(artifact)
    if artifact.kind == "alpha-estimate":
        blocks.append(alpha_table(artifact))
    return blocks


def annotation_tables(annotation: Artifact) -> list[RowTable]:
    """What ``vpil annotate`` and ``vpil show`` print of an annotation: Γ±, and the
    annotators' agreement when several label files were combined."""
    agreement = Annotation.of(annotation).metrics.annotator_agreement
    return [annotation_table(annotation)] + ([agreement_table(agreement)] if agreement else [])


def agreement_table(agreement: list[dict]) -> RowTable:
    """Cohen's κ of every two annotators (the metrics' ``annotator_agreement``)."""
    return RowTable("annotator agreement on the pairs both labelled (Cohen's κ)",
                    ["annotators", "shared pairs", "observed p_o", "chance p_e", "κ"],
                    [[" & ".join(a["annotators"]), a["shared_pairs"], _or_dash(a["observed_agreement"]),
                      _or_dash(a["chance_agreement"]), _or_dash(a["kappa"])] for a in agreement])


def _or_dash(value: float | None) -> str:
    """A fraction to three decimals; "-" for None (two annotators who share no pair)."""
    return "-" if value is None else f"{value:.3f}"


def annotation_table(annotation: Artifact) -> RowTable:
    """Γ± sizes and their realised expert fractions next to the expected ones (reads the truth)."""
    annotation = Annotation.of(annotation)
    truth = annotation.truth()
    expected = truth.get("expected_expert_fraction", {})
    m = annotation.metrics
    table = RowTable(f"annotation {annotation.ref}: {m.source}, {m.pairs} pairs "
                     f"({m.decided_pairs} decided, {m.tied_pairs} ties), realised α {truth['realised_alpha']:.3f}",
                     ["set", "episodes", "expert fraction", "expected (i.i.d. pairs)"])
    for side, label, episodes in (("gamma_plus", "Γ+", m.gamma_plus), ("gamma_minus", "Γ−", m.gamma_minus)):
        table.rows.append([label, episodes, f"{truth['realised_expert_fraction'][side]:.3f}",
                           f"{expected[side]:.3f}" if side in expected else "-"])
    return table


def pool_blocks(path: Path, episode: int | None, max_steps: int) -> list[Block]:
    summary = pool_hdf5.summarise(path)
    lines = [f"{'file:':<13}{summary['file']}", f"{'size:':<13}{summary['size_bytes']:,} bytes",
             f"{'episodes:':<13}{summary['episodes']}", f"{'steps:':<13}{summary['total_steps']:,}"]
    datasets = RowTable("datasets (per episode)", ["dataset", "dtype", "shape"],
                        [[name, d["dtype"], "(" + ", ".join(map(str, d["shape"])) + ")"]
                         for name, d in summary["datasets"].items()])
    tiers = RowTable("returns per tier", ["tier", "episodes", "return", "min", "max", "mean length"])
    for tier, r in summary["returns"].items():
        tiers.rows.append([tier, r["count"], mean_std(r["mean"], r["std"]), f"{r['min']:,.1f}", f"{r['max']:,.1f}",
                           f"{summary['lengths'][tier]['mean']:.1f}"])
    blocks: list[Block] = ["\n".join(lines), datasets, tiers]
    if episode is not None:
        blocks.append(episode_table(pool_hdf5.read_episode(path, episode), max_steps))
    return blocks


def episode_table(episode: Episode, max_steps: int) -> RowTable:
    """One row per step: t, observation, action, reward, flags (first ``max_steps`` steps)."""
    title = (f"episode {episode.episode_id}: tier {episode.tier}, {episode.demonstrator}, seed {episode.seed}, "
             f"{episode.length} steps, return {episode.total_return:,.2f}")
    table = RowTable(title, ["t", "observation", "action", "reward", "terminated", "truncated"])
    shown = min(max_steps, episode.length)
    for t in range(shown):
        table.rows.append([t, _vector(episode.observations[t]), _vector(episode.actions[t]), f"{episode.rewards[t]:.3f}",
                           bool(episode.terminations[t]), bool(episode.truncations[t])])
    if shown < episode.length:
        table.rows.append(["…", f"{episode.length - shown} more steps (--max-steps)", "", "", "", ""])
    table.rows.append([episode.length, _vector(episode.observations[-1]), "(last observation)", "", "", ""])
    return table


def _vector(values: np.ndarray) -> str:
    return " ".join(f"{v:+.3f}" for v in values)


def pool_returns_table(pool: Artifact) -> RowTable:
    table = RowTable(f"pool {pool.ref}", ["tier", "episodes", "return"])
    for tier, v in Pool.of(pool).metrics.tiers.items():
        table.rows.append([tier, v.episodes, mean_std(v.return_mean, v.return_std)])
    return table


def alpha_table(estimate: Artifact) -> RowTable:
    """α̂ per direction and iteration, the final one with its bootstrap interval (the estimate
    never saw the truth; this table does not either)."""
    estimate = AlphaEstimate.of(estimate)
    counted = estimate.pair_count()
    if counted is not None:
        return _pair_count_table(estimate, counted)
    results, protocol = estimate.results(), estimate.protocol
    table = RowTable(f"alpha-estimate {estimate.ref} ({estimate.estimator}, protocol {protocol})",
                     ["direction", "iteration", "β̂", "α̂", "α̂ interval", "|D+|", "|D−|", "held-out AUC",
                      "classifier epochs"])
    for r in results:
        for t in r["trace"]:
            final = t is r["trace"][-1]
            table.rows.append([r["direction"], t["iteration"], f"{t['beta']:.4f}", f"{t['alpha']:.4f}"
                               + (" (clipped)" if t["clipped"] else ""), _interval(r) if final else "",
                               t["train_plus"], t["train_minus"], f"{t['held_out_auc']:.3f}", t["classifier_epochs"]])
    return table


def _pair_count_table(estimate: AlphaEstimate, counted: dict) -> RowTable:
    table = RowTable(f"alpha-estimate {estimate.ref} (pair count, protocol {estimate.protocol})",
                     ["pairs", "decided", "tied", "expert ties", "α̂", "α̂ interval", "held-out AUC (decided sides)"])
    auc = counted["held_out_auc"]
    table.rows.append([counted["pairs"], counted["decided"], counted["tied"], counted["tied_expert_pairs"],
                       f"{counted['alpha']:.4f}" + (" (clipped)" if counted["clipped"] else ""), _interval(counted),
                       "—" if auc is None else f"{auc:.3f}"])
    return table


def _interval(result: dict) -> str:
    """A direction's bootstrap interval of α̂, e.g. "[0.210, 0.320] (95%)", or "—" without one."""
    if result.get("alpha_interval") is None:
        return "—"
    low, high = result["alpha_interval"]
    return f"[{low:.3f}, {high:.3f}] ({result['interval_level']:.0%})"


def policy_table(policies: list[Artifact]) -> RowTable:
    """One row per trained policy: method, α used, raw returns with their normalised values
    in brackets, each against the expert tier measured in the same action mode."""
    table = RowTable("trained policies (normalised: random 0, the expert tier in the same action mode 1)",
                     ["policy", "method", "α", "sampling", "deterministic eval", "stochastic eval",
                      "last 100 training", "env steps", "wall s"])

    def cell(raw, normalised, spread=None) -> str:
        if raw is None:
            return "—"
        return f"{raw:.1f}" + (f" ± {spread:.1f}" if spread is not None else "") + \
            (f" [{normalised:.2f}]" if normalised is not None else "")

    for p in policies:
        m = Policy.of(p).metrics
        alpha = "—" if m.alpha is None else f"{m.alpha:.3f}"
        table.rows.append([
            p.ref, m.method + (" (reference)" if m.objective == "compiler-reference" else ""), alpha,
            m.discriminator_sampling or "—",
            cell(m.final_return_mean, m.final_normalised_return, m.final_return_std),
            cell(m.final_stochastic_return_mean, m.final_stochastic_normalised_return, m.final_stochastic_return_std),
            cell(m.train_return_last100, m.train_normalised_last100),
            f"{m.env_steps:,}", m.wall_time_s])
    return table
