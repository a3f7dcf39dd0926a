"""Expert-ratio estimation end to end: Hopper pools -> vague annotation -> α̂.

    python benchmarks/alpha_end_to_end.py --demonstrators hopper@1 --store /work/bench/store --mode expected
    python benchmarks/alpha_end_to_end.py --demonstrators hopper@1 --store /work/bench/store   # pairwise
    python benchmarks/alpha_end_to_end.py --demonstrators hopper@1 --alphas 0.2 --seeds 0   # a quick look
    python benchmarks/alpha_end_to_end.py --demonstrators hopper@1 --score-level transition --iterations 3
        # per-transition Algorithm 1 with the Adam classifier

For each α and seed: annotate N trajectories (default 100) drawn from one `vpil collect`
pool (the seed draws the trajectories and, in pairwise mode, the pairs), then run
`estimate-alpha` with each estimator in both directions, with the stage's defaults unless
--score-level or --iterations say otherwise. `--mode expected` is the paper's protocol
as printed (section 6, "dataset generation process": N per side with the expected
composition, drawn with replacement); `expected-split` the N/2-per-side variant; `pairwise`
simulates the annotator pair by pair. Each run also records α̂'s bootstrap interval (of the
first direction), the held-out AUC and the estimate's flags. Reports |α̂ − α| per run and its mean per
(estimator, direction, α), the time of each estimate, and, for comparison, the α that the
annotation's realised Γ± composition implies (what a perfect estimator of the under
direction would return; in pairwise mode it differs from α because the pairs are random).
The targets (issue 4): mean |α̂ − α| ≤ 0.03 with under + BBE, and under below over at small α.

Writes benchmarks/results/alpha_end_to_end[_MODE][_episode][_iI][_nN].json and .png (or --out;
see --help).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from vpil_data.artifacts.store import Store
from vpil_data.mpe import algorithm1
from vpil_data.stages import annotate, collect, estimate_alpha
from vpil_data.stages.base import config_dict
from vpil_data.kinds import Annotation
from vpil_data.report import plots

RESULTS = Path(__file__).parent / "results"


def implied_alpha(truth: dict) -> float:
    """α from the realised expert fractions c of Γ+ and d of Γ− (under: β = (1−c)/(1−d))."""
    c, d = truth["realised_expert_fraction"]["gamma_plus"], truth["realised_expert_fraction"]["gamma_minus"]
    beta = (1 - c) / (1 - d)
    return (1 - beta) / (1 + beta)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demonstrators", help="demonstrators ref (Hopper-v5)")
    parser.add_argument("--store", default="vpil-store")
    parser.add_argument("--episodes", type=int, default=100, help="pool episodes per tier")
    parser.add_argument("--trajectories", type=int, default=100, help="N, trajectories per annotation")
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.1, 0.2, 0.3, 0.4, 0.5])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--estimators", nargs="+", default=["bbe", "km1"])
    parser.add_argument("--directions", nargs="+", choices=algorithm1.DIRECTIONS,
                        default=list(algorithm1.DIRECTIONS))
    parser.add_argument("--mode", choices=annotate.MODES, default="pairwise", help="annotation mode")
    parser.add_argument("--protocol", choices=list(estimate_alpha.PROTOCOLS), default="measured",
                        help="estimate-alpha's named setting; --score-level and --iterations override it")
    parser.add_argument("--score-level", choices=algorithm1.SCORE_LEVELS, default=None)
    parser.add_argument("--iterations", type=int, default=None)
    parser.add_argument("--out", help="results file (default: results/alpha_end_to_end[_MODE][_episode][_iI][_nN]"
                                      ".json: MODE unless pairwise, I unless 1 per episode or 3 per transition, "
                                      "N unless 100)")
    parser.add_argument("--force", action="store_true",
                        help="estimate anew even where the store holds an estimate of the same config")
    parser.add_argument("--report", nargs="+", metavar="FILE", help="print these results files as Markdown tables")
    args = parser.parse_args()
    if args.report:
        print("\n\n".join(markdown(json.loads(Path(f).read_text())) for f in args.report))
        return
    if args.demonstrators is None:
        parser.error("--demonstrators is required to estimate")
    protocol = estimate_alpha.protocol_config(args.protocol, "-", score_level=args.score_level,
                                              iterations=args.iterations)
    args.score_level, args.iterations = protocol.score_level, protocol.iterations
    if args.out is None:
        # the names of the committed results: the two settings measured, other iteration counts marked
        usual = {"episode": 1, "transition": 3}[args.score_level] == args.iterations
        suffix = ("" if args.mode == "pairwise" else f"_{args.mode}") + ("_episode" if args.score_level == "episode" else "") \
            + ("" if usual else f"_i{args.iterations}") + ("" if args.trajectories == 100 else f"_n{args.trajectories}") \
            + ("" if args.protocol == "measured" else f"_{args.protocol}")
        args.out = str(RESULTS / f"alpha_end_to_end{suffix}.json")

    store = Store(args.store)
    pool = collect.run(collect.CollectConfig(args.demonstrators, args.episodes), store).artifact
    runs = []
    prefix = ("bench" if args.mode == "pairwise" else f"bench-{args.mode}") + \
        ("" if args.trajectories == 100 else f"-n{args.trajectories}")
    variant = f"-{args.score_level}-i{args.iterations}" + ("" if args.protocol == "measured" else f"-{args.protocol}")
    for alpha in args.alphas:
        for seed in args.seeds:
            annotation = annotate.run(annotate.AnnotateConfig(pool.ref, alpha, args.trajectories, mode=args.mode, seed=seed,
                                                              name=f"{prefix}-a{alpha}-s{seed}"), store).artifact
            truth = Annotation.of(annotation).truth()  # evaluation only: the estimator never reads it
            for estimator in args.estimators:
                config = estimate_alpha.protocol_config(
                    args.protocol, annotation.ref, seed=seed, estimator=estimator, directions=tuple(args.directions),
                    iterations=args.iterations, score_level=args.score_level,
                    name=f"{prefix}-a{alpha}-s{seed}-{estimator}{variant}")
                start = time.perf_counter()
                result = estimate_alpha.run(config, store, force=args.force)
                seconds = time.perf_counter() - start
                m = result.artifact.metrics
                run = {"alpha": alpha, "seed": seed, "estimator": estimator, "annotation": annotation.ref,
                       "implied_alpha": implied_alpha(truth),
                       **{f"alpha_{d}": m.alpha_of(d) for d in args.directions}, "seconds": m.wall_time_s,
                       "alpha_interval": m.alpha_interval, "held_out_auc": m.held_out_auc, "flags": m.flags,
                       "reused": result.reused, "wall_s": round(seconds, 1)}
                runs.append(run)
                print(json.dumps(run), flush=True)

    summary = summarise(runs)
    implied = [abs(r["implied_alpha"] - r["alpha"]) for r in runs if r["estimator"] == args.estimators[0]]
    out = {"benchmark": "alpha_end_to_end", "demonstrators": args.demonstrators, "pool": pool.ref, "mode": args.mode,
           "trajectories": args.trajectories,
           "machine": {"platform": platform.platform(), "python": platform.python_version()},
           "estimators": args.estimators,  # the settings shared by all estimates, the estimator aside:
           "estimate_alpha_config": {k: v for k, v in config_dict(estimate_alpha.protocol_config(
               args.protocol, "-", directions=tuple(args.directions), iterations=args.iterations,
               score_level=args.score_level)).items() if k != "estimator"},
           "mean_abs_error_of_implied_alpha": float(np.mean(implied)), "summary": summary, "runs": runs}
    Path(args.out).write_text(json.dumps(out, indent=1, default=str) + "\n")
    for row in summary:
        print(row)
    plot(runs, args, Path(args.out).with_suffix(".png"))


def summarise(runs: list[dict]) -> list[dict]:
    """Per estimator, direction and α: mean α̂ and mean |α̂ − α|; per estimator and direction
    (α "all"): mean |α̂ − α| and mean |α̂ − the α the realised Γ± imply|."""
    directions = [d for d in algorithm1.DIRECTIONS if f"alpha_{d}" in runs[0]]
    summary = []
    for estimator in dict.fromkeys(r["estimator"] for r in runs):
        mine = [r for r in runs if r["estimator"] == estimator]
        for direction in directions:
            key = f"alpha_{direction}"
            for alpha in sorted({r["alpha"] for r in mine}):
                estimates = [r[key] for r in mine if r["alpha"] == alpha]
                summary.append({"estimator": estimator, "direction": direction, "alpha": alpha,
                                "mean_estimate": float(np.mean(estimates)),
                                "mean_abs_error": float(np.mean(np.abs(np.subtract(estimates, alpha))))})
            summary.append({"estimator": estimator, "direction": direction, "alpha": "all",
                            "mean_abs_error": float(np.mean([abs(r[key] - r["alpha"]) for r in mine])),
                            "mean_abs_error_vs_implied_alpha": float(np.mean([abs(r[key] - r["implied_alpha"])
                                                                              for r in mine]))})
    return summary


def markdown(results: dict) -> str:
    """Mean α̂ and (mean |α̂ − α|) per α, estimator and direction; the last row: overall error, and
    in brackets the error against the α the realised Γ± imply."""
    runs = results["runs"]
    summary = {(s["estimator"], s["direction"], s["alpha"]): s for s in summarise(runs)}
    columns = list(dict.fromkeys((estimator, direction) for estimator, direction, _ in summary))
    first = columns[0][0]
    lines = ["| α | α implied by the realised Γ± | " + " | ".join(f"{e.upper()} {d}" for e, d in columns) + " |",
             "|---" * (2 + len(columns)) + "|"]
    for alpha in sorted({r["alpha"] for r in runs}):
        implied = np.mean([r["implied_alpha"] for r in runs if r["alpha"] == alpha and r["estimator"] == first])
        cells = [summary[(e, d, alpha)] for e, d in columns]
        lines.append(f"| {alpha} | {implied:.3f} | "
                     + " | ".join(f"{c['mean_estimate']:.3f} ({c['mean_abs_error']:.3f})" for c in cells) + " |")
    floor = np.mean([abs(r["implied_alpha"] - r["alpha"]) for r in runs if r["estimator"] == first])
    cells = [summary[(e, d, "all")] for e, d in columns]
    lines.append(f"| all: mean \\|α̂ − α\\| [against the implied α] | ({floor:.3f}) | " + " | ".join(
        f"**{c['mean_abs_error']:.3f}** [{c['mean_abs_error_vs_implied_alpha']:.3f}]" for c in cells) + " |")
    seconds = [r["seconds"] for r in runs]
    text = "\n".join(lines) + f"\n\nseconds per estimate: {min(seconds):.0f}–{max(seconds):.0f} (median {np.median(seconds):.0f})"
    first_direction = results["estimate_alpha_config"]["directions"][0]  # the one whose interval is recorded
    for estimator in dict.fromkeys(r["estimator"] for r in runs):
        mine = [r for r in runs if r["estimator"] == estimator and r.get("alpha_interval")]
        if mine:  # the 95 % bootstrap interval of the first direction: how often it holds α, how wide it is
            held = np.mean([lo <= r["alpha"] <= hi for r in mine for lo, hi in [r["alpha_interval"]]])
            held_implied = np.mean([lo <= r["implied_alpha"] <= hi for r in mine for lo, hi in [r["alpha_interval"]]])
            width = np.mean([hi - lo for r in mine for lo, hi in [r["alpha_interval"]]])
            # the flags of today's rule on the first direction (the stored ones may be of an earlier rule)
            flagged = np.mean([bool(algorithm1.alpha_flags([{
                "direction": first_direction, "alpha": r[f"alpha_{first_direction}"],
                "clipped": False, "alpha_interval": r["alpha_interval"], "interval_level": 0.95,
                "trace": [{"held_out_auc": r["held_out_auc"]}]}])) for r in mine])
            text += (f"\n{estimator}: the 95 % interval holds α in {held:.0%} of {len(mine)} runs (the implied α in "
                     f"{held_implied:.0%}), mean width {width:.3f}; {flagged:.0%} of runs flagged")
    return text


def plot(runs: list[dict], args, path: Path) -> None:
    fig = plots.figure((4.5 * len(args.estimators), 3.6))
    axes = fig.subplots(1, len(args.estimators), squeeze=False)
    for ax, estimator in zip(axes[0], args.estimators):
        for direction, marker in [(d, m) for d, m in (("under", "o"), ("over", "s")) if d in args.directions]:
            mine = [r for r in runs if r["estimator"] == estimator]
            ax.scatter([r["alpha"] for r in mine], [r[f"alpha_{direction}"] for r in mine], marker=marker,
                       alpha=0.7, label=f"α̂ {direction}")
        ax.plot([0, 0.6], [0, 0.6], "k--", lw=0.8, label="α̂ = α")
        ax.set_xlabel("true α"), ax.set_ylabel("α̂"), ax.set_title(f"Hopper-v5, {estimator}")
        ax.set_xlim(0, 0.6), ax.set_ylim(0, 1)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    main()
