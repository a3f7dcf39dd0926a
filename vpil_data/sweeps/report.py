"""A sweep's tables and its report: what ``vpil sweep`` prints and ``vpil report`` writes, from the store alone."""

from __future__ import annotations

import base64
import csv
import json
import os
import re
import shutil
from dataclasses import dataclass, field
from html import escape
from pathlib import Path
from typing import Any, Callable

import numpy as np

from vpil_data.artifacts.store import Store, slug
from vpil_data.errors import InputError
from vpil_data.imitation import registry
from vpil_data.kinds import AlphaEstimate, Demonstrators, Policy
from vpil_data.report import plots
from vpil_data.report.significance import welch
from vpil_data.report.tables import RowTable, mean_std, table1
from vpil_data.mpe.algorithm1 import DIRECTIONS
from vpil_data.sweeps.grid import STAGES, Outcome, Task
from vpil_data.sweeps.runner import Journal, lookup
from vpil_data.sweeps.spec import PAPER_STEPS, SweepSpec
from vpil_data.stages.estimate_alpha import PAIRS


def plan_table(tasks: list[Task], outcomes: dict[str, Outcome]) -> RowTable:
    """Per stage: tasks, those the store holds, those left to run (and failed, after a run)."""
    table = RowTable("sweep tasks", ["stage", "tasks", "in the store", "to run", "failed"])
    for stage in STAGES:
        mine = [outcomes[t.key] for t in tasks if t.stage == stage]
        if mine:
            done = sum(o.status == "done" for o in mine)
            failed = sum(o.status == "failed" for o in mine)
            table.rows.append([stage, len(mine), done, len(mine) - done - failed, failed])
    return table


def tasks_table(tasks: list[Task], outcomes: dict[str, Outcome], only_open: bool = False) -> RowTable:
    """One row per task: its key, status and refs or error."""
    table = RowTable("sweep cells", ["task", "status", "artifacts or error"])
    for task in tasks:
        outcome = outcomes[task.key]
        if only_open and outcome.status == "done":
            continue
        what = "; ".join(f"{k}: {v}" if k else v for k, v in (outcome.errors or outcome.refs).items())
        table.rows.append([task.key, outcome.status, what])
    return table


# -- the report of a sweep -------------------------------------------------------------------

PAPER_TABLES = Path(__file__).with_name("paper_tables.json")
"""The paper's Table 1 and Table 2, transcribed (the file names its source and its uncertain cells)."""


@dataclass
class Cell:
    """One Table 2 cell: a method at an env and α, over the seeds found."""

    env_id: str
    alpha: float
    method: str
    returns: list[float]
    seeds_wanted: int
    paper: tuple[float, float] | None
    diverged: tuple[str, ...] = ()  # seeds that diverged (a result, not work left)
    wall_time_s: float | None = None  # what training its seeds took, all batches together
    normalised: list[float] = field(default_factory=list)  # the returns normalised: random policy 0, expert tier 1

    @property
    def mean(self) -> float:
        return float(np.mean(self.returns))

    @property
    def std(self) -> float:
        return float(np.std(self.returns))

    def text(self) -> str:
        lost = f"; seed {', '.join(self.diverged)} diverged" if self.diverged else ""
        if not self.returns:
            return f"missing{lost}"
        partial = "" if self.complete else f" ({len(self.returns)}/{self.seeds_wanted} seeds{lost})"
        return f"{mean_std(self.mean, self.std)}{partial}"

    @property
    def complete(self) -> bool:
        return len(self.returns) == self.seeds_wanted


@dataclass
class SweepReport:
    """What ``vpil report`` writes, gathered from the store alone."""

    spec: SweepSpec
    tasks: list[Task]
    outcomes: dict[str, Outcome]
    failures: dict[str, str]
    table1: RowTable
    cells: list[Cell]
    curves: dict[tuple[str, float], tuple[dict[str, list[list[dict]]], dict[str, float]]]
    estimates: dict[str, dict[str, dict[str, list[tuple[float, float]]]]]  # env -> estimator -> direction -> points
    noise: dict[str, list[tuple[float, float, float]]]  # "env α=…" -> (ε, normalised return, fraction of ε = 0's)
    store: Store  # what it was gathered from: the report is written outside it

    @property
    def missing(self) -> list[str]:
        return [t.key for t in self.tasks if self.outcomes[t.key].status != "done" and t.key not in self.failures]


def gather(store: Store, name: str) -> SweepReport:
    """Everything the report shows, from the store: the sweep's spec and journal, and the
    artifacts its tasks made (found by their configs, so nothing is re-run)."""
    journal = Journal(store, name)
    spec = journal.spec()
    tasks, outcomes = lookup(spec, store, journal)
    failures: dict[str, str] = {}
    for entry in journal.entries():  # the latest line of a task wins
        failures.pop(entry["key"], None)
        if entry["status"] == "failed" and entry["key"] in outcomes and outcomes[entry["key"]].status != "done":
            failures[entry["key"]] = "; ".join(entry["errors"].values())
    paper = json.loads(PAPER_TABLES.read_text())
    demonstrators = {t.env_id: Demonstrators.resolve(store, outcomes[t.key].ref) for t in tasks
                     if t.stage == "demonstrators" and outcomes[t.key].status == "done"}
    table = table1(list(demonstrators.values()))
    for env_id in spec.envs:
        row = paper["table1"].get(env_id)
        if row:
            tiers = [mean_std(*row["tiers"][k]) for k in ("non-expert-1", "non-expert-2", "expert")]
            table.rows.append(["paper", env_id, "DDPG", row["obs_dim"], row["act_dim"], *tiers, ""])
    policies = {t.key: [Policy.resolve(store, ref) for ref in outcomes[t.key].refs.values()]
                for t in tasks if t.stage == "train"}
    cells, curves, noise = [], {}, {}
    for t in tasks:
        if t.stage != "train":
            continue
        found = policies[t.key]
        if not t.epsilon:
            returns, normalised = [p.metrics.final_return_mean for p in found], [p.metrics.final_normalised_return for p in found]
            learned = [p.curve() for p in found]  # read once: a cell trained once stands at each α
            tiers = ({tier["tier"]: tier["deterministic_return_mean"] for tier in demonstrators[t.env_id].tiers()}
                     if found else {})
            for alpha in (t.alpha, *t.also_at):  # its wall time counts once
                value = paper["table2"].get(t.env_id, {}).get(t.method, {}).get(f"{alpha:g}")
                cells.append(Cell(t.env_id, alpha, t.method, returns, len(t.seeds), tuple(value) if value else None,
                                  tuple(outcomes[t.key].errors), _wall_time(found) if alpha == t.alpha else None,
                                  normalised))
                if found:
                    curves.setdefault((t.env_id, alpha), ({}, tiers))[0][t.method] = learned
        elif found:
            noise.setdefault((t.env_id, t.alpha), []).append((t.epsilon, _normalised(found)))
    compiler_at = {(t.env_id, t.alpha): policies[t.key] for t in tasks
                   if t.stage == "train" and t.method == registry.NOISY_ALPHA and not t.epsilon}
    fractions: dict[str, list[tuple[float, float, float]]] = {}
    for (env_id, alpha), points in noise.items():
        # normalised returns (random policy 0, expert tier 1) as a fraction of ε = 0's: a ratio
        # of raw returns would mean nothing where they can be negative
        reference = _normalised(compiler_at.get((env_id, alpha), []))
        fraction = (lambda r: r / reference) if reference > 0 else (lambda r: float("nan"))
        fractions[f"{env_id} α={alpha:g}"] = sorted([(0.0, reference, fraction(reference))]
                                                   + [(e, r, fraction(r)) for e, r in points])
    estimates: dict[str, dict[str, dict[str, list[tuple[float, float]]]]] = {}
    for t in tasks:
        if t.stage == "estimate" and outcomes[t.key].status == "done":
            metrics = AlphaEstimate.resolve(store, outcomes[t.key].ref).metrics
            # the pair count has no direction: one reading, "count"
            readings = {"count": metrics.alpha} if metrics.estimator == PAIRS else \
                {direction: metrics.alpha_of(direction) for direction in DIRECTIONS}
            for direction, alpha_hat in readings.items():
                estimates.setdefault(t.env_id, {}).setdefault(t.estimator, {}).setdefault(direction, []).append(
                    (t.alpha, alpha_hat))
    return SweepReport(spec, tasks, outcomes, failures, table, cells, curves, estimates, fractions, store)


def _wall_time(policies: list[Policy]) -> float | None:
    """Seconds that training ``policies`` took: members trained together (a cell's seeds, or a
    row's cells) share one learner's time, which each records; each policy counts its share."""
    times = [p.metrics.wall_time_s / (p.metrics.members_together or len(p.metrics.seeds_together or [0]))
             for p in policies if p.metrics.wall_time_s is not None]
    return float(sum(times)) if times else None


def wall_times(report: SweepReport) -> RowTable:
    """Minutes of training per cell (all its seeds), per method and env × α: for planning."""
    columns = [(e, a) for e in report.spec.envs for a in report.spec.alphas]
    table = RowTable("Wall time per cell: minutes to train all its seeds (members trained together, a cell's "
                     "seeds or a row's cells, each count their share of the learner's time); ssrr's excludes the airl "
                     "run it starts from", ["method", *(f"{e} α={a:g}" for e, a in columns)])
    index = {(c.env_id, c.alpha, c.method): c for c in report.cells}
    for method in report.spec.methods:
        times = [index[(e, a, method)].wall_time_s for e, a in columns]
        table.rows.append([method, *("" if t is None else f"{t / 60:.1f}" for t in times)])
    return table


def _normalised(policies: list[Policy]) -> float:
    """The mean normalised final return (random 0, the expert tier 1) of ``policies``; NaN for none."""
    return float(np.mean([p.metrics.final_normalised_return for p in policies])) if policies else float("nan")


def _best(cells: list[Cell]) -> set[int]:
    """Indices of the best learner's cell per (env, α) column, among cells with all their
    seeds (a sweep still running bolds only what it can compare; the skyline never counts)."""
    best: dict[tuple[str, float], int] = {}
    for i, cell in enumerate(cells):
        if registry.get(cell.method).skyline or not cell.returns or not cell.complete:
            continue
        column = (cell.env_id, cell.alpha)
        if column not in best or cell.mean > cells[best[column]].mean:
            best[column] = i
    return set(best.values())


def table2(report: SweepReport, bold: Callable[[str], str]) -> RowTable:
    """Table 2: method rows, env × α columns; ours, then the paper's figure where it has the cell."""
    columns = [(e, a) for e in report.spec.envs for a in report.spec.alphas]
    table = RowTable("Table 2: final return with the mean action, mean ± std over seeds (paper's in brackets)",
                     ["method", *(f"{e} α={a:g}" for e, a in columns)])
    best = _best(report.cells)
    index = {(c.env_id, c.alpha, c.method): i for i, c in enumerate(report.cells)}
    for method in report.spec.methods:
        row = [method]
        for env_id, alpha in columns:
            i = index[(env_id, alpha, method)]
            cell = report.cells[i]
            text = bold(cell.text()) if i in best else cell.text()
            row.append(text + (f" (paper {mean_std(*cell.paper)})" if cell.paper else ""))
        table.rows.append(row)
    return table


PAPER_CLAIMS = (("compiler", "gail"), ("compiler", "bc"), ("compiler-e", "gail"), ("compiler-e", "bc"))
"""The paper's ordering, as (method, the method it beats) pairs (its Table 2)."""
CONVERGED = 0.9
"""The skyline's normalised return from which a cell's ordering is judged (below it the learners
are still climbing, and an ordering is a smoke test)."""
SIGNIFICANCE = 0.05
"""Welch's two-sided p below which a difference counts."""


def ordering(spec: SweepSpec, cells: list[Cell]) -> RowTable:
    """Whether the paper's ordering holds, cell by cell: per env, α and claim of
    :data:`PAPER_CLAIMS` whose methods the sweep ran, the difference of the mean final returns,
    Welch's two-sided t-test over seeds, the paper's own difference, and a verdict that is
    only given where the skyline has converged (its normalised return at least
    :data:`CONVERGED`)."""
    table = RowTable(f"The paper's ordering, cell by cell: difference of mean final returns, Welch's two-sided t-test "
                     f"over seeds (holds / reversed at p < {SIGNIFICANCE:g}); judged only where the skyline reaches "
                     f"{CONVERGED:g} of the expert tier",
                     ["env", "α", "skyline (normalised)", "claim", "difference (ours)", "Welch p", "paper's difference",
                      "verdict"])
    index = {(c.env_id, c.alpha, c.method): c for c in cells}
    skylines = [m.name for m in registry.methods() if m.skyline and m.name in spec.methods]
    for env_id in spec.envs:
        for alpha in spec.alphas:
            sky = next((index[(env_id, alpha, m)] for m in skylines if index[(env_id, alpha, m)].normalised), None)
            level = float(np.mean(sky.normalised)) if sky else None
            for better, worse in PAPER_CLAIMS:
                a, b = index.get((env_id, alpha, better)), index.get((env_id, alpha, worse))
                if a is None or b is None:
                    continue
                paper = f"{a.paper[0] - b.paper[0]:+,.2f}" if a.paper and b.paper else ""
                row = [env_id, f"{alpha:g}", "" if level is None else f"{level:.2f}", f"{better} > {worse}"]
                if len(a.returns) < 2 or len(b.returns) < 2:
                    table.rows.append(row + ["", "", paper, "fewer than two seeds"])
                    continue
                test = welch(a.returns, b.returns)
                if level is None:
                    verdict = "not judged: no skyline in the sweep"
                elif level < CONVERGED:
                    verdict = f"not judged: the skyline is at {level:.2f} of the expert (smoke test)"
                elif test.p >= SIGNIFICANCE:
                    verdict = "not separated"
                else:
                    verdict = "holds" if test.difference > 0 else "reversed"
                table.rows.append(row + [f"{test.difference:+,.2f}", f"{test.p:.3f}", paper, verdict])
    return table


def write(report: SweepReport, out: Path) -> Path:
    """Write the report into the new folder ``out`` (whole or not at all): report.md,
    report.html (self-contained), tables as CSV and figures as PNG."""
    out = Path(out)
    report.store.refuse_output_inside(out, "the report folder")
    if out.exists():
        raise InputError(f"{out} already exists: give another --out or remove it")
    staged = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(staged, ignore_errors=True)
    staged.mkdir(parents=True)
    try:
        figures, claims = _figures(report, staged), ordering(report.spec, report.cells)
        _csvs(report, claims, staged)
        markdown, html = _documents(report, claims, figures, staged)
        (staged / "report.md").write_text(markdown)
        (staged / "report.html").write_text(html)
        os.replace(staged, out)
    finally:
        shutil.rmtree(staged, ignore_errors=True)
    return out


def _figures(report: SweepReport, folder: Path) -> list[tuple[str, str]]:
    """(file, caption) of every figure drawn."""
    made = []
    for (env_id, alpha), (curves, tiers) in report.curves.items():
        name = f"curves-{slug(env_id)}-alpha{alpha:g}.png"
        plots.seeds_curves(folder / name, curves, tiers, f"{env_id}, α = {alpha:g}")
        made.append((name, f"Learning curves, {env_id}, α = {alpha:g}: mean over seeds, band from lowest to highest"))
    for env_id, estimates in report.estimates.items():
        name = f"figure3-{slug(env_id)}.png"
        draws = report.spec.estimate_seeds
        plots.alpha_estimates(folder / name, estimates, f"Figure 3 on {env_id}")
        spread = (f"the mean of {draws} annotations per α, band from their 10th to their 90th percentile"
                  if draws > 1 else "one annotation per α")
        made.append((name, f"Figure 3 on {env_id}: α̂ against α (under and over; count: the pair count), {spread}; "
                           "thrown-data ratio differences of the mean"))
    if report.noise:
        plots.noise_robustness(folder / "figure4.png", {k: [(e, f) for e, _, f in v] for k, v in report.noise.items()},
                               "Figure 4: COMPILER given α + ε")
        made.append(("figure4.png", "Figure 4: COMPILER's normalised return given α + ε, as a fraction of its "
                                    "return given α (undefined where that is not positive)"))
    return made


def _csvs(report: SweepReport, claims: RowTable, folder: Path) -> None:
    def dump(name: str, header: list[str], rows: list[list[Any]]) -> None:
        with open(folder / name, "w", newline="") as handle:
            writer = csv.writer(handle)
            writer.writerow(header)
            writer.writerows(rows)

    dump("table1.csv", report.table1.columns, report.table1.rows)
    dump("table2.csv", ["env", "alpha", "method", "seeds", "seeds_wanted", "return_mean", "return_std", "paper_mean",
                        "paper_std", "wall_time_s"],
         [[c.env_id, c.alpha, c.method, len(c.returns), c.seeds_wanted, c.mean if c.returns else "",
           c.std if c.returns else "", *(c.paper or ("", "")), "" if c.wall_time_s is None else c.wall_time_s]
          for c in report.cells])
    dump("ordering.csv", claims.columns, claims.rows)
    dump("figure3.csv", ["env", "estimator", "direction", "alpha", "alpha_hat"],
         [[env, est, d, a, h] for env, by in report.estimates.items() for est, dirs in by.items()
          for d, points in dirs.items() for a, h in sorted(points)])
    dump("figure4.csv", ["case", "epsilon", "normalised_return", "fraction_of_epsilon_0"],
         [[case, e, r, f] for case, points in report.noise.items() for e, r, f in points])


def _documents(report: SweepReport, claims: RowTable, figures: list[tuple[str, str]], folder: Path
               ) -> tuple[str, str]:
    spec = report.spec
    done = sum(report.outcomes[t.key].status == "done" for t in report.tasks)
    status = (f"{done} of {len(report.tasks)} tasks done" + (f", {len(report.failures)} failed" if report.failures else "")
              + (f", {len(report.missing)} not run yet" if report.missing else ""))
    once = sorted({t.method for t in report.tasks if t.also_at})
    about = (f"Sweep **{spec.name}**: {', '.join(spec.envs)}; α {', '.join(f'{a:g}' for a in spec.alphas)}; "
             f"methods {', '.join(spec.methods)}; seeds {', '.join(map(str, spec.seeds))}; "
             f"{spec.steps:,} env steps per adversarial learner"
             + (f" ({', '.join(f'{e}: {s:,}' for e, s in spec.steps_per_env)})" if spec.steps_per_env else "")
             + "".join(f"; on {env}, for every method: {', '.join(f'{k} = {v}' for k, v in options)}"
                       for env, options in spec.env_options)
             + (f"; Figure 3's estimates with {', '.join(f'{k} = {v}' for k, v in spec.estimate_options)}"
                if spec.estimate_options else "")
             + f"; N = {spec.n_trajectories}, {spec.episodes} pool episodes per tier. {status}."
             + (f" {', '.join(once)} trained once per env, at α = {min(spec.alphas):g}, and stands for every α: "
                f"with mode {spec.mode} its demonstrations (as many expert-tier episodes as Γ+ has trajectories) "
                "do not depend on α." if once else ""))
    paper_note = ("The paper's figures (in brackets) are from its Table 1 and Table 2 (`paper_tables.json`, "
                  "transcribed from the published text; it lists the cells whose digits were uncertain). "
                  f"The paper ran every method for {PAPER_STEPS:,} env steps with DDPG demonstrators, so its "
                  "returns are the scale to reach, not a like-for-like budget unless this sweep's is the same. "
                  f"Bold: the best learner per column ({' and '.join(m.name for m in registry.methods() if m.skyline)}, which reads the truth, is a skyline and never bold).")
    t2_md, t2_html = table2(report, lambda s: f"**{s}**"), table2(report, lambda s: f"<b>{escape(s)}</b>")
    open_tasks = [(k, f"failed: {e}") for k, e in report.failures.items()] + [(k, "not run yet") for k in report.missing]
    times = wall_times(report)
    md = [f"# Sweep report: {spec.name}", "", about, "", paper_note, "", _md_table(report.table1), "", _md_table(t2_md), "",
          _md_table(claims), "", _md_table(times), ""]
    md += [f"![{caption}]({name})\n\n*{caption}*\n" for name, caption in figures]
    if open_tasks:
        md += ["## Missing", "", *(f"- `{k}`: {why}" for k, why in open_tasks), ""]
    images = "".join(f'<figure><img alt="{escape(c)}" src="data:image/png;base64,'
                     f'{base64.b64encode((folder / n).read_bytes()).decode()}"><figcaption>{escape(c)}</figcaption></figure>'
                     for n, c in figures)
    missing_html = ("<h2>Missing</h2><ul>" + "".join(f"<li><code>{escape(k)}</code>: {escape(w)}</li>" for k, w in open_tasks)
                    + "</ul>") if open_tasks else ""
    html = (f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>Sweep report: {escape(spec.name)}</title>"
            "<style>body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}table{border-collapse:collapse;"
            "font-size:12px;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 6px}img{max-width:100%}</style></head>"
            f"<body><h1>Sweep report: {escape(spec.name)}</h1><p>{_inline(about)}</p><p>{_inline(paper_note)}</p>"
            f"{_html_table(report.table1)}{_html_table(t2_html, raw=True)}{_html_table(claims)}{_html_table(times)}"
            f"{images}{missing_html}"
            "</body></html>\n")
    return "\n".join(md) + "\n", html


def _md_table(table: RowTable) -> str:
    lines = [f"**{table.title}**", "", "| " + " | ".join(table.columns) + " |", "|" + "---|" * len(table.columns)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in table.rows]
    return "\n".join(lines)


def _html_table(table: RowTable, raw: bool = False) -> str:
    cell = (lambda c: str(c)) if raw else (lambda c: escape(str(c)))
    head = "".join(f"<th>{escape(c)}</th>" for c in table.columns)
    body = "".join("<tr>" + "".join(f"<td>{cell(c)}</td>" for c in row) + "</tr>" for row in table.rows)
    return f"<table><caption>{escape(table.title)}</caption><tr>{head}</tr>{body}</table>"


def _inline(text: str) -> str:
    """Markdown's **bold** and `code` in a line of HTML."""
    escaped = escape(text)
    escaped = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", escaped)
    return re.sub(r"`(.+?)`", r"<code>\1</code>", escaped)
