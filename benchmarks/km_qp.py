"""KM's simplex QP: our active-set solver against maintained QP solvers, on the QPs KM solves.

    python benchmarks/km_qp.py                    # one seed each: 6.5 minutes on 2 cores, mostly the 2-D demo
    python benchmarks/km_qp.py --demo-seeds 0     # 1-D only: 16 s
    python benchmarks/km_qp.py --seeds 3 --sizes 500 1000 2500 5000 --demo-seeds 3 --large-seeds 1

Every d̂(λ) of the kernel mean estimator (:mod:`vpil_data.mpe.kernel_mean`) is the QP
``min (u − v)ᵀK(u − v) over the simplex {v ≥ 0, Σv = 1}``. The instances are the ones KM
itself builds: ``km`` (both rules) is run with :func:`simplex_qp` wrapped so that each
(K, u, warm start, tolerances) it asks for is recorded, on the synthetic data of
``benchmarks/mpe_synthetic.py``:

* ``1d``: P ~ N(μ, 1), N ~ N(−μ, 1), β ∈ {0.1, 0.5, 0.9}, n a side from ``--sizes``; the
  scores are binned, so each QP has at most 100 variables (what KM does with 1-D scores);
* ``demo2d``: Ramaswamy et al.'s demo (2-D, κ = 0.4, 400 a side): 800 variables;
* ``large2d``: the same with 2,000 a side, KM's ``subsample`` cap: 4,000 variables; only
  the solvers in ``--large-solvers`` run, the first ``--large-qps`` QPs of each run are
  given to all of them, and KM is re-run end to end (and given every QP) only with those in
  ``--large-km-solvers``.

Solvers (``--solvers``): ``ours`` (as KM calls it: KM's tolerances, KM's warm start),
``ours-cold`` (the same without the warm start), ``ours-tight`` (no warm start, tol 1e-13,
as accurate as it goes), ``clarabel`` (interior point, tolerances 1e-12), ``daqp`` (dual
active set, K plus a ridge of 1e-10·max Kᵢᵢ, and its proximal mode on top where that fails:
the proximal mode alone left d̂ off by up to 1e-3 in KM's unit below), ``daqp-warm`` (the
same, started at KM's warm start), ``quadprog`` (Goldfarb–Idnani, K
plus a ridge of 1e-10·max Kᵢᵢ since it needs a positive definite matrix), ``osqp`` (ADMM,
tolerances 1e-10, polished) and ``slsqp`` (scipy.optimize). Each maintained solver is
called directly (no front end) and, but for daqp-warm, cold; its point is clipped at 0 and rescaled to sum 1
before f is evaluated, so every objective compared is that of a feasible point.

Per solver and case: the wall time per solve (median over ``--repeats``, then the median
over QPs), the largest constraint violation of the raw point, the objective's gap to the
best any solver found, the error of d̂ = √f relative to max(d̂, MMD) (KM asks for 1e-5 in
that unit), and KM1 / KM2 re-run end to end with that solver plugged in: the largest
|κ̂ − κ̂_ours| and the time per estimate. Writes benchmarks/results/km_qp.json. BLAS runs
on one thread (as in mpe_synthetic.py) unless ``OPENBLAS_NUM_THREADS`` etc. are set.
Needs the ``bench`` extra (clarabel, daqp, quadprog, osqp, scipy).
"""

from __future__ import annotations

import os

for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import importlib.metadata  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from mpe_synthetic import gaussian_scores, ramaswamy_demo  # noqa: E402

import vpil_data.mpe.kernel_mean as kernel_mean  # noqa: E402

RESULTS = Path(__file__).parent / "results"
OURS = kernel_mean.simplex_qp
RULES = {"km1": "gradient", "km2": "sample_size"}


# ----------------------------------------------------------------------------- the solvers
# Each takes (K, u, v0, tol, rtol) as KM passes them and returns the raw point v.

def _ours(K, u, v0, tol, rtol):
    return OURS(K, u, v0=v0, tol=tol, rtol=rtol)[0]


def _ours_cold(K, u, v0, tol, rtol):
    return OURS(K, u, tol=tol, rtol=rtol)[0]


def _ours_tight(K, u, v0, tol, rtol):
    return OURS(K, u, tol=1e-13)[0]


def _clarabel(K, u, v0, tol, rtol):
    import clarabel
    import scipy.sparse as sparse

    n = u.size
    P = sparse.csc_matrix(np.triu(2.0 * K))
    A = sparse.vstack([sparse.csc_matrix(np.ones((1, n))), -sparse.identity(n, format="csc")]).tocsc()
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    solver = clarabel.DefaultSolver(P, -2.0 * (K @ u), A, np.r_[1.0, np.zeros(n)],
                                    [clarabel.ZeroConeT(1), clarabel.NonnegativeConeT(n)], settings)
    solution = solver.solve()
    if str(solution.status) not in ("Solved", "AlmostSolved"):
        raise RuntimeError(f"clarabel: {solution.status}")
    return np.array(solution.x)


def _daqp(K, u, v0, tol, rtol, warm=False):
    import daqp

    n = u.size
    H = 2.0 * K + (2e-10 * float(np.diag(K).max())) * np.eye(n)  # more accurate here than its eps_prox mode alone
    sense = np.r_[np.zeros(n), 5.0].astype(np.int32)  # 5: the last row (Σv) is an equality
    start = {"primal_start": np.ascontiguousarray(v0, dtype=float)} if warm and v0 is not None else {}
    for prox in (0.0, 1e-6):  # where the ridge alone fails (exit flag -2), its proximal mode on top
        x, _, flag, _ = daqp.solve(H, -2.0 * (K @ u), np.ones((1, n)), np.r_[np.full(n, np.inf), 1.0],
                                   np.r_[np.zeros(n), 1.0], sense, eps_prox=prox, **start)
        if flag == 1:
            return np.array(x)
    raise RuntimeError(f"daqp: exit flag {flag}")


def _daqp_warm(K, u, v0, tol, rtol):
    return _daqp(K, u, v0, tol, rtol, warm=True)


def _quadprog(K, u, v0, tol, rtol):
    import quadprog

    n = u.size
    G = 2.0 * K + (2e-10 * float(np.diag(K).max())) * np.eye(n)
    C = np.hstack([np.ones((n, 1)), np.eye(n)])
    return quadprog.solve_qp(G, 2.0 * (K @ u), C, np.r_[1.0, np.zeros(n)], 1)[0]


def _osqp(K, u, v0, tol, rtol):
    import osqp
    import scipy.sparse as sparse

    n = u.size
    A = sparse.vstack([sparse.csc_matrix(np.ones((1, n))), sparse.identity(n, format="csc")]).tocsc()
    solver = osqp.OSQP()
    solver.setup(P=sparse.csc_matrix(np.triu(2.0 * K)), q=-2.0 * (K @ u), A=A, l=np.r_[1.0, np.zeros(n)],
                 u=np.r_[1.0, np.full(n, np.inf)], verbose=False, eps_abs=1e-10, eps_rel=1e-10, polishing=True,
                 max_iter=100000)
    return np.array(solver.solve().x)


def _slsqp(K, u, v0, tol, rtol):
    from scipy.optimize import minimize

    n = u.size
    c = K @ u
    result = minimize(lambda v: v @ K @ v - 2.0 * (c @ v), np.full(n, 1.0 / n), jac=lambda v: 2.0 * (K @ v - c),
                      method="SLSQP", bounds=[(0.0, None)] * n,
                      constraints=[{"type": "eq", "fun": lambda v: v.sum() - 1.0, "jac": lambda v: np.ones(n)}],
                      options={"ftol": 1e-15, "maxiter": 1000})
    return result.x


SOLVERS = {"ours": _ours, "ours-cold": _ours_cold, "ours-tight": _ours_tight, "clarabel": _clarabel,
           "daqp": _daqp, "daqp-warm": _daqp_warm, "quadprog": _quadprog, "osqp": _osqp, "slsqp": _slsqp}
PACKAGES = {"clarabel": "clarabel", "daqp": "daqp", "daqp-warm": "daqp", "quadprog": "quadprog", "osqp": "osqp",
            "slsqp": "scipy"}


def feasible(v: np.ndarray) -> tuple[np.ndarray, float]:
    """The point clipped at 0 and rescaled to sum 1, and the raw point's constraint violation."""
    violation = max(0.0, -float(v.min()), abs(float(v.sum()) - 1.0))
    w = np.maximum(v, 0.0)
    return w / w.sum(), violation


def objective(K: np.ndarray, u: np.ndarray, w: np.ndarray) -> float:
    r = u - w
    return max(float(r @ K @ r), 0.0)


# ----------------------------------------------------------------------------- the instances

def datasets(args: argparse.Namespace) -> list[dict]:
    out = []
    for seed in range(args.seeds):
        for mu_index, mu in enumerate(args.mus):
            for beta_index, beta in enumerate(args.betas):
                for n in args.sizes:
                    component, mixture = gaussian_scores(mu, beta, n, np.random.default_rng([seed, mu_index,
                                                                                             beta_index, n]))
                    out.append({"case": "1d", "name": f"mu={mu:g} beta={beta:g} n={n} seed={seed}", "truth": beta,
                                "component": component, "mixture": mixture})
    for seed in range(args.demo_seeds):
        component, mixture = ramaswamy_demo(np.random.default_rng([seed, 99]))
        out.append({"case": "demo2d", "name": f"demo seed={seed}", "truth": 0.4, "component": component,
                    "mixture": mixture})
    for seed in range(args.large_seeds):
        component, mixture = ramaswamy_demo(np.random.default_rng([seed, 199]), n=2000)
        out.append({"case": "large2d", "name": f"demo 2000 a side seed={seed}", "truth": 0.4, "component": component,
                    "mixture": mixture})
    return out


def run_km(data: dict, rule: str, solver) -> tuple[float, float, list, float]:
    """κ̂ of ``km`` with ``solver`` in place of simplex_qp, the seconds, the QPs it asked for, the MMD."""
    asked = []

    def plugged(K, u, *, v0=None, tol=1e-12, rtol=0.0, max_iter=5000):
        asked.append((K, np.array(u, dtype=float), None if v0 is None else np.array(v0), tol, rtol))
        if solver is _ours:  # exactly what km does without the wrapper
            return OURS(K, u, v0=v0, tol=tol, rtol=rtol, max_iter=max_iter)
        v = solver(K, asked[-1][1], v0, tol, rtol)
        w, _ = feasible(np.asarray(v, dtype=float))
        return w, objective(K, asked[-1][1], w), {"iterations": 0, "gap": 0.0, "converged": True}

    kernel_mean.simplex_qp = plugged
    try:
        start = time.perf_counter()
        result = kernel_mean.km(data["component"], data["mixture"], rule=rule)
        elapsed = time.perf_counter() - start
    finally:
        kernel_mean.simplex_qp = OURS
    return result.beta, elapsed, asked, result.details["mmd"]


def time_solve(solver, instance, repeats: int, budget: float):
    K, u, v0, tol, rtol = instance
    times, v = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        v = solver(K, u, v0, tol, rtol)
        times.append(time.perf_counter() - start)
        if sum(times) > budget:
            break
    return np.asarray(v, dtype=float), float(np.median(times))


# ----------------------------------------------------------------------------- the run

def run(args: argparse.Namespace) -> dict:
    qp_rows, km_rows = [], []
    for data in datasets(args):
        case = data["case"]
        # the QPs KM asks for, with ours as KM calls it; one copy of each u (KM1 and KM2 share many)
        instances, seen, mmd = [], set(), None
        for rule_name, rule in RULES.items():
            beta, elapsed, asked, mmd = run_km(data, rule, _ours)
            for instance in asked:
                key = instance[1].tobytes()
                if key not in seen:
                    seen.add(key)
                    instances.append(instance)
        limit = args.large_qps if case == "large2d" else None
        for index, instance in enumerate(instances):
            K, u = instance[0], instance[1]
            results = {}
            for name in args.solvers:
                if limit is not None and (name not in args.large_solvers
                                          or (index >= limit and name not in args.large_km_solvers)):
                    continue
                try:
                    v, seconds = time_solve(SOLVERS[name], instance, args.repeats, args.budget)
                    w, violation = feasible(v)
                    results[name] = {"f": objective(K, u, w), "violation": violation, "seconds": seconds}
                except Exception as error:  # a failed solve is a result too
                    results[name] = {"error": f"{type(error).__name__}: {error}"}
            best = min(r["f"] for r in results.values() if "f" in r)
            for name, r in results.items():
                row = {"case": case, "dataset": data["name"], "qp": index, "n_vars": int(u.size), "solver": name,
                       "mmd": mmd, "best_f": best, **r}
                if "f" in r:
                    row["f_gap"] = r["f"] - best
                    row["d_error"] = (math.sqrt(r["f"]) - math.sqrt(best)) / max(math.sqrt(r["f"]), mmd)
                qp_rows.append(row)
        for name in args.solvers:
            if case == "large2d" and name not in args.large_km_solvers:
                continue
            for rule_name, rule in RULES.items():
                try:
                    beta, elapsed, asked, _ = run_km(data, rule, SOLVERS[name])
                    km_rows.append({"case": case, "dataset": data["name"], "solver": name, "estimator": rule_name,
                                    "truth": data["truth"], "beta": beta, "seconds": elapsed, "qps": len(asked)})
                except Exception as error:
                    km_rows.append({"case": case, "dataset": data["name"], "solver": name, "estimator": rule_name,
                                    "truth": data["truth"], "error": f"{type(error).__name__}: {error}"})
        print(f"  {case} {data['name']}: {len(instances)} QPs of {instances[0][1].size} variables", flush=True)
    return {"qp_rows": qp_rows, "km_rows": km_rows}


def summarise(rows: dict, args: argparse.Namespace) -> list[dict]:
    out = []
    cases = [c for c in ("1d", "demo2d", "large2d") if any(r["case"] == c for r in rows["qp_rows"])]
    for case in cases:
        ours_beta = {(r["dataset"], r["estimator"]): r["beta"] for r in rows["km_rows"]
                     if r["case"] == case and r["solver"] == "ours"}
        for name in args.solvers:
            qp = [r for r in rows["qp_rows"] if r["case"] == case and r["solver"] == name]
            ok = [r for r in qp if "f" in r]
            if not qp:
                continue
            summary = {"case": case, "solver": name, "n_vars_max": max(r["n_vars"] for r in qp), "qps": len(qp),
                       "failed": len(qp) - len(ok)}
            if ok:
                summary.update(
                    median_seconds_per_solve=float(np.median([r["seconds"] for r in ok])),
                    total_seconds=float(np.sum([r["seconds"] for r in ok])),
                    max_violation=max(r["violation"] for r in ok), max_f_gap=max(r["f_gap"] for r in ok),
                    median_f_gap=float(np.median([r["f_gap"] for r in ok])),
                    max_d_error=max(r["d_error"] for r in ok),
                    d_errors_above_1e5=int(sum(r["d_error"] > 1e-5 for r in ok)))
            for estimator in RULES:
                km = [r for r in rows["km_rows"] if r["case"] == case and r["solver"] == name
                      and r["estimator"] == estimator]
                good = [r for r in km if "beta" in r]
                if not km:
                    continue
                summary[estimator] = {
                    "estimates": len(km), "failed": len(km) - len(good),
                    "max_abs_diff_vs_ours": max((abs(r["beta"] - ours_beta[(r["dataset"], estimator)]) for r in good),
                                                default=None),
                    "differ_from_ours": int(sum(r["beta"] != ours_beta[(r["dataset"], estimator)] for r in good)),
                    "mae_vs_truth": float(np.mean([abs(r["beta"] - r["truth"]) for r in good])) if good else None,
                    "median_seconds_per_estimate": float(np.median([r["seconds"] for r in good])) if good else None,
                }
            out.append(summary)
    return out


def print_table(summary: list[dict]) -> None:
    def number(value, spec):
        return "—" if value is None else format(value, spec)

    def diff(km):
        cell = number(km.get("max_abs_diff_vs_ours"), ".4f")
        return f"{cell}{'' if not km.get('failed') else ' (%d failed)' % km['failed']}"

    print(f"\n{'case':<8} {'solver':<11} {'vars':>5} {'QPs':>5} {'fail':>4} {'s/solve':>9} {'max viol':>8} "
          f"{'max f gap':>9} {'max d err':>9} {'KM1 |Δκ̂|':>9} {'KM2 |Δκ̂|':>9} {'s/KM1':>7} {'s/KM2':>7}")
    for s in summary:
        km1, km2 = s.get("km1", {}), s.get("km2", {})
        print(f"{s['case']:<8} {s['solver']:<11} {s['n_vars_max']:>5} {s['qps']:>5} {s['failed']:>4} "
              f"{number(s.get('median_seconds_per_solve'), '9.5f')} {number(s.get('max_violation'), '8.1e')} "
              f"{number(s.get('max_f_gap'), '9.1e')} {number(s.get('max_d_error'), '9.1e')} "
              f"{diff(km1):>9} {diff(km2):>9} "
              f"{number(km1.get('median_seconds_per_estimate'), '7.3f')} "
              f"{number(km2.get('median_seconds_per_estimate'), '7.3f')}")


def _short(value):
    return float(f"{value:.4g}") if isinstance(value, float) else value


def grouped_qps(qp_rows: list[dict]) -> list[dict]:
    """One record per QP, each solver's [f − best f, violation, seconds] (4 significant digits) or its error."""
    out, index = [], {}
    for row in qp_rows:
        key = (row["case"], row["dataset"], row["qp"])
        if key not in index:
            index[key] = len(out)
            out.append({"case": row["case"], "dataset": row["dataset"], "qp": row["qp"], "n_vars": row["n_vars"],
                        "mmd": row["mmd"], "best_f": row["best_f"], "solvers": {}})
        cell = row.get("error") or [_short(row["f_gap"]), _short(row["violation"]), _short(row["seconds"])]
        out[index[key]]["solvers"][row["solver"]] = cell
    return out


def write_report(report: dict, path: Path) -> None:
    """JSON with the per-QP and per-estimate rows one to a line (the file stays small enough to keep)."""
    parts = []
    for key, value in report.items():
        if key in ("qps", "km_rows"):
            body = "[\n" + ",\n".join("  " + json.dumps(row, ensure_ascii=False, separators=(",", ":"))
                                      for row in value) + "\n ]"
        else:
            body = json.dumps(value, indent=1, ensure_ascii=False).replace("\n", "\n ")
        parts.append(f" {json.dumps(key)}: {body}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("{\n" + ",\n".join(parts) + "\n}\n")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solvers", nargs="+", default=["ours", "ours-cold", "ours-tight", "clarabel", "daqp",
                                                         "daqp-warm", "quadprog"], choices=list(SOLVERS))
    parser.add_argument("--mus", type=float, nargs="+", default=[1.0, 2.0])
    parser.add_argument("--betas", type=float, nargs="+", default=[0.1, 0.5, 0.9])
    parser.add_argument("--sizes", type=int, nargs="+", default=[500, 2500], help="1-D: points a side")
    parser.add_argument("--seeds", type=int, default=1, help="seeds per 1-D (μ, β, n)")
    parser.add_argument("--demo-seeds", type=int, default=1, help="seeds of the 2-D demo, 400 a side (0: skip)")
    parser.add_argument("--large-seeds", type=int, default=0, help="seeds of the 2-D demo at 2,000 a side")
    parser.add_argument("--large-qps", type=int, default=2, help="large2d: QPs per run given to every solver")
    parser.add_argument("--large-solvers", nargs="+", default=["ours", "ours-cold", "ours-tight", "clarabel", "daqp"],
                        choices=list(SOLVERS), help="large2d: the solvers run at all")
    parser.add_argument("--large-km-solvers", nargs="+", default=["ours", "ours-cold", "ours-tight"],
                        choices=list(SOLVERS), help="large2d: solvers that get every QP and re-run KM")
    parser.add_argument("--repeats", type=int, default=3, help="solves per QP for the timing (median)")
    parser.add_argument("--budget", type=float, default=1.0, help="stop repeating a QP's solves after this many s")
    parser.add_argument("--out", type=Path, default=RESULTS / "km_qp.json")
    args = parser.parse_args()
    if "ours" not in args.solvers:
        parser.error("--solvers must include ours (the KM estimates are compared with it)")

    start = time.perf_counter()
    warm_c, warm_m = gaussian_scores(1.0, 0.5, 200, np.random.default_rng(0))
    for name in args.solvers:  # first calls pay for imports: keep them out of the timings
        run_km({"component": warm_c, "mixture": warm_m}, "gradient", SOLVERS[name])
    rows = run(args)
    summary = summarise(rows, args)
    print_table(summary)
    versions = {"numpy": np.__version__}
    for name in args.solvers:
        if name in PACKAGES:
            versions[PACKAGES[name]] = importlib.metadata.version(PACKAGES[name])
    if "clarabel" in args.solvers or "osqp" in args.solvers:
        versions["scipy"] = importlib.metadata.version("scipy")
    report = {
        "benchmark": "km_qp",
        "command": "python benchmarks/km_qp.py " + " ".join(
            f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
            for k, v in vars(args).items() if k != "out"),
        "setup": {
            "qp": "min (u-v)^T K (u-v) over {v >= 0, sum v = 1}, the instances km() builds (both rules)",
            "f_gap": "f at the solver's point clipped at 0 and rescaled to sum 1, minus the best f any solver found",
            "d_error": "(sqrt(f) - sqrt(best f)) / max(sqrt(f), MMD); KM asks for 1e-5 (qp_tol)",
            "km": "km1 / km2 re-run end to end with the solver in place of simplex_qp; |beta - beta_ours|",
            "timing": "median over repeats per QP, then median over QPs; maintained solvers called directly, cold",
        },
        "environment": {"python": platform.python_version(), "machine": platform.machine(), "cpu": cpu_model(),
                        "cpu_count": os.cpu_count(), "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
                        "versions": versions},
        "qp_columns": "qps[i].solvers[name] = [f at its feasible point minus best_f, violation of its raw point, "
                      "seconds], 4 significant digits",
        "summary": summary, "qps": grouped_qps(rows["qp_rows"]), "km_rows": rows["km_rows"],
        "wall_seconds": time.perf_counter() - start,
    }
    write_report(report, args.out)
    print(f"\nwrote {args.out} ({report['wall_seconds']:.0f} s)")


if __name__ == "__main__":
    main()
