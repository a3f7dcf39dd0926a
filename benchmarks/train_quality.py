"""Imitation quality: COMPILER, COMPILER-E and the baselines on one env-step budget.

    python benchmarks/train_quality.py --pool hopper2@1 --store /work/bench/store \\
        --alphas 0.1 0.3 --seeds 0 1 --steps 1000000
    python benchmarks/train_quality.py --pool demo-invertedpendulum-v5@1 --alphas 0.2 --seeds 0 \\
        --steps 100000 --out benchmarks/results/train_quality_ip.json   # the quick check

For each α: one annotation of N = 100 trajectories (annotation seed 0), then every method
and seed through `vpil train` with the stage's defaults and the same `--steps`. COMPILER-E
estimates α itself (estimate-alpha's defaults; the estimate is an artifact of its own);
`compiler-e-transition` trains it on Algorithm 1's per-transition estimate instead.
Reports per run the final deterministic evaluation (10 episodes, fixed seeds), its
normalised value (random policy 0, the pool's expert tier 1), the paper's metric (mean
return of the last 100 training episodes) and wall time; and a learning-curve plot per α.

`--report` prints the Markdown tables of docs/benchmarks.md from --out and trains nothing.

Writes benchmarks/results/train_quality.json and .png (or --out). Runs accumulate: the runs
already in --out (same pool and budget) are kept, a run of the same (α, seed, method) is
replaced, and the summary and plot cover them all, so seeds and methods can be added later.
"""

from __future__ import annotations

import argparse
import json
import platform
from pathlib import Path

import numpy as np

from vpil_data import api
from vpil_data.artifacts.store import Store
from vpil_data.formats.tables import read_table, rows
from vpil_data.imitation.adversarial import AdversarialConfig
from vpil_data.imitation.discriminator import DiscriminatorConfig
from vpil_data.kinds.policy import CURVE_FILE
from vpil_data.stages import annotate, estimate_alpha, train
from vpil_data.report import plots

RESULTS = Path(__file__).parent / "results"
# benchmark method -> (`vpil train --method`, `--objective`, `--d-sampling`: None is the method's own);
# compiler-e-transition also changes the α estimate
METHODS = {"compiler": ("compiler", "paper", None), "compiler-e": ("compiler-e", "paper", None),
           "gail": ("gail", "paper", None), "gail-expert": ("gail-expert", "paper", None), "bc": ("bc", "paper", None),
           "compiler-reference": ("compiler", "reference", None), "compiler-e-transition": ("compiler-e", "paper", None),
           "compiler-uniform": ("compiler", "paper", "transition")}


class Reporter:
    """Prints a training run's progress about every 100,000 env steps (the log of a long run)."""

    def __init__(self, label: str) -> None:
        self.label, self.next = label, 0

    def __call__(self, task, completed, total, **fields) -> None:
        if task == "train" and completed >= self.next:
            shown = {k: round(v, 3) for k, v in fields.items() if isinstance(v, float)}
            print(f"{self.label} {task} {completed} {shown}", flush=True)
            self.next = completed + 100_000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pool")
    parser.add_argument("--store", default="vpil-store")
    parser.add_argument("--alphas", type=float, nargs="+", default=[0.1, 0.3])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--methods", nargs="+", choices=list(METHODS), default=[
        "compiler", "compiler-e", "gail", "gail-expert", "bc", "compiler-reference"])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--out", default=str(RESULTS / "train_quality.json"))
    parser.add_argument("--report", action="store_true", help="print --out's results as Markdown tables")
    parser.add_argument("--reference-from", nargs="+", default=[], metavar="FILE",
                        help="with --report: normalise runs made before the per-mode reference by the expert returns "
                             "of these results' runs with the same seed (the same evaluation seeds)")
    args = parser.parse_args()
    if args.report:
        runs = json.loads(Path(args.out).read_text())["runs"]
        references = [r for f in args.reference_from for r in json.loads(Path(f).read_text())["runs"]]
        print(markdown(with_reference(runs, references) if references else runs))
        return
    if args.pool is None:
        parser.error("--pool is required to train")

    store = Store(args.store)
    runs = earlier_runs(Path(args.out), args)
    for alpha in args.alphas:
        annotation = annotate.run(annotate.AnnotateConfig(args.pool, alpha, 100, seed=0,
                                                          name=f"quality-a{alpha}"), store).artifact
        for seed in args.seeds:
            for method in args.methods:
                train_method, objective, sampling = METHODS[method]
                alpha_estimate = None
                if method == "compiler-e-transition":  # α̂ per (s, a) over 3 iterations, Adam classifier
                    alpha_estimate = estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(
                        annotation.ref, iterations=3, score_level="transition", seed=seed,
                        name=f"quality-a{alpha}-transition-s{seed}"), store).artifact.ref
                adversarial = AdversarialConfig(discriminator=DiscriminatorConfig(sampling=sampling))
                config = train.TrainConfig(annotation.ref, train_method, objective=objective,
                                           alpha_estimate=alpha_estimate, steps=args.steps, adversarial=adversarial,
                                           eval_every=max(1, args.steps // 10), seed=seed,
                                           name=f"quality-a{alpha}-{method}-s{seed}")
                result = api.run(config, store, progress=Reporter(f"a{alpha} {method} s{seed}"))  # compiler-e: α̂ first
                m = result.artifact.metrics
                curve = rows(read_table(result.artifact.file(CURVE_FILE), "learning-curve"))
                run = {"alpha": alpha, "seed": seed, "method": method, "policy": result.artifact.ref,
                       "alpha_used": m.alpha, "final_return": m.final_return_mean,
                       "final_normalised": m.final_normalised_return, "last100": m.train_return_last100,
                       "last100_normalised": m.train_normalised_last100, "env_steps": m.env_steps,
                       "wall_time_s": m.wall_time_s, "random_return": m.random_return,
                       "expert_return_deterministic": m.expert_return_deterministic,
                       "expert_return_stochastic": m.expert_return_stochastic,
                       "final_stochastic_return": m.final_stochastic_return_mean,
                       "final_stochastic_normalised": m.final_stochastic_normalised_return,
                       "sampling": m.discriminator_sampling,
                       "curve": [(r["step"], r["eval_return_mean"], r["train_return_last100"]) for r in curve]}
                runs = [r for r in runs if (r["alpha"], r["seed"], r["method"]) != (alpha, seed, method)] + [run]
                print(json.dumps({k: v for k, v in run.items() if k != "curve"}), flush=True)

    alphas = sorted({r["alpha"] for r in runs})
    methods = list(dict.fromkeys(r["method"] for r in runs))
    summary = []
    for alpha in alphas:
        for method in methods:
            mine = [r for r in runs if r["alpha"] == alpha and r["method"] == method]
            if mine:
                summary.append({"alpha": alpha, "method": method, "seeds": len(mine),
                                "final_normalised_mean": float(np.mean([r["final_normalised"] for r in mine])),
                                "last100_normalised_mean": float(np.mean([r["last100_normalised"] for r in mine]))
                                if all(r["last100_normalised"] is not None for r in mine) else None,
                                "final_return_mean": float(np.mean([r["final_return"] for r in mine])),
                                "last3_eval_mean": float(np.mean([last3_eval(r) for r in mine])),
                                "last100_mean": float(np.mean([r["last100"] for r in mine if r["last100"] is not None]))
                                if any(r["last100"] is not None for r in mine) else None})
    out = {"benchmark": "train_quality", "pool": args.pool, "steps": args.steps,
           "machine": {"platform": platform.platform(), "python": platform.python_version()},
           "summary": summary, "runs": runs}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    for row in summary:
        print(row)
    plot(runs, alphas, methods, Path(args.out).with_suffix(".png"))


LABELS = {"compiler": "COMPILER", "compiler-e": "COMPILER-E", "gail": "GAIL (Γ+ as demonstrations)",
          "gail-expert": "GAIL on the expert episodes (skyline)", "bc": "BC on Γ+",
          "compiler-reference": "COMPILER, `--objective reference`",
          "compiler-e-transition": "COMPILER-E, α̂ per transition over 3 iterations (Adam)",
          "compiler-uniform": "COMPILER, `--d-sampling transition` (every transition weighs the same)"}


def expert_deterministic(run: dict) -> float:
    """The deterministic expert return a run is normalised by (runs before the per-mode
    reference carry the pool's sampled expert-tier mean as ``expert_return``)."""
    return run.get("expert_return_deterministic", run.get("expert_return"))


def last3_eval(run: dict) -> float:
    """Mean deterministic return of a run's last 3 evaluations."""
    return float(np.mean([c[1] for c in run["curve"][-3:]]))


def with_reference(runs: list[dict], references: list[dict]) -> list[dict]:
    """Runs without the per-mode reference, normalised by the expert returns that a run with
    the same seed measured on the same evaluation seeds (raw returns unchanged)."""
    by_seed = {r["seed"]: r for r in references}
    out = []
    for r in runs:
        if "expert_return_deterministic" not in r:
            ref = by_seed[r["seed"]]
            assert abs(ref["random_return"] - r["random_return"]) < 1e-6, "not the same evaluation seeds"
            scale = lambda value, expert: None if value is None else (value - r["random_return"]) / (expert - r["random_return"])  # noqa: E731
            r = {**r, "expert_return_deterministic": ref["expert_return_deterministic"],
                 "expert_return_stochastic": ref["expert_return_stochastic"], "final_stochastic_return": None,
                 "final_stochastic_normalised": None,
                 "final_normalised": scale(r["final_return"], ref["expert_return_deterministic"]),
                 "last100_normalised": scale(r["last100"], ref["expert_return_stochastic"])}
        out.append(r)
    return out


def markdown(runs: list[dict]) -> str:
    """One table per α: per method, each seed's value and their mean. Runs with the per-mode
    reference get raw returns with the normalised ones in brackets, in both action modes."""
    def cell(values: list[float | None], digits: int = 2) -> str:
        values = [v for v in values if v is not None]
        if not values:
            return "—"
        each = " / ".join(f"{v:.{digits}f}" for v in values)
        return f"{each} (**{np.mean(values):.{digits}f}**)" if len(values) > 1 else each

    def raw_and_normalised(mine: list[dict], raw: str, normalised: str) -> str:
        if any(r.get(raw) is None for r in mine):
            return "—"
        return f"{cell([r[raw] for r in mine], 0)} [{cell([r[normalised] for r in mine])}]"

    both_modes = all("expert_return_deterministic" in r for r in runs)
    lines = []
    for alpha in sorted({r["alpha"] for r in runs}):
        if both_modes:
            lines += [f"α = {alpha}:", "", "| method | seeds | α used | final eval, mean action: return [normalised] | "
                      "final eval, sampled actions | last 100 training episodes (sampled; the paper's metric) | wall time |",
                      "|---|---|---|---|---|---|---|"]
        else:
            lines += [f"α = {alpha}:", "", "| method | seeds | α used | final deterministic eval (10 episodes) | "
                      "mean of the last 3 evaluations | last 100 training episodes (the paper's metric) | wall time |",
                      "|---|---|---|---|---|---|---|"]
        for method in dict.fromkeys([*LABELS, *(r["method"] for r in runs)]):
            mine = sorted((r for r in runs if r["alpha"] == alpha and r["method"] == method), key=lambda r: r["seed"])
            if not mine:
                continue
            used = " / ".join(f"{r['alpha_used']:.3f}" for r in mine) if mine[0]["alpha_used"] is not None else "—"
            wall = " / ".join(f"{r['wall_time_s']:.0f} s" for r in mine)
            head = f"| {LABELS.get(method, method)} | {', '.join(str(r['seed']) for r in mine)} | {used} | "
            if both_modes:
                lines.append(head + f"{raw_and_normalised(mine, 'final_return', 'final_normalised')} | "
                             f"{raw_and_normalised(mine, 'final_stochastic_return', 'final_stochastic_normalised')} | "
                             f"{raw_and_normalised(mine, 'last100', 'last100_normalised')} | {wall} |")
                continue
            last3 = [(last3_eval(r) - r["random_return"]) / (expert_deterministic(r) - r["random_return"])
                     if len(r["curve"]) > 1 else None for r in mine]
            lines.append(head + f"{cell([r['final_normalised'] for r in mine])} | {cell(last3)} | "
                         f"{cell([r['last100_normalised'] for r in mine])} | {wall} |")
        if both_modes:  # each seed has its own evaluation seeds, so its own reference
            by_seed = {r["seed"]: r for r in runs if r["alpha"] == alpha}
            lines += ["", "The expert tier on each seed's evaluation seeds (seed: mean action / sampled actions / "
                          "random policy): " + "; ".join(
                              f"{seed}: {r['expert_return_deterministic']:.0f} / {r['expert_return_stochastic']:.0f} / "
                              f"{r['random_return']:.0f}" for seed, r in sorted(by_seed.items())) + "."]
        lines.append("")
    return "\n".join(lines)


def earlier_runs(out: Path, args) -> list[dict]:
    """The runs of an earlier invocation with the same pool and budget (none if --out is new)."""
    if not out.exists():
        return []
    earlier = json.loads(out.read_text())
    if (earlier["pool"], earlier["steps"]) != (args.pool, args.steps):
        raise SystemExit(f"{out} holds runs of pool {earlier['pool']} at {earlier['steps']} steps; "
                         f"choose another --out for {args.pool} at {args.steps}")
    return earlier["runs"]


def plot(runs: list[dict], alphas: list[float], methods: list[str], path: Path) -> None:
    fig = plots.figure((5 * len(alphas), 3.6))
    axes = fig.subplots(1, len(alphas), squeeze=False)
    for ax, alpha in zip(axes[0], alphas):
        for method in methods:
            mine = [r for r in runs if r["alpha"] == alpha and r["method"] == method and len(r["curve"]) > 1]
            if not mine:
                continue
            steps = [c[0] for c in mine[0]["curve"]]
            values = np.mean([[c[1] for c in r["curve"]] for r in mine], axis=0)
            ax.plot(steps, values, marker=".", label=f"{method} ({len(mine)} seeds)")
        reference = [r for r in runs if r["alpha"] == alpha]
        if reference:
            ax.axhline(expert_deterministic(reference[0]), color="k", ls="--", lw=0.8, label="expert tier")
        for method in methods:
            flat = [r for r in runs if r["alpha"] == alpha and r["method"] == method and len(r["curve"]) == 1]
            if flat:
                ax.axhline(np.mean([r["final_return"] for r in flat]), ls=":", lw=1, label=method)
        ax.set_xlabel("env steps"), ax.set_ylabel("deterministic return"), ax.set_title(f"α = {alpha}")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


if __name__ == "__main__":
    main()
