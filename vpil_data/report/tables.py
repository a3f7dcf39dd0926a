"""Row tables (a title, column names, rows of cells) built from artifacts."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from vpil_data import builtin
from vpil_data.artifacts.store import Artifact
from vpil_data.errors import InputError
from vpil_data.kinds import Demonstrators, Pool


@dataclass
class RowTable:
    title: str
    columns: list[str]
    rows: list[list[Any]] = field(default_factory=list)


def mean_std(mean: float, std: float) -> str:
    return f"{mean:,.2f} ± {std:,.2f}"


def demonstrators_table(artifact: Demonstrators, tiers: list[dict]) -> RowTable:
    """The paper's Table 1 row for one env: S and A dimensions, each tier's return."""
    metrics = artifact.metrics
    names = [t["tier"] for t in tiers]
    table = RowTable(f"demonstrators {artifact.ref} ({artifact.config['env_id']})",
                     ["env", "dim S", "dim A", *names])
    table.rows.append([artifact.config["env_id"], metrics.obs_dim, metrics.act_dim,
                       *(mean_std(t["return_mean"], t["return_std"]) for t in tiers)])
    return table


def table1(artifacts: list[Artifact]) -> RowTable:
    """The paper's Table 1 over several demonstrators artifacts: per env the dims of S and A
    and each tier's return mean ± std (a non-expert's share of the expert's in brackets).
    Shipped artifacts are named as they are typed, ``builtin/NAME@version``."""
    artifacts = [Demonstrators.of(a) for a in artifacts]
    width = max((len(a.metrics.tiers) for a in artifacts), default=3)
    names = [f"non-expert-{k + 1}" for k in range(width - 1)] + ["expert"]
    table = RowTable("demonstrators (Table 1)", ["ref", "env", "algo", "dim S", "dim A", *names, "episodes per tier"])
    for a in artifacts:
        tiers = a.metrics.tiers
        expert = tiers["expert"].return_mean if "expert" in tiers else None
        cells = []
        for name in names:
            tier = tiers.get(name)
            if tier is None:
                cells.append("—")
                continue
            share = f" ({tier.return_mean / expert:.0%})" if name != "expert" and expert else ""
            cells.append(mean_std(tier.return_mean, tier.return_std) + share)
        shipped = a.path.is_relative_to(builtin.ROOT)
        ref = builtin.typed_ref(a.name, a.version) if shipped else a.ref
        table.rows.append([ref, a.config["env_id"], a.config.get("algo", "ppo"), a.metrics.obs_dim,
                           a.metrics.act_dim, *cells, a.config.get("eval_episodes", "")])
    warned = [a.tier_warnings() for a in artifacts]
    if any(warned):  # a column only where some tiers need it, so Table 1 of good tiers stays the paper's
        table.columns.append("tiers")
        for row, warnings in zip(table.rows, warned):
            row.append("; ".join(sorted({w.split(":")[0] for w in warnings})) or "ordered")
    return table


def tier_detail_table(tiers: list[dict]) -> RowTable:
    """Every tier, with its return in both action modes where measured (artifacts made before
    that have only the configured mode's)."""
    table = RowTable("tiers", ["tier", "checkpoint step", "target", "return", "min", "max", "episodes", "mean length",
                               "sampled actions", "mean action"])
    for t in tiers:
        modes = [mean_std(t[f"{mode}_return_mean"], t[f"{mode}_return_std"]) if t.get(f"{mode}_return_mean") is not None
                 else "—" for mode in ("stochastic", "deterministic")]
        table.rows.append([t["tier"], t["checkpoint_step"], f"{t['target_fraction']:.0%} of expert",
                           mean_std(t["return_mean"], t["return_std"]), f"{t['return_min']:,.1f}",
                           f"{t['return_max']:,.1f}", t["episodes"], f"{t['length_mean']:.1f}", *modes])
    return table


def artifacts_table(artifacts: list[Artifact]) -> RowTable:
    table = RowTable("artifacts", ["kind", "ref", "created", "inputs", "summary"])
    for a in artifacts:
        table.rows.append([a.kind, a.ref, a.manifest["created"], ", ".join(i["ref"] for i in a.manifest["inputs"]),
                           summary_line(a)])
    return table


def summary_line(artifact: Artifact) -> str:
    kind = {Demonstrators.KIND: Demonstrators, Pool.KIND: Pool}.get(artifact.kind)
    try:
        tiers = kind.of(artifact).metrics.tiers if kind else {}
    except InputError:  # a broken manifest: ls lists the artifact all the same
        return ""
    return "  ".join(f"{tier} {v.return_mean:,.0f}" for tier, v in tiers.items())
