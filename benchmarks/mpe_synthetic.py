"""Mixture-proportion estimators alone, on synthetic scores with a known β.

    python benchmarks/mpe_synthetic.py                       # the full grid, 50 seeds
    python benchmarks/mpe_synthetic.py --seeds 5 --sizes 500  # a quick look

1-D case: P ~ N(μ, 1), N ~ N(−μ, 1), the mixture U holds exactly round(β·n) points from P
and the rest from N; n_p = n_u = n. BBE (both variants) and KM (both rules, 1-D scores
binned into 100 weighted points) get the raw x, which is monotone in the P-vs-N
likelihood ratio (BBE uses only ranks, so any increasing score gives it the same answer).
Elkan–Noto needs probability-like scores and gets the calibrated posterior
f(x) = Pr(P | x) = σ(2μx) of equal priors. KM searches λ in [1, 8], so it cannot report
more than 0.875 (β = 0.9 is out of its reach by construction).

2-D case: Ramaswamy et al.'s demo, κ = 0.4 (mixture 240 from N(0, I₂) + 160 from
N([2, 2], I₂), component 400 from N([2, 2], I₂)), KM only.

Reports the mean absolute error per (estimator, μ, β, n), the bias, the time per estimate,
and the targets: BBE MAE at n = 2,500 ≤ 0.04 (μ = 1) and ≤ 0.015 (μ = 2), averaged over β;
KM on the demo within 0.05 of κ. Writes benchmarks/results/mpe_synthetic.json (and a PNG).
BLAS runs on one thread (``OPENBLAS_NUM_THREADS`` etc., unless already set) so timings do
not depend on what else shares the cores.
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from vpil_data.mpe import bbe, elkan_noto, km1, km2  # noqa: E402
from vpil_data.report import plots

RESULTS = Path(__file__).parent / "results"
ESTIMATORS_1D = {
    "bbe": lambda p, u, mu: bbe(p, u),
    "bbe-reference": lambda p, u, mu: bbe(p, u, variant="reference"),
    "en": lambda p, u, mu: elkan_noto(_posterior(p, mu), _posterior(u, mu)),
    "km1": lambda p, u, mu: km1(p, u),
    "km2": lambda p, u, mu: km2(p, u),
}
TARGETS = {1.0: 0.04, 2.0: 0.015}  # BBE MAE at n = 2,500, averaged over β
TARGET_N = 2500


def _posterior(x: np.ndarray, mu: float) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-2.0 * mu * x))


def gaussian_scores(mu: float, beta: float, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    k = int(round(beta * n))
    component = rng.normal(mu, 1.0, n)
    mixture = np.concatenate([rng.normal(mu, 1.0, k), rng.normal(-mu, 1.0, n - k)])
    return component, mixture


def ramaswamy_demo(rng: np.random.Generator, kappa: float = 0.4, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    k = int(round(kappa * n))
    mixture = np.concatenate([rng.normal(0.0, 1.0, (n - k, 2)), rng.normal(2.0, 1.0, (k, 2))])
    return rng.normal(2.0, 1.0, (n, 2)), mixture


def timed(call):
    start = time.perf_counter()
    result = call()
    return result, time.perf_counter() - start


def run_grid(args: argparse.Namespace) -> list[dict]:
    rows = []
    for mu_index, mu in enumerate(args.mus):
        for beta_index, beta in enumerate(args.betas):
            for n in args.sizes:
                estimates = {name: [] for name in args.estimators}
                seconds = {name: [] for name in args.estimators}
                clipped = {name: 0 for name in args.estimators}
                for seed in range(args.seeds):
                    rng = np.random.default_rng([seed, mu_index, beta_index, n])
                    component, mixture = gaussian_scores(mu, beta, n, rng)
                    for name in args.estimators:
                        if name.startswith("km") and seed >= args.km_seeds:
                            continue
                        result, elapsed = timed(lambda: ESTIMATORS_1D[name](component, mixture, mu))
                        estimates[name].append(result.beta)
                        seconds[name].append(elapsed)
                        clipped[name] += result.clipped
                for name in args.estimators:
                    values = np.array(estimates[name])
                    rows.append({
                        "estimator": name, "mu": mu, "beta": beta, "n": n, "seeds": int(values.size),
                        "mae": float(np.mean(np.abs(values - beta))), "bias": float(np.mean(values - beta)),
                        "sd": float(np.std(values)), "max_abs_error": float(np.max(np.abs(values - beta))),
                        "clipped": int(clipped[name]), "seconds_per_estimate": float(np.mean(seconds[name])),
                    })
                print(f"  μ={mu:g} β={beta:g} n={n}: " + "  ".join(
                    f"{row['estimator']} {row['mae']:.4f}" for row in rows[-len(args.estimators):]), flush=True)
    return rows


def run_demo(args: argparse.Namespace) -> dict:
    kappa = 0.4
    out = {"kappa": kappa, "n_per_side": 400, "seeds": args.demo_seeds}
    for name, estimator in (("km1", km1), ("km2", km2)):
        values, seconds, fallbacks = [], [], 0
        for seed in range(args.demo_seeds):
            component, mixture = ramaswamy_demo(np.random.default_rng([seed, 99]), kappa)
            result, elapsed = timed(lambda: estimator(component, mixture))
            values.append(result.beta)
            seconds.append(elapsed)
            fallbacks += bool(result.details.get("fallback"))
        values = np.array(values)
        out[name] = {
            "rule": "gradient" if name == "km1" else "sample_size", "mean": float(values.mean()),
            "sd": float(values.std()), "mae": float(np.mean(np.abs(values - kappa))),
            "max_abs_error": float(np.max(np.abs(values - kappa))),
            "within_0.05": int(np.sum(np.abs(values - kappa) < 0.05)), "fallbacks": fallbacks,
            "mean_within_0.05": bool(abs(values.mean() - kappa) < 0.05),
            "seconds_per_estimate": float(np.mean(seconds)), "estimates": values.round(4).tolist(),
        }
    return out


def summarise(rows: list[dict], args: argparse.Namespace) -> dict:
    targets = {}
    for variant in ("bbe", "bbe-reference"):
        for mu, limit in TARGETS.items():
            chosen = [r for r in rows if r["estimator"] == variant and r["mu"] == mu and r["n"] == TARGET_N]
            if not chosen:
                continue
            mae = float(np.mean([r["mae"] for r in chosen]))
            targets[f"{variant}_mu{mu:g}"] = {
                "n": TARGET_N, "target_mae": limit, "mae_over_beta": mae, "met": mae <= limit,
                "per_beta": {f"{r['beta']:g}": r["mae"] for r in chosen},
            }
    timing = {}
    for name in args.estimators:
        timing[name] = {str(n): float(np.mean([r["seconds_per_estimate"] for r in rows
                                               if r["estimator"] == name and r["n"] == n])) for n in args.sizes}
    return {"bbe_targets": targets, "seconds_per_estimate": timing}


def print_tables(rows: list[dict], summary: dict, demo: dict | None, args: argparse.Namespace) -> None:
    names = args.estimators
    print("\nMean absolute error of β̂ (1-D Gaussians; KM seeds: %d, others: %d)" % (min(args.km_seeds, args.seeds),
                                                                                  args.seeds))
    print(f"{'μ':>3} {'β':>4} {'n':>5}  " + " ".join(f"{name:>13}" for name in names))
    for mu in args.mus:
        for beta in args.betas:
            for n in args.sizes:
                cells = {r["estimator"]: r for r in rows if r["mu"] == mu and r["beta"] == beta and r["n"] == n}
                print(f"{mu:>3g} {beta:>4g} {n:>5}  " + " ".join(f"{cells[name]['mae']:>13.4f}" for name in names))
    print("\nBBE targets at n_p = n_u = 2,500 (MAE averaged over β; per β in brackets)")
    for key, target in summary["bbe_targets"].items():
        per_beta = ", ".join(f"β={b}: {m:.4f}" for b, m in target["per_beta"].items())
        print(f"  {key:<20} {target['mae_over_beta']:.4f} (target ≤ {target['target_mae']}) "
              f"{'met' if target['met'] else 'NOT met'}  [{per_beta}]")
    print("\nSeconds per estimate (mean over μ, β, seeds)")
    print(f"{'n':>5}  " + " ".join(f"{name:>13}" for name in names))
    for n in args.sizes:
        print(f"{n:>5}  " + " ".join(f"{summary['seconds_per_estimate'][name][str(n)]:>13.5f}" for name in names))
    if demo:
        print(f"\nRamaswamy demo, κ = {demo['kappa']}, {demo['seeds']} seeds")
        for name in ("km1", "km2"):
            d = demo[name]
            print(f"  {name} (rule {d['rule']}): mean {d['mean']:.4f} ± {d['sd']:.4f}, MAE {d['mae']:.4f}, "
                  f"max error {d['max_abs_error']:.4f}, {d['within_0.05']}/{demo['seeds']} within 0.05, "
                  f"{d['seconds_per_estimate']:.2f} s per estimate")


def plot(rows: list[dict], args: argparse.Namespace, path: Path) -> None:
    fig = plots.figure((5 * len(args.mus), 3.8))
    axes = fig.subplots(1, len(args.mus), sharey=True, squeeze=False)
    for ax, mu in zip(axes[0], args.mus):
        for name in args.estimators:
            mae = [np.mean([r["mae"] for r in rows if r["estimator"] == name and r["mu"] == mu and r["n"] == n])
                   for n in args.sizes]
            ax.plot(args.sizes, mae, marker="o", label=name)
        if mu in TARGETS:
            ax.axhline(TARGETS[mu], color="grey", linestyle=":", label="BBE target")
        ax.set_xscale("log"), ax.set_yscale("log")
        ax.set_xticks(args.sizes, [str(n) for n in args.sizes]), ax.minorticks_off()
        ax.set_xlabel("n_p = n_u"), ax.set_title(f"μ = {mu:g} (MAE averaged over β)")
    axes[0][0].set_ylabel("mean absolute error of β̂")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mus", type=float, nargs="+", default=[1.0, 2.0])
    parser.add_argument("--betas", type=float, nargs="+", default=[0.1, 0.5, 0.9])
    parser.add_argument("--sizes", type=int, nargs="+", default=[500, 1000, 2500, 5000])
    parser.add_argument("--seeds", type=int, default=50, help="seeds per (μ, β, n)")
    parser.add_argument("--km-seeds", type=int, default=50, help="seeds per (μ, β, n) for KM (at most --seeds)")
    parser.add_argument("--demo-seeds", type=int, default=20, help="seeds of the Ramaswamy demo (0: skip)")
    parser.add_argument("--estimators", nargs="+", default=list(ESTIMATORS_1D), choices=list(ESTIMATORS_1D))
    parser.add_argument("--out", type=Path, default=RESULTS / "mpe_synthetic.json")
    parser.add_argument("--no-plot", action="store_true")
    args = parser.parse_args()

    start = time.perf_counter()
    warm_p, warm_u = gaussian_scores(1.0, 0.5, 200, np.random.default_rng(0))
    for name in args.estimators:  # first calls pay for imports and caches: keep them out of the timings
        ESTIMATORS_1D[name](warm_p, warm_u, 1.0)
    print("1-D Gaussian scores:", flush=True)
    rows = run_grid(args)
    demo = run_demo(args) if args.demo_seeds > 0 else None
    summary = summarise(rows, args)
    print_tables(rows, summary, demo, args)
    report = {
        "benchmark": "mpe_synthetic",
        "command": "python benchmarks/mpe_synthetic.py " + " ".join(
            f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
            for k, v in vars(args).items() if k not in ("out", "no_plot")),
        "setup": {
            "scores": "P ~ N(mu, 1), N ~ N(-mu, 1); U holds exactly round(beta*n) points from P; n_p = n_u = n",
            "bbe_and_km_score": "raw x (higher = more P-like); KM bins it into 100 weighted points",
            "en_score": "calibrated posterior sigmoid(2*mu*x)",
            "km_lambda_max": 8.0, "km_note": "kappa-hat <= 0.875 by construction, so beta = 0.9 is out of reach",
            "seeds": args.seeds, "km_seeds": min(args.km_seeds, args.seeds),
        },
        "environment": {"python": platform.python_version(), "numpy": np.__version__,
                        "machine": platform.machine(), "cpu_count": os.cpu_count(),
                        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS")},
        "rows": rows, "summary": summary, "ramaswamy_demo": demo,
        "wall_seconds": time.perf_counter() - start,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"\nwrote {args.out}")
    if not args.no_plot:
        png = args.out.with_suffix(".png")
        plot(rows, args, png)
        print(f"wrote {png}")


if __name__ == "__main__":
    main()
