"""Mixture-proportion estimation on one-dimensional scores: the result type, input checks,
Best Bin Estimation (BBE) and Elkan–Noto (EN).

The problem (the paper's eq. 4): samples of a *component* P and of a *mixture*
U = β·P + (1−β)·N are given, none of N; estimate β, the weight of P inside U. In
COMPILER-E (eq. 5–7) U = Γ+ and P = Γ− with β = (1−α)/(1+α).

Every estimator here is a pure function of two score arrays, where a higher score means
"looks more like P", and returns an :class:`MPEResult`. The kernel-mean estimator lives in
:mod:`vpil_data.mpe.kernel_mean`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vpil_data.errors import InputError

MIN_SAMPLES = 2
"""The fewest points either sample may have."""


@dataclass(frozen=True)
class MPEResult:
    """An estimate of the mixture proportion β.

    Attributes:
        beta: the estimate, clipped to ``[0, 1]``.
        raw_beta: the estimate before clipping.
        clipped: whether ``raw_beta`` lay outside ``[0, 1]`` (then ``beta`` is the nearer end).
        details: estimator-specific diagnostics (thresholds, bounds, the λ search, sizes),
            plain floats, ints, strings, bools and lists only, so ``json.dumps`` takes it.
    """

    beta: float
    raw_beta: float
    clipped: bool
    details: dict[str, Any] = field(default_factory=dict)


def make_result(raw_beta: float, details: dict[str, Any]) -> MPEResult:
    """Clip ``raw_beta`` to ``[0, 1]`` and flag it when that changed it."""
    raw = float(raw_beta)
    beta = min(max(raw, 0.0), 1.0)
    return MPEResult(beta=beta, raw_beta=raw, clipped=beta != raw, details=details)


def check_scores(scores: Any, name: str, *, allow_2d: bool = False) -> np.ndarray:
    """``scores`` as a float64 array of finite values with at least :data:`MIN_SAMPLES` rows.

    Args:
        scores: array-like of shape ``(n,)`` (or ``(n, d)`` when ``allow_2d``).
        name: how the message names it (``"component_scores"``).
        allow_2d: accept points of several dimensions.

    Raises:
        InputError: not numeric, wrong shape, too few points, or a NaN / infinity.
    """
    try:
        array = np.asarray(scores, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be numeric") from None
    if allow_2d and array.ndim == 2:
        if array.shape[1] == 0:
            raise InputError(f"{name} has points of dimension 0")
    elif array.ndim != 1:
        shape = "(n,) or (n, d)" if allow_2d else "(n,)"
        raise InputError(f"{name} must have shape {shape}, got {array.shape}")
    if array.shape[0] < MIN_SAMPLES:
        raise InputError(f"{name} needs at least {MIN_SAMPLES} points, got {array.shape[0]}")
    if not np.all(np.isfinite(array)):
        raise InputError(f"{name} contains NaN or infinite values")
    return array


def _count_at_least(sorted_values: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """How many of ``sorted_values`` (ascending) are ``>=`` each threshold."""
    return sorted_values.size - np.searchsorted(sorted_values, thresholds, side="left")


def bbe(component_scores: Any, mixture_scores: Any, *, delta: float = 0.1, gamma: float = 0.01,
        variant: str = "garg", reference_bound: str = "upper") -> MPEResult:
    """Best Bin Estimation (Garg, Wu, Smola, Balakrishnan, Lipton, NeurIPS 2021).

    On held-out scores, with q̂_p(c) and q̂_u(c) the fractions of P and U scores ``>= c``,
    the threshold is::

        ĉ = argmin_c  q̂_u(c)/q̂_p(c) + (1+γ)/q̂_p(c) · (√(log(4/δ)/(2 n_u)) + √(log(4/δ)/(2 n_p)))

    over every distinct U score c with q̂_p(c) > 0, and β̂ = q̂_u(ĉ)/q̂_p(ĉ). In the population
    q_u/q_p ≥ β, with equality where the top bin holds only P ("top-bin property"), so the
    bias is upward and vanishes at rate 1/√n. Sorting and ``searchsorted`` make it
    O(n log n). Only the ranks of the scores matter: any increasing transform of the
    scores gives the same estimate.

    Args:
        component_scores: scores of the P sample, shape ``(n_p,)``.
        mixture_scores: scores of the U sample, shape ``(n_u,)``.
        delta: confidence parameter δ of the bound, in (0, 1).
        gamma: slack γ ≥ 0 of the bound.
        variant: ``"garg"`` — the estimator as the paper states it (above). ``"reference"``
            — what the reference COMPILER code does: log(1/δ) in place of log(4/δ), and it
            returns a *confidence bound* at ĉ as β̂ (``reference_bound``); it also keeps the
            counting quirks of the published BBE code it copies — at a threshold it counts
            one U score fewer than lie ``>= c``, requires more than one U and more than one
            P score above it, and never uses the lowest U score.
        reference_bound: which bound the ``"reference"`` variant returns, both taken at ĉ
            (the argmin of the upper bound): ``"upper"`` — the minimised objective itself,
            above the ratio by the confidence width over q̂_p(ĉ) (the reference code's
            ``under`` direction); ``"lower"`` — the ratio less that much (its ``over``
            direction, which reads the second value of ``BBE_estimator``). Ignored by
            ``"garg"``.

    Returns:
        The estimate; ``details`` holds the threshold, q̂_u, q̂_p, the ratio and both
        bounds at it, the confidence width and the number of candidate thresholds.

    Raises:
        InputError: bad scores or settings, or no usable threshold (too few distinct scores).
    """
    p = np.sort(check_scores(component_scores, "component_scores"))
    u = np.sort(check_scores(mixture_scores, "mixture_scores"))
    if not 0.0 < delta < 1.0:
        raise InputError(f"delta must lie in (0, 1), got {delta}")
    if not gamma >= 0.0:
        raise InputError(f"gamma must be >= 0, got {gamma}")
    if variant not in ("garg", "reference"):
        raise InputError(f"unknown BBE variant {variant!r} (choose 'garg' or 'reference')")
    if reference_bound not in ("upper", "lower"):
        raise InputError(f"unknown BBE reference bound {reference_bound!r} (choose 'upper' or 'lower')")
    n_p, n_u = p.size, u.size

    candidates = np.unique(u)
    count_u = _count_at_least(u, candidates)
    count_p = _count_at_least(p, candidates)
    if variant == "reference":
        count_u = count_u - 1
        keep = (count_u > 1) & (count_p > 1) & (candidates > u[0])
        log_term = math.log(1.0 / delta)
    else:
        keep = count_p > 0
        log_term = math.log(4.0 / delta)
    if not np.any(keep):
        raise InputError("BBE found no usable threshold: too few distinct scores above the P scores")
    candidates, count_u, count_p = candidates[keep], count_u[keep], count_p[keep]

    q_u, q_p = count_u / n_u, count_p / n_p
    width = (1.0 + gamma) * (math.sqrt(log_term / (2 * n_u)) + math.sqrt(log_term / (2 * n_p)))
    ratio = q_u / q_p
    upper = ratio + width / q_p
    best = int(np.argmin(upper))
    lower = ratio[best] - width / q_p[best]
    if variant == "garg":
        raw = ratio[best]
    else:
        raw = upper[best] if reference_bound == "upper" else lower
    details = {
        "estimator": "bbe", "variant": variant, "delta": float(delta), "gamma": float(gamma),
        "threshold": float(candidates[best]), "q_u": float(q_u[best]), "q_p": float(q_p[best]),
        "ratio": float(ratio[best]), "upper_bound": float(upper[best]), "lower_bound": float(lower),
        "confidence_width": float(width),
        "n_candidates": int(candidates.size), "n_component": int(n_p), "n_mixture": int(n_u),
    }
    if variant == "reference":
        details["reference_bound"] = reference_bound
    return make_result(raw, details)


def elkan_noto(component_scores: Any, mixture_scores: Any) -> MPEResult:
    """Elkan–Noto's estimator (KDD 2008): β̂ = mean_U f / mean_P f.

    ``f`` should be a probability-like score in ``[0, 1]``, ideally ``f(x) = Pr(P | x)`` from
    a classifier of P against N. Since mean_U f = β·mean_P f + (1−β)·mean_N f, the estimate
    is β + (1−β)·mean_N f / mean_P f: exact only when f vanishes on N, biased upward
    otherwise. A cheap baseline.

    Args:
        component_scores: scores of the P sample in ``[0, 1]``, shape ``(n_p,)``, not all 0.
        mixture_scores: scores of the U sample in ``[0, 1]``, shape ``(n_u,)``.

    Raises:
        InputError: bad scores, scores outside [0, 1], or all P scores zero.
    """
    p = check_scores(component_scores, "component_scores")
    u = check_scores(mixture_scores, "mixture_scores")
    for name, scores in (("component_scores", p), ("mixture_scores", u)):
        if scores.min() < 0.0 or scores.max() > 1.0:
            raise InputError(f"{name} must lie in [0, 1] for Elkan-Noto (probability-like scores)")
    mean_p, mean_u = float(p.mean()), float(u.mean())
    if mean_p == 0.0:
        raise InputError("component_scores are all 0: Elkan-Noto divides by their mean")
    details = {"estimator": "en", "mean_component": mean_p, "mean_mixture": mean_u,
               "n_component": int(p.size), "n_mixture": int(u.size)}
    return make_result(mean_u / mean_p, details)
