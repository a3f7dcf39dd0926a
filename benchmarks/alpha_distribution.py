"""α̂ as a distribution over annotation seeds, on the shipped pools (issue 30).

    python benchmarks/alpha_distribution.py --store /work/bench/store                   # the grid below
    python benchmarks/alpha_distribution.py --store S --estimators bbe --seeds 10      # Algorithm 1 alone
    python benchmarks/alpha_distribution.py --store S --annotator flips                # ε = 0.1 flips
    python benchmarks/alpha_distribution.py --store S --annotator tiers                # tells NE tiers apart
    python benchmarks/alpha_distribution.py --store S --annotator expected --n 100 --seeds 3   # no pairs: BBE
    python benchmarks/alpha_distribution.py --report                                   # tables + plots
    python benchmarks/alpha_distribution.py --store S --fold-check 6                   # is the tail the folds'?

For each shipped env (pools of `vpil collect --episodes 100`, one per builtin demonstrators),
N, α and annotation seed: `vpil annotate` (pairwise, the seed draws the pool and the pairs),
then `vpil estimate-alpha` with each estimator (`auto`, the default: the pair count; `bbe`:
Algorithm 1 on Γ± alone, the default before), seeded by the annotation seed. The error is
|α̂ − realised α|, the realised α being the expert share of the annotated trajectories (read
from the annotation's truth file by this benchmark only). Three annotators:

- `vague` (the paper's): decides exactly the expert–non-expert pairs;
- `flips`: the same, each decided pair sent the wrong way with probability 0.1 (`--flip-rate`);
- `tiers`: also tells the non-expert tiers apart (the better tier to Γ+), as a human might;
  simulated by writing its verdicts as a label file and annotating with `--labels`;
- `expected`: no annotator, the paper's expected-composition protocol (`--mode expected`),
  which records no pairs: `auto` runs Algorithm 1 with BBE there.

Per run it also records what the cause analysis needs (evaluation only): how unevenly the
non-expert tiers split between Γ+ and Γ−. Runs append to benchmarks/results/alpha_distribution.jsonl
(a run already there is skipped, so the benchmark resumes); `--report` writes the summary
(alpha_distribution.json) and the plots.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from vpil_data.artifacts.store import Store
from vpil_data.kinds import EXPERT, Annotation
from vpil_data.report import plots
from vpil_data.stages import annotate, collect, estimate_alpha

RESULTS = Path(__file__).parent / "results"
LOG = RESULTS / "alpha_distribution.jsonl"
ENVS = ("hopper", "halfcheetah", "swimmer", "walker2d")
ANNOTATORS = ("vague", "flips", "tiers", "expected")
FLIP_RATE = 0.1
OFF = 0.15
"""An estimate this far from the realised α must carry a flag (the issue's target)."""


def tier_split(annotation: Annotation) -> float:
    """Largest gap, over the non-expert tiers, between a tier's share of Γ+'s non-experts and of Γ−'s."""
    tier = {e["episode_id"]: e["tier"] for e in annotation.truth()["episodes"]}
    plus, minus = annotation.gamma_episodes()
    shares = []
    for side in (plus, minus):
        others = [tier[i] for i in side if tier[i] != EXPERT]
        shares.append({t: others.count(t) / max(1, len(others)) for t in set(tier.values()) - {EXPERT}})
    return max(abs(shares[0][t] - shares[1][t]) for t in shares[0])


def tier_labels(pool, alpha: float, n: int, seed: int, path: Path) -> Path:
    """A label file of the `tiers` annotator: random pairs of a drawn pool, the better tier wins."""
    episodes = pool.episodes()
    rank = {t: i for i, t in enumerate(sorted({r["tier"] for r in episodes} - {EXPERT}))} | {EXPERT: 99}
    tier = {r["id"]: r["tier"] for r in episodes}
    rng = np.random.default_rng(seed)
    experts, others = annotate.draw_pool(episodes, alpha, n, None, rng)
    order = rng.permutation(np.asarray(experts + others)).tolist()
    lines = []
    for left, right in zip(order[0::2], order[1::2]):
        a, b = rank[tier[left]], rank[tier[right]]
        lines.append(json.dumps({"left": left, "right": right, "verdict": "tie" if a == b else
                                 ("left" if a > b else "right")}))
    path.write_text("\n".join(lines) + "\n")
    return path


def run_one(store: Store, env: str, n: int, alpha: float, seed: int, estimator: str, annotator: str) -> dict:
    pool = collect.run(collect.CollectConfig(f"builtin/{env}", 100), store).artifact
    name = f"dist-{annotator}-{env}-n{n}-a{alpha}-s{seed}"
    if annotator == "tiers":
        folder = store.root.parent / "alpha-distribution-labels"  # beside the store: annotations record the path
        folder.mkdir(exist_ok=True)
        labels = tier_labels(pool, alpha, n, seed, folder / f"{name}.jsonl")
        config = annotate.AnnotateConfig(pool.ref, labels=str(labels), seed=seed, name=name)
    else:
        config = annotate.AnnotateConfig(pool.ref, alpha, n, flip_rate=FLIP_RATE if annotator == "flips" else 0.0,
                                         mode="expected" if annotator == "expected" else "pairwise", seed=seed, name=name)
    annotation = annotate.run(config, store).artifact
    truth = annotation.truth()  # evaluation only: the estimators never read it
    start = time.perf_counter()
    estimate = estimate_alpha.run(estimate_alpha.protocol_config("measured", annotation.ref, seed=seed,
                                                                 estimator=estimator, name=f"{name}-{estimator}"),
                                  store).artifact
    m = estimate.metrics
    realised = truth["realised_alpha"]
    interval = m.alpha_interval
    return {"env": env, "n": n, "alpha": alpha, "seed": seed, "estimator": estimator, "annotator": annotator,
            "used": estimate.estimator, "realised_alpha": realised, "alpha_hat": m.alpha,
            "error": abs(m.alpha - realised), "interval": interval,
            "covered": None if interval is None else bool(interval[0] - 1e-9 <= realised <= interval[1] + 1e-9),
            "flags": m.flags, "held_out_auc": m.held_out_auc, "decided_pairs": m.decided_pairs,
            "tier_split": tier_split(annotation), "seconds": m.wall_time_s,
            "wall_s": round(time.perf_counter() - start, 1)}


def fold_check(store: Store, runs: list[dict], worst: int, seeds: int) -> list[dict]:
    """Algorithm 1 (BBE) re-run on its ``worst`` annotations with ``seeds`` other estimate seeds:
    new folds, classifier draws and rows, the same Γ±. An error that stays is the data's, not the
    folds'."""
    bbe = sorted((r for r in runs if r["estimator"] == "bbe" and r["annotator"] == "vague"),
                 key=lambda r: -r["error"])[:worst]
    checked = []
    for r in bbe:
        name = f"dist-vague-{r['env']}-n{r['n']}-a{r['alpha']}-s{r['seed']}"
        errors = []
        for k in range(1, seeds + 1):
            config = estimate_alpha.protocol_config("measured", f"{name}@1", seed=1000 + k, estimator="bbe",
                                                    name=f"{name}-bbe-refit")
            errors.append(abs(estimate_alpha.run(config, store).artifact.metrics.alpha - r["realised_alpha"]))
        checked.append({"annotation": name, "error": r["error"], "refit_errors": errors})
        print(json.dumps(checked[-1]), flush=True)
    return checked


def key(run: dict) -> tuple:
    return run["env"], run["n"], run["alpha"], run["seed"], run["estimator"], run["annotator"]


def summarise(runs: list[dict]) -> list[dict]:
    """Per (annotator, estimator, env, N) and per α within it: the error's mean, median, 90th and 95th
    percentile and maximum, the interval's coverage, the flags' rate, and the runs off by more than
    :data:`OFF` with and without a flag."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in runs:
        groups[(r["annotator"], r["estimator"], r["env"], r["n"], "all")].append(r)
        groups[(r["annotator"], r["estimator"], r["env"], r["n"], r["alpha"])].append(r)
    rows = []
    for (annotator, estimator, env, n, alpha), group in sorted(groups.items(), key=lambda kv: str(kv[0])):
        errors = np.array([r["error"] for r in group])
        covered = [r["covered"] for r in group if r["covered"] is not None]
        flagged = [bool(r["flags"]) for r in group]
        off = errors > OFF
        rows.append({"annotator": annotator, "estimator": estimator, "env": env, "n": n, "alpha": alpha,
                     "runs": len(group), "mean": float(errors.mean()), "median": float(np.median(errors)),
                     "p90": float(np.percentile(errors, 90)), "p95": float(np.percentile(errors, 95)),
                     "max": float(errors.max()), "coverage": float(np.mean(covered)) if covered else None,
                     "flagged": float(np.mean(flagged)), "off": int(off.sum()),
                     "off_unflagged": int(sum(o and not f for o, f in zip(off, flagged))),
                     "flagged_and_off": int(sum(o and f for o, f in zip(off, flagged)))})
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["| annotator | estimator | env | N | runs | mean | median | p90 | p95 | max | coverage | flagged | off > 0.15 (unflagged) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["alpha"] != "all":
            continue
        coverage = "—" if r["coverage"] is None else f"{r['coverage']:.0%}"
        lines.append(f"| {r['annotator']} | {r['estimator']} | {r['env']} | {r['n']} | {r['runs']} | {r['mean']:.3f} | "
                     f"{r['median']:.3f} | {r['p90']:.3f} | {r['p95']:.3f} | {r['max']:.3f} | {coverage} | "
                     f"{r['flagged']:.0%} | {r['off']} ({r['off_unflagged']}) |")
    return "\n".join(lines)


def per_alpha(rows: list[dict], annotator: str, estimator: str, n: int) -> str:
    """Per env and α: mean, 95th percentile and maximum of the error and the coverage, for one
    (annotator, estimator, N)."""
    chosen = [r for r in rows if (r["annotator"], r["estimator"], r["n"]) == (annotator, estimator, n)
              and r["alpha"] != "all"]
    envs, alphas = sorted({r["env"] for r in chosen}), sorted({r["alpha"] for r in chosen})
    if not chosen:
        return ""
    lines = [f"{annotator} annotator, {estimator}, N = {n}: mean / p95 / max of |α̂ − realised α|, coverage",
             "", "| env | " + " | ".join(f"α = {a:g}" for a in alphas) + " |", "|---|" + "---|" * len(alphas)]
    for env in envs:
        cells = []
        for alpha in alphas:
            r = next((r for r in chosen if (r["env"], r["alpha"]) == (env, alpha)), None)
            coverage = "—" if r is None or r["coverage"] is None else f"{r['coverage']:.0%}"
            cells.append("—" if r is None else f"{r['mean']:.3f} / {r['p95']:.3f} / {r['max']:.3f}, {coverage} "
                                               f"({r['runs']})")
        lines.append(f"| {env} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report(runs: list[dict]) -> None:
    rows = summarise(runs)
    (RESULTS / "alpha_distribution.json").write_text(json.dumps(
        {"benchmark": "alpha_distribution", "machine": {"platform": platform.platform(), "python": platform.python_version()},
         "summary": rows}, indent=1) + "\n")
    print(markdown(rows))
    for annotator, estimator, n in sorted({(r["annotator"], r["estimator"], r["n"]) for r in runs}):
        print("\n" + per_alpha(rows, annotator, estimator, n))
    for annotator in sorted({r["annotator"] for r in runs}):
        chosen = [r for r in runs if r["annotator"] == annotator]
        plot_distribution(RESULTS / f"alpha_distribution_{annotator}.png", chosen, annotator)
    bbe = [r for r in runs if r["estimator"] == "bbe" and r["annotator"] == "vague"]
    if bbe:
        plot_cause(RESULTS / "alpha_distribution_cause.png", bbe)
    for env in sorted({r["env"] for r in runs}):  # Figure 3 as `vpil report` draws it, from these seeds
        mine = [r for r in runs if r["env"] == env and r["annotator"] == "vague" and r["n"] == 100]
        estimates = {("pairs" if e == "auto" else e): {"count" if e == "auto" else "under":
                     [(r["alpha"], r["alpha_hat"]) for r in mine if r["estimator"] == e]}
                     for e in sorted({r["estimator"] for r in mine})}
        plots.alpha_estimates(RESULTS / f"alpha_distribution_figure3_{env}.png", estimates,
                              f"Figure 3 on {env}, N = 100: mean over annotation seeds, 10–90 % band")


def plot_distribution(path: Path, runs: list[dict], annotator: str) -> None:
    """Per env and N, α̂ − realised α per α as box plots, one colour per estimator."""
    envs, sizes = sorted({r["env"] for r in runs}), sorted({r["n"] for r in runs})
    estimators = sorted({r["estimator"] for r in runs})
    alphas = sorted({r["alpha"] for r in runs})
    fig = plots.figure((4.2 * len(envs), 3.2 * len(sizes)))
    grid = fig.subplots(len(sizes), len(envs), squeeze=False)
    axes = [ax for row in grid for ax in row]
    width = 0.8 / len(estimators)
    for ax, (n, env) in zip(axes, [(n, env) for n in sizes for env in envs]):
        for k, estimator in enumerate(estimators):
            data = [[r["alpha_hat"] - r["realised_alpha"] for r in runs if (r["env"], r["n"], r["alpha"],
                     r["estimator"]) == (env, n, a, estimator)] for a in alphas]
            where = [i + (k - (len(estimators) - 1) / 2) * width for i in range(len(alphas))]
            kept = [(w, d) for w, d in zip(where, data) if d]
            if not kept:
                continue
            box = ax.boxplot([d for _, d in kept], positions=[w for w, _ in kept], widths=width * 0.9,
                             patch_artist=True, whis=(5, 95), flierprops={"markersize": 3},
                             medianprops={"color": "k"})
            colour = f"C{k}"
            for patch in box["boxes"]:
                patch.set_facecolor(colour), patch.set_alpha(0.6)
            ax.plot([], [], color=colour, lw=6, alpha=0.6, label="pairs (auto)" if estimator == "auto" else estimator)
        ax.axhline(0, color="k", lw=0.8), ax.axhspan(-0.1, 0.1, color="0.9", zorder=0)
        ax.set_xticks(range(len(alphas)), [f"{a:g}" for a in alphas])
        ax.set_xlabel("α"), ax.set_title(f"{env}, N = {n}", fontsize=10)
        ax.set_ylim(-0.6, 0.6)
    for row in grid:
        row[0].set_ylabel("α̂ − realised α (whiskers 5–95 %)")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{annotator} annotator, pairwise", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def plot_cause(path: Path, runs: list[dict]) -> None:
    """Algorithm 1's error against how unevenly the non-expert tiers split between Γ+ and Γ−."""
    fig = plots.figure((5.5, 3.8))
    ax = fig.subplots()
    for k, env in enumerate(sorted({r["env"] for r in runs})):
        mine = [r for r in runs if r["env"] == env]
        ax.scatter([r["tier_split"] for r in mine], [r["alpha_hat"] - r["realised_alpha"] for r in mine], s=10,
                   alpha=0.6, color=f"C{k}", label=env)
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xlabel("largest gap of a non-expert tier's share, Γ+ against Γ−")
    ax.set_ylabel("α̂ − realised α (BBE, Γ± alone)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--store", default="vpil-store")
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    parser.add_argument("--n", type=int, nargs="+", default=[100, 200], help="N, trajectories per annotation")
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5])
    parser.add_argument("--seeds", type=int, default=20, help="annotation seeds 0 .. SEEDS-1 per (env, N, α)")
    parser.add_argument("--estimators", nargs="+", default=["auto"])
    parser.add_argument("--annotator", choices=ANNOTATORS, default="vague")
    parser.add_argument("--report", action="store_true", help="summarise the log: tables and plots")
    parser.add_argument("--fold-check", type=int, metavar="K", help="re-run BBE on its K worst annotations with "
                        "3 other estimate seeds (folds, classifier draws) and write alpha_distribution_folds.json")
    args = parser.parse_args()
    done = [json.loads(line) for line in LOG.read_text().splitlines()] if LOG.exists() else []
    if args.fold_check:
        checked = fold_check(Store(args.store), done, args.fold_check, 3)
        (RESULTS / "alpha_distribution_folds.json").write_text(json.dumps(checked, indent=1) + "\n")
        return
    if args.report:
        report(done)
        return
    have = {key(r) for r in done}
    store = Store(args.store)
    for seed in range(args.seeds):  # seeds outermost: a stopped run still covers every cell
        for n in args.n:
            for env in args.envs:
                for alpha in args.alphas:
                    for estimator in args.estimators:
                        if (env, n, alpha, seed, estimator, args.annotator) in have:
                            continue
                        run = run_one(store, env, n, alpha, seed, estimator, args.annotator)
                        with LOG.open("a") as log:
                            log.write(json.dumps(run) + "\n")
                        print(json.dumps(run), flush=True)


if __name__ == "__main__":
    main()
