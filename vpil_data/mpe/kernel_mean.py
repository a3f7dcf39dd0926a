"""The kernel mean embedding estimator of Ramaswamy, Scott and Tewari (ICML 2016), "KM".

Mixture F (n points), component H (m points), F = κ·H + (1−κ)·G; κ is what the rest of
:mod:`vpil_data.mpe` calls β. With μ̂_F, μ̂_H the empirical kernel mean embeddings,

    d̂(λ) = min over the convex hull of the points' features of ‖λ·μ̂_F + (1−λ)·μ̂_H − w‖,

which is 0 (in the population) up to λ* = 1/(1−κ) and grows after it; κ̂ = (λ̂−1)/λ̂ where
λ̂ is where the slope of d̂ first exceeds a threshold, found by bisection. Each d̂(λ) is
the quadratic programme ``min (u−v)ᵀK(u−v) over the simplex``, solved here by
:func:`simplex_qp` (numpy only).

Speed: an estimate costs an (N×N) kernel (five, to pick the width) and 17 QPs — d̂(1) is
free (u = w_F is feasible), one for the initial slope, two per bisection step and eight
steps on [1, 8] at ε = 0.04 (34 for both rules). So N is kept small the way the
literature does it. One-dimensional scores are binned, as the reference COMPILER code
does, into ``n_bins`` (100) equal-width bins, each bin one point (here the mean of the
scores in it) weighted by the two samples' bin frequencies: every QP then has at
most 100 variables whatever n is (about 0.02–0.04 s an estimate), and on 1-D Gaussians
the binned and unbinned estimates agree. Points of several dimensions cannot be binned
that way, so each sample is randomly subsampled to ``subsample`` (2000) points, the
published practice (``seed`` picks them; smaller samples are used whole; 2000 a side in
2-D takes a few seconds). The QP solver is an active-set method (:func:`simplex_qp`):
past the kink the solutions have a handful of support points, where projected-gradient
methods (FISTA) need thousands of iterations to get d̂ accurate enough for its slope.
It was measured against maintained QP solvers (clarabel, DAQP, quadprog; OSQP and scipy's
SLSQP on 1-D) on the QPs KM itself builds (``benchmarks/km_qp.py``, "KM's simplex QP" in
docs/benchmarks.md): its d̂ stayed within KM's 1e-5 of the best any of them found, KM1 and
KM2 came out the same with clarabel, DAQP and quadprog on every data set, it was level
with DAQP given the same warm start at ≤ 100 variables (binned 1-D scores), and at 800 and
4,000 variables (2-D points) the fastest of them took 65 times its time per QP or more;
so it stays.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vpil_data.errors import InputError
from vpil_data.mpe.estimators import MPEResult, check_scores, make_result

RULES = ("gradient", "sample_size")
"""Threshold rules: ``"gradient"`` is rule (b), the authors' demo's KM1; ``"sample_size"``
is rule (a), their KM2."""


# ----------------------------------------------------------------------------- the QP

def project_simplex(y: np.ndarray) -> np.ndarray:
    """The Euclidean projection of ``y`` onto the probability simplex {v ≥ 0, Σv = 1}.

    The sort-based algorithm of Held, Wolfe and Crowder (1974) / Duchi et al. (2008),
    O(n log n).
    """
    s = np.sort(y)[::-1]
    cumulative = np.cumsum(s) - 1.0
    index = np.arange(1, y.size + 1)
    rho = np.nonzero(s - cumulative / index > 0)[0][-1]
    return np.maximum(y - cumulative[rho] / (rho + 1), 0.0)


def _face_minimiser(K: np.ndarray, c: np.ndarray, support: np.ndarray, ridge: float) -> np.ndarray:
    """argmin of vᵀKv − 2cᵀv over {v supported on ``support``, Σv = 1}, signs free (KKT system)."""
    size = support.size
    kkt = np.empty((size + 1, size + 1))
    kkt[:size, :size] = K[np.ix_(support, support)]
    kkt[np.arange(size), np.arange(size)] += ridge
    kkt[:size, size] = kkt[size, :size] = 1.0
    kkt[size, size] = 0.0
    rhs = np.append(c[support], 1.0)
    try:
        return np.linalg.solve(kkt, rhs)[:size]
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(kkt, rhs, rcond=None)[0][:size]


def _pairwise_step(K: np.ndarray, c: np.ndarray, v: np.ndarray, support: np.ndarray, to: int) -> int:
    """Move mass from the support's highest-gradient index to ``to``, exact line search, in place."""
    grad = 2.0 * (K[:, support] @ v[support] - c)
    held = support[v[support] > 0.0]
    worst = int(held[np.argmax(grad[held])])
    slope = float(grad[to] - grad[worst])
    if worst == to or slope >= 0.0:
        return 0
    curvature = float(K[to, to] + K[worst, worst] - 2.0 * K[to, worst])
    step = float(v[worst]) if curvature <= 0.0 else min(float(v[worst]), -slope / (2.0 * curvature))
    v[to] += step
    v[worst] -= step
    return 1


def simplex_qp(K: np.ndarray, u: np.ndarray, *, v0: np.ndarray | None = None, tol: float = 1e-12,
               rtol: float = 0.0, max_iter: int = 5000) -> tuple[np.ndarray, float, dict[str, Any]]:
    """Minimise f(v) = (u − v)ᵀ K (u − v) over the probability simplex {v ≥ 0, Σv = 1}.

    A primal active-set method: Lawson and Hanson's NNLS (1974) with the constraint Σv = 1,
    which is also Wolfe's nearest-point algorithm (1976) written with the kernel. It keeps
    a support S on which v is the minimiser of f over {Σv = 1} (the KKT system of S, with a
    ridge of 1e-12·max Kᵢᵢ against the near-singular blocks of Gaussian kernels); when that
    minimiser leaves the simplex it moves towards it up to the first bound and drops that
    index. While S is not optimal it adds the index with the most negative gradient. Where
    rounding defeats that (a just-added index would leave at once, or the gradient is
    uneven inside S), a pairwise Frank–Wolfe step with exact line search is taken instead
    (mass from the support's highest-gradient index to the lowest), so f never increases
    and the loop cannot cycle.

    It stops on a *certified* accuracy: for feasible v the Frank–Wolfe gap
    ∇f(v)ᵀv − min_i ∇f(v)_i is an upper bound on f(v) − f*; the loop ends once it is
    ≤ ``tol``, ≤ ``rtol``·f(v) or ≤ 1e-11·max Kᵢᵢ (what the ridge lets one reach), or
    when rounding stops f from decreasing (then ``converged`` tells whether the gap made
    it). Kernel-mean QPs have few support points past the kink and at most about rank(K)
    before it, so an iteration costs O(N·|S| + |S|³) and a solve
    takes tens of iterations (fewer with a warm start).

    Args:
        K: symmetric positive semi-definite matrix, shape ``(N, N)``.
        u: the target weights, shape ``(N,)`` (any signs).
        v0: a starting point (warm start), clipped at 0 and rescaled to sum 1; default the
            best vertex.
        tol: absolute bound on f(v) − f* at which to stop.
        rtol: relative bound (to f(v)) at which to stop.
        max_iter: cap on iterations; ``info["converged"]`` says whether a bound was reached.

    Returns:
        ``(v, f(v), info)``; ``info`` holds iterations, the final gap, converged and the
        number of pairwise steps.
    """
    u = np.asarray(u, dtype=np.float64)
    c = K @ u
    uKu = float(u @ c)
    diag = np.diag(K)
    ridge = 1e-12 * max(float(diag.max()), 1e-300)
    if v0 is None:
        v = np.zeros(u.size)
        v[int(np.argmin(diag - 2.0 * c))] = 1.0
    else:  # clip and rescale: a projection would spread rounding error over every zero
        v = np.maximum(np.asarray(v0, dtype=np.float64), 0.0)
        v = v / v.sum() if v.sum() > 0.0 else np.full(u.size, 1.0 / u.size)
    support = np.flatnonzero(v > 0.0)
    floor = 10.0 * ridge  # the gap the ridge lets one reach
    added, previous = -1, math.inf
    gap, pairwise, iteration = math.inf, 0, 0
    for iteration in range(1, max_iter + 1):
        z = _face_minimiser(K, c, support, ridge)
        if z.min() <= 0.0:  # the face's minimiser leaves the simplex: go towards it up to a bound
            current = v[support]
            negative = np.flatnonzero(z <= 0.0)
            ratios = current[negative] / (current[negative] - z[negative])
            first = int(np.argmin(ratios))
            if support[negative[first]] == added and ratios[first] == 0.0:
                pairwise += _pairwise_step(K, c, v, support, added)  # would leave at once
            else:
                v[support] = current + ratios[first] * (z - current)
                v[support[negative[first]]] = 0.0
            np.maximum(v, 0.0, out=v)
            v /= v.sum()
            support, added = np.flatnonzero(v > 0.0), -1
            continue
        v[support] = z
        added = -1
        grad = 2.0 * (K[:, support] @ v[support] - c)
        j = int(np.argmin(grad))
        gap = float(grad[support] @ v[support] - grad[j])
        value = float(v[support] @ (K[np.ix_(support, support)] @ v[support]) - 2.0 * (c[support] @ v[support])
                      + uKu)
        if gap <= max(tol, rtol * value, floor) or value >= previous:
            break  # accurate enough, or rounding stops f from decreasing
        previous = value
        if v[j] > 0.0:  # rounding left the face's gradient uneven: pairwise step inside it
            pairwise += _pairwise_step(K, c, v, support, j)
            v /= v.sum()
            support = np.flatnonzero(v > 0.0)
        else:
            support, added = np.append(support, j), j
    r = u - v
    value = max(float(r @ K @ r), 0.0)
    converged = gap <= max(tol, rtol * value, floor)
    return v, value, {"iterations": iteration, "gap": gap, "converged": converged, "pairwise_steps": pairwise}


# ----------------------------------------------------------------------------- the estimator

def _bin_scores(mixture: np.ndarray, component: np.ndarray, n_bins: int):
    """1-D scores to (points, mixture weights, component weights, pooled counts) over non-empty bins."""
    pooled = np.concatenate([mixture, component])
    low, high = float(pooled.min()), float(pooled.max())
    edges = np.linspace(low, high, n_bins + 1) if high > low else np.array([low, low + 1.0])
    index_f = np.clip(np.searchsorted(edges, mixture, side="right") - 1, 0, edges.size - 2)
    index_h = np.clip(np.searchsorted(edges, component, side="right") - 1, 0, edges.size - 2)
    bins = edges.size - 1
    count_f = np.bincount(index_f, minlength=bins).astype(float)
    count_h = np.bincount(index_h, minlength=bins).astype(float)
    total = np.bincount(index_f, weights=mixture, minlength=bins) + np.bincount(index_h, weights=component,
                                                                                 minlength=bins)
    pooled_count = count_f + count_h
    occupied = pooled_count > 0
    points = (total[occupied] / pooled_count[occupied])[:, None]
    return points, count_f[occupied] / mixture.size, count_h[occupied] / component.size, pooled_count[occupied]


def _weighted_median(values: np.ndarray, weights: np.ndarray) -> float:
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    return float(values[order][np.searchsorted(cumulative, 0.5 * cumulative[-1])])


def _median_distance(sq_dist: np.ndarray, counts: np.ndarray | None) -> float:
    """Median distance between pairs of the pooled points (of the raw points a bin stands for)."""
    size = sq_dist.shape[0]
    if counts is None:  # row by row: no (N²/2)-long index arrays
        pairs = np.concatenate([sq_dist[i, i + 1:] for i in range(size - 1)])
        return float(np.sqrt(np.median(pairs)))
    upper = np.triu_indices(size, k=1)
    values = np.concatenate([np.sqrt(sq_dist[upper]), np.zeros(size)])
    weights = np.concatenate([counts[upper[0]] * counts[upper[1]], counts * (counts - 1) / 2.0])  # same bin: ~0
    return _weighted_median(values, weights)


def km(component_scores: Any, mixture_scores: Any, *, rule: str = "gradient", n_bins: int | None = 100,
       subsample: int | None = 2000, lambda_max: float = 8.0, epsilon: float = 0.04, seed: int = 0,
       qp_tol: float = 1e-5) -> MPEResult:
    """Ramaswamy et al.'s kernel mean embedding estimator of κ = β, the weight of the component.

    Gaussian kernel exp(−‖x−y‖²/(2σ²)) on the pooled points, σ taken from
    ``logspace(−1, 1, 5)`` × the median pairwise distance as the one maximising the MMD
    ‖μ̂_F − μ̂_H‖. λ̂ is found by bisection on ``[1, lambda_max]`` down to width ``epsilon``:
    at the midpoint λ the slope (d̂(λ+ε/2) − d̂(λ))/(ε/2) is compared with a threshold,
    ``hi`` moving left when it is above, and λ̂ = the final interval's midpoint
    (lo + hi)/2, as Ramaswamy et al.'s code and the reference COMPILER code (``mpe`` in
    its PU/KM.py) return it. κ̂ = (λ̂−1)/λ̂, so κ̂ < 1 − 1/lambda_max (0.875 by default).

    Threshold rules (``rule``):

    * ``"gradient"`` — rule (b): threshold 0.8·∇d̂(1) + 0.2·MMD, with ∇d̂(1) the slope from
      λ = 1 to 1.05. The authors' demo calls this estimate **KM1** (:func:`km1`); it is the
      rule the reference COMPILER code uses.
    * ``"sample_size"`` — rule (a): threshold 1/√min(n, m), falling back to rule (b) when
      that is above 0.9·MMD (``details["fallback"]``). The authors' demo calls this
      **KM2** (:func:`km2`). (Other code swaps the two names; go by ``rule``.)

    On the authors' demo (κ = 0.4, 2-D Gaussians, 400 points a side) rule (b) lands near
    0.40 and rule (a) a little lower, near 0.37.

    Speed (see the module docstring): 1-D scores are binned into ``n_bins`` weighted
    points (``n_bins=None`` turns that off); points of shape ``(n, d)``, and unbinned 1-D
    scores, are subsampled to at most ``subsample`` per side (``None``: all).

    Args:
        component_scores: the component H, shape ``(m,)`` or ``(m, d)``.
        mixture_scores: the mixture F, shape ``(n,)`` or ``(n, d)``, same d.
        rule: ``"gradient"`` or ``"sample_size"``, as above.
        n_bins: bins for 1-D scores (≥ 2) or None.
        subsample: points kept per side (≥ 2) or None.
        lambda_max: upper end of the λ search (> 1 + epsilon); raise it to reach κ̂ near 1.
        epsilon: bisection width and twice the slope step.
        seed: seeds the subsample.
        qp_tol: accuracy of each QP: the duality gap is brought below
            max(qp_tol·d̂², (qp_tol·MMD)²), which bounds the error of d̂ by
            qp_tol·max(d̂, MMD) (d̂ − d* ≤ gap/d̂ and ≤ √gap).

    Returns:
        The estimate; ``details`` holds λ̂ and the final bisection interval, the kernel
        width, the MMD, the threshold, the slopes tried, whether the search never moved
        ``hi`` off ``lambda_max`` (no kink found), QP counts, and the sizes used. When the
        two samples have the same embedding (MMD = 0) it returns κ̂ = 1 (``identical``).

    Raises:
        InputError: bad points or settings.
    """
    component = check_scores(component_scores, "component_scores", allow_2d=True)
    mixture = check_scores(mixture_scores, "mixture_scores", allow_2d=True)
    if component.ndim != mixture.ndim or (component.ndim == 2 and component.shape[1] != mixture.shape[1]):
        raise InputError(f"component and mixture points differ in dimension: {component.shape} vs {mixture.shape}")
    if rule not in RULES:
        raise InputError(f"unknown KM rule {rule!r} (choose one of {', '.join(RULES)})")
    if n_bins is not None and (int(n_bins) != n_bins or n_bins < 2):
        raise InputError(f"n_bins must be an integer >= 2 or None, got {n_bins}")
    if subsample is not None and (int(subsample) != subsample or subsample < 2):
        raise InputError(f"subsample must be an integer >= 2 or None, got {subsample}")
    if not epsilon > 0.0:
        raise InputError(f"epsilon must be > 0, got {epsilon}")
    if not lambda_max > 1.0 + epsilon:
        raise InputError(f"lambda_max must exceed 1 + epsilon, got {lambda_max}")

    one_d = component.ndim == 1
    binned = one_d and n_bins is not None
    if not binned and subsample is not None:
        rng = np.random.default_rng(seed)
        if mixture.shape[0] > subsample:
            mixture = mixture[rng.choice(mixture.shape[0], subsample, replace=False)]
        if component.shape[0] > subsample:
            component = component[rng.choice(component.shape[0], subsample, replace=False)]
    n, m = mixture.shape[0], component.shape[0]
    if binned:
        points, w_f, w_h, counts = _bin_scores(mixture, component, int(n_bins))
    else:
        points = np.concatenate([mixture, component]).reshape(n + m, -1)
        w_f = np.concatenate([np.full(n, 1.0 / n), np.zeros(m)])
        w_h = np.concatenate([np.zeros(n), np.full(m, 1.0 / m)])
        counts = None

    square = np.sum(points * points, axis=1)
    sq_dist = np.maximum(square[:, None] + square[None, :] - 2.0 * points @ points.T, 0.0)
    median = _median_distance(sq_dist, counts)
    if median == 0.0:
        median = max(math.sqrt(float(sq_dist.max())), 1.0)
    diff = w_f - w_h
    best = None
    for width in np.logspace(-1, 1, 5) * median:
        kernel = np.exp(-sq_dist / (2.0 * width * width))
        mmd2 = float(diff @ kernel @ diff)
        if best is None or mmd2 > best[2]:
            best = (float(width), kernel, mmd2)
    width, K, mmd2 = best
    mmd = math.sqrt(max(mmd2, 0.0))
    details: dict[str, Any] = {
        "estimator": "km", "rule": rule, "name": "km1" if rule == "gradient" else "km2",
        "n_mixture": int(n), "n_component": int(m), "n_points": int(points.shape[0]), "binned": binned,
        "kernel_width": width, "median_distance": median, "mmd": mmd, "lambda_max": float(lambda_max),
        "epsilon": float(epsilon),
    }
    if mmd <= 1e-12:  # the samples look identical: the component can be all of the mixture
        details.update(lambda_hat=None, lambda_interval=None, threshold=None, fallback=False, hit_lambda_max=False, search=[],
                       identical=True)
        return make_result(1.0, details)

    solved: dict[float, tuple[float, np.ndarray]] = {1.0: (0.0, w_f.copy())}  # u(1) = w_f is feasible
    qp_stats = {"qps": 0, "iterations": 0, "unconverged": 0}

    def distance(lam: float) -> float:
        if lam not in solved:
            nearest = min(solved, key=lambda known: abs(known - lam))
            warm = solved[nearest][1] if abs(nearest - lam) <= epsilon else None
            v, value, info = simplex_qp(K, lam * w_f + (1.0 - lam) * w_h, v0=warm, tol=(qp_tol * mmd) ** 2,
                                        rtol=qp_tol)
            solved[lam] = (math.sqrt(value), v)
            qp_stats["qps"] += 1
            qp_stats["iterations"] += info["iterations"]
            qp_stats["unconverged"] += not info["converged"]
        return solved[lam][0]

    start_slope = (distance(1.05) - distance(1.0)) / 0.05
    gradient_threshold = 0.8 * start_slope + 0.2 * mmd
    fallback = False
    if rule == "gradient":
        threshold = gradient_threshold
    else:
        threshold = 1.0 / math.sqrt(min(n, m))
        if threshold / mmd > 0.9:
            threshold, fallback = gradient_threshold, True

    lo, hi = 1.0, float(lambda_max)
    search = []
    while hi - lo > epsilon:
        mid = 0.5 * (lo + hi)
        slope = (distance(mid + epsilon / 2.0) - distance(mid)) / (epsilon / 2.0)
        search.append([mid, slope])
        if slope > threshold:
            hi = mid
        else:
            lo = mid
    lambda_hat = (lo + hi) / 2.0  # the bisection's midpoint, as both published codes return it
    details.update(lambda_hat=lambda_hat, lambda_interval=[lo, hi], threshold=threshold, nu=threshold / mmd,
                   start_slope=start_slope, fallback=fallback, hit_lambda_max=hi == float(lambda_max), search=search,
                   **qp_stats)
    return make_result((lambda_hat - 1.0) / lambda_hat, details)


def km1(component_scores: Any, mixture_scores: Any, **kwargs: Any) -> MPEResult:
    """KM1 of the authors' demo: :func:`km` with ``rule="gradient"`` (rule b)."""
    return km(component_scores, mixture_scores, rule="gradient", **kwargs)


def km2(component_scores: Any, mixture_scores: Any, **kwargs: Any) -> MPEResult:
    """KM2 of the authors' demo: :func:`km` with ``rule="sample_size"`` (rule a, falling back to b)."""
    return km(component_scores, mixture_scores, rule="sample_size", **kwargs)

