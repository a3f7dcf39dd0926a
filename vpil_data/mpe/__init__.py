"""Mixture-proportion estimators (pure functions of two score arrays) and the Γ± classifier.

Every estimator takes ``(component_scores, mixture_scores)`` — samples of P and of
U = β·P + (1−β)·N, a higher score meaning "looks more like P" — and returns an
:class:`MPEResult` with β̂ clipped to [0, 1] (``raw_beta`` and ``clipped`` keep what was
clipped). :data:`ESTIMATORS` maps the names used in configs to them, with defaults:

* ``bbe`` — Best Bin Estimation (Garg et al. 2021), :func:`bbe`;
* ``bbe-reference`` — BBE as the reference COMPILER code computes it (log(1/δ), a
  confidence bound returned: the upper one by default; the reference code's ``over``
  direction reads the lower one, ``reference_bound="lower"``), ``bbe(..., variant="reference")``;
* ``km1`` / ``km2`` — Ramaswamy et al.'s kernel-mean estimator with the gradient rule (b)
  and the 1/√n rule (a), the names of the authors' demo, :func:`km1`, :func:`km2`;
* ``en`` — Elkan–Noto, :func:`elkan_noto` (scores in [0, 1]).

The paper's Algorithm 1, which estimates α with the classifier (:mod:`vpil_data.mpe.classifier`)
and these estimators, is :mod:`vpil_data.mpe.algorithm1` (not imported here: it needs torch).
"""

from functools import partial
from typing import Callable

from vpil_data.mpe.estimators import MPEResult, bbe, elkan_noto
from vpil_data.mpe.kernel_mean import km, km1, km2, simplex_qp

ESTIMATORS: dict[str, Callable[..., MPEResult]] = {
    "bbe": bbe,
    "bbe-reference": partial(bbe, variant="reference"),
    "km1": km1,
    "km2": km2,
    "en": elkan_noto,
}

__all__ = ["ESTIMATORS", "MPEResult", "bbe", "elkan_noto", "km", "km1", "km2", "simplex_qp"]
