"""Mixture-proportion estimators: BBE, KM (and its simplex QP), Elkan–Noto, input checks."""

import itertools
import json

import numpy as np
import pytest

from vpil_data.errors import InputError
from vpil_data.mpe import ESTIMATORS, MPEResult, bbe, elkan_noto, km, km1, km2
from vpil_data.mpe.estimators import make_result
from vpil_data.mpe.kernel_mean import project_simplex, simplex_qp


def gaussian_scores(mu: float, beta: float, n: int, seed: int):
    """P ~ N(μ, 1); U = β·P + (1−β)·N with N ~ N(−μ, 1), exactly round(β·n) points from P."""
    rng = np.random.default_rng(seed)
    k = int(round(beta * n))
    return rng.normal(mu, 1, n), np.concatenate([rng.normal(mu, 1, k), rng.normal(-mu, 1, n - k)])


def ramaswamy_demo(seed: int, kappa: float = 0.4, n: int = 400):
    """The authors' demo: mixture (1−κ)·n from N(0, I₂) + κ·n from N([2, 2], I₂);
    component n from N([2, 2], I₂)."""
    rng = np.random.default_rng(seed)
    k = int(round(kappa * n))
    mixture = np.concatenate([rng.normal(0, 1, (n - k, 2)), rng.normal(2, 1, (k, 2))])
    return rng.normal(2, 1, (n, 2)), mixture


# ----------------------------------------------------------------------------- BBE

@pytest.mark.parametrize("mu, beta, tolerance", [(2, 0.5, 0.03), (2, 0.1, 0.02), (2, 0.9, 0.05), (1, 0.5, 0.08)])
def test_bbe_recovers_known_beta(mu, beta, tolerance):
    errors = []
    for seed in range(5):
        result = bbe(*gaussian_scores(mu, beta, 2000, seed))
        assert isinstance(result, MPEResult)
        errors.append(result.raw_beta - beta)
    assert max(abs(e) for e in errors) < tolerance
    assert np.mean(errors) > -tolerance / 2  # the bias is upward (q_u/q_p ≥ β), not downward


def test_bbe_reference_variant_returns_the_bound_asked_for():
    for mu, beta, seed in itertools.product((1, 2), (0.1, 0.5, 0.9), range(3)):
        component, mixture = gaussian_scores(mu, beta, 2000, seed)
        garg, upper = bbe(component, mixture), bbe(component, mixture, variant="reference")
        lower = bbe(component, mixture, variant="reference", reference_bound="lower")
        assert upper.raw_beta > garg.raw_beta > lower.raw_beta
        assert upper.raw_beta == pytest.approx(upper.details["upper_bound"])
        # the reference's DKW_bound: t ± bound, both at the argmin of the upper bound
        ratio, half_width = upper.details["ratio"], upper.details["confidence_width"] / upper.details["q_p"]
        assert upper.raw_beta == pytest.approx(ratio + half_width)
        assert lower.raw_beta == pytest.approx(ratio - half_width)
        assert lower.details["threshold"] == upper.details["threshold"]
        assert lower.details["reference_bound"] == "lower" and upper.details["variant"] == "reference"


def test_bbe_uses_ranks_only_and_every_distinct_mixture_score():
    component, mixture = gaussian_scores(1, 0.3, 500, 7)
    plain = bbe(component, mixture)
    squashed = bbe(1 / (1 + np.exp(-3 * component)), 1 / (1 + np.exp(-3 * mixture)))  # increasing transform
    assert squashed.raw_beta == plain.raw_beta
    assert plain.details["n_candidates"] == np.unique(mixture).size
    json.dumps(plain.details)


def test_bbe_brute_force_on_a_small_case():
    rng = np.random.default_rng(3)
    component, mixture = rng.integers(0, 6, 30).astype(float), rng.integers(0, 6, 40).astype(float)
    width = 1.01 * (np.sqrt(np.log(40) / 80) + np.sqrt(np.log(40) / 60))
    best = min(((mixture >= c).mean() / (component >= c).mean() + width / (component >= c).mean(), c)
               for c in set(mixture) if (component >= c).any())
    result = bbe(component, mixture)
    assert result.details["threshold"] == best[1]
    assert result.details["upper_bound"] == pytest.approx(best[0])


# ----------------------------------------------------------------------------- the QP

def brute_force_simplex_qp(K, u):
    """Exact minimum over the simplex: the best feasible face minimiser over all supports."""
    best = np.inf
    for size in range(1, u.size + 1):
        for support in itertools.combinations(range(u.size), size):
            s = list(support)
            kkt = np.block([[K[np.ix_(s, s)], np.ones((size, 1))], [np.ones((1, size)), np.zeros((1, 1))]])
            z = np.linalg.solve(kkt, np.append((K @ u)[s], 1.0))[:size]
            if z.min() >= -1e-12:
                v = np.zeros(u.size)
                v[s] = z
                best = min(best, float((u - v) @ K @ (u - v)))
    return best


@pytest.mark.parametrize("seed", range(6))
def test_simplex_qp_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = 7
    if seed % 2:  # a Gaussian kernel on random points (ill-conditioned, as in KM)
        x = rng.normal(size=(n, 2))
        K = np.exp(-((x[:, None] - x[None]) ** 2).sum(-1) / 2)
    else:  # a random well-conditioned PD matrix
        a = rng.normal(size=(n, n))
        K = a @ a.T + 0.1 * np.eye(n)
    u = rng.normal(size=n)
    u += (1 - u.sum()) / n  # sums to 1, mixed signs, like λ·w_F + (1−λ)·w_H
    v, value, info = simplex_qp(K, u, tol=1e-13)
    assert info["converged"]
    assert v.min() >= 0 and v.sum() == pytest.approx(1.0)
    expected = brute_force_simplex_qp(K, u)
    assert value == pytest.approx(expected, rel=1e-8, abs=1e-11)
    assert value - expected <= info["gap"] + 1e-12  # the gap certifies the accuracy
    warm, warm_value, _ = simplex_qp(K, u, v0=rng.dirichlet(np.ones(n)), tol=1e-13)
    assert warm_value == pytest.approx(expected, rel=1e-8, abs=1e-11)


def test_simplex_qp_feasible_target_and_kernel_mean_problem():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, 1))
    K = np.exp(-((x - x.T) ** 2) / 2)
    u = rng.dirichlet(np.ones(60))
    _, value, info = simplex_qp(K, u, tol=1e-14)
    assert value < 1e-10 and info["converged"]  # u is itself feasible
    # a kernel-mean problem: the optimum never beats any vertex or random feasible point
    w_f, w_h = np.r_[np.full(30, 1 / 30), np.zeros(30)], np.r_[np.zeros(30), np.full(30, 1 / 30)]
    u = 2.5 * w_f - 1.5 * w_h
    v, value, info = simplex_qp(K, u, tol=1e-13)
    objective = lambda w: (u - w) @ K @ (u - w)  # noqa: E731
    assert all(value <= objective(w) + 1e-12 for w in itertools.chain(np.eye(60), rng.dirichlet(np.ones(60), 200)))
    assert value == pytest.approx(objective(v), abs=1e-12)


def test_project_simplex():
    rng = np.random.default_rng(1)
    for y in rng.normal(size=(20, 9)) * 3:
        p = project_simplex(y)
        assert p.min() >= 0 and p.sum() == pytest.approx(1.0)
        for q in rng.dirichlet(np.ones(9), 20):  # variational inequality of the projection
            assert (y - p) @ (q - p) <= 1e-12
    assert project_simplex(np.array([0.2, 0.3, 0.5])) == pytest.approx([0.2, 0.3, 0.5])


def km_qps(monkeypatch, *args, **kwargs):
    """The QPs ``km`` asks :func:`simplex_qp` for, as (K, u, v0, tol, rtol, what it got), both rules."""
    import vpil_data.mpe.kernel_mean as kernel_mean

    asked = []

    def recording(K, u, **options):
        out = simplex_qp(K, u, **options)
        asked.append((K, np.array(u), options.get("v0"), options["tol"], options["rtol"], out))
        return out

    monkeypatch.setattr(kernel_mean, "simplex_qp", recording)
    for rule in ("gradient", "sample_size"):
        km(*args, rule=rule, **kwargs)
    return asked


def test_simplex_qp_solves_km_instances_exactly(monkeypatch):
    """On the QPs KM builds (2-D demo cut to 5 points a side, so the exhaustive reference can
    enumerate every support), the solution KM gets is feasible, its value is f at it, within
    KM's certified accuracy of the exact minimum, and at tol 1e-13 equal to it."""
    component, mixture = ramaswamy_demo(3, n=60)
    asked = km_qps(monkeypatch, component, mixture, subsample=5, seed=2)
    asked = list({u.tobytes(): (K, u, *rest) for K, u, *rest in asked}.values())  # KM1 and KM2 share QPs
    assert len(asked) >= 15 and asked[0][0].shape == (10, 10)
    far = 0
    for K, u, v0, tol, rtol, (v, value, info) in asked:
        assert v.min() >= 0.0 and abs(v.sum() - 1.0) <= 1e-12  # on the simplex
        assert value == pytest.approx(float((u - v) @ K @ (u - v)), abs=1e-13)
        expected = brute_force_simplex_qp(K, u)
        assert value >= expected - 1e-12  # nothing beats the exact minimum
        assert value - expected <= max(tol, rtol * value, 1e-10)  # what KM asked for
        far += expected > 1e-3  # past the kink: the solution is not u itself
        _, tight, _ = simplex_qp(K, u, tol=1e-13)
        assert tight == pytest.approx(expected, rel=1e-9, abs=1e-11)
    assert far >= 5


def test_simplex_qp_agrees_with_clarabel_on_km_instances(monkeypatch):
    """The same against a maintained solver (clarabel, in the ``bench`` extra), 200 points."""
    clarabel = pytest.importorskip("clarabel")
    sparse = pytest.importorskip("scipy.sparse")
    component, mixture = ramaswamy_demo(1, n=100)
    asked = km_qps(monkeypatch, component, mixture)
    assert asked[0][0].shape == (200, 200)
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    for K, u, *_, (v, value, info) in asked[:12]:
        assert v.min() >= 0.0 and abs(v.sum() - 1.0) <= 1e-12
        n = u.size
        A = sparse.vstack([sparse.csc_matrix(np.ones((1, n))), -sparse.identity(n, format="csc")]).tocsc()
        solution = clarabel.DefaultSolver(sparse.csc_matrix(np.triu(2 * K)), -2 * (K @ u), A, np.r_[1.0, np.zeros(n)],
                                          [clarabel.ZeroConeT(1), clarabel.NonnegativeConeT(n)], settings).solve()
        w = np.maximum(np.array(solution.x), 0.0)
        w /= w.sum()
        reference = float((u - w) @ K @ (u - w))
        assert value <= reference + 1e-9  # ours is not worse ...
        assert np.sqrt(value) == pytest.approx(np.sqrt(reference), abs=1e-6)  # ... and d̂ is the same


# ----------------------------------------------------------------------------- KM

def test_km_on_the_ramaswamy_demo():
    """κ = 0.4. Rule (b) (KM1) lands near 0.40 and rule (a) (KM2) lower, near 0.37, as a faithful port does."""
    gradient, sample_size = [], []
    for seed in range(5):
        component, mixture = ramaswamy_demo(seed)
        first, second = km1(component, mixture), km2(component, mixture)
        assert first.details["rule"] == "gradient" and first.details["name"] == "km1"
        assert second.details["rule"] == "sample_size" and second.details["name"] == "km2"
        assert first.details["unconverged"] == 0 and second.details["unconverged"] == 0
        assert first.details["n_points"] == 800 and not first.details["binned"]
        json.dumps(first.details)
        gradient.append(first.beta)
        sample_size.append(second.beta)
    assert max(abs(k - 0.4) for k in gradient) < 0.05
    assert abs(np.mean(gradient) - 0.4) < 0.02
    assert abs(np.mean(sample_size) - 0.4) < 0.05
    assert np.mean(sample_size) < np.mean(gradient)


def test_km_bins_one_dimensional_scores():
    component, mixture = gaussian_scores(2, 0.5, 2000, 0)
    result = km(component, mixture)
    assert result.details["binned"] and result.details["n_points"] <= 100
    assert abs(result.beta - 0.5) < 0.05
    unbinned = km(component[:300], mixture[:300], n_bins=None)
    binned = km(component[:300], mixture[:300])
    assert not unbinned.details["binned"] and unbinned.details["n_points"] == 600
    assert abs(unbinned.beta - binned.beta) < 0.03


def test_km_subsamples_and_caps_lambda():
    component, mixture = ramaswamy_demo(0, n=300)
    result = km(component, mixture, subsample=100, seed=1)
    assert result.details["n_points"] == 200
    assert km(component, mixture, subsample=100, seed=1).beta == result.beta  # seeded
    identical = km(component, component)  # the component is all of the "mixture"
    assert identical.beta == 1.0 and identical.details["identical"]
    for rule in ("gradient", "sample_size"):  # λ* = 10 > lambda_max = 2: λ̂ stops within ε/2 of 2
        capped = km(*gaussian_scores(2, 0.9, 2000, 0), rule=rule, lambda_max=2.0)
        assert capped.details["hit_lambda_max"] and capped.details["lambda_hat"] == pytest.approx(2.0 - 0.04 / 2, abs=0.01)
        assert capped.beta < 0.5


def test_km_returns_the_bisection_midpoint():
    """λ̂ = (lo + hi)/2 of the final interval, as Ramaswamy's code and the reference's PU/KM.py return it."""
    result = km(*ramaswamy_demo(0))
    lo, hi = result.details["lambda_interval"]
    assert 0 < hi - lo <= result.details["epsilon"]
    assert result.details["lambda_hat"] == (lo + hi) / 2
    assert result.beta == pytest.approx(1 - 1 / ((lo + hi) / 2))


# ----------------------------------------------------------------------------- Elkan–Noto

def test_elkan_noto_on_calibrated_scores():
    mu, beta = 1.0, 0.4
    component, mixture = gaussian_scores(mu, beta, 20000, 0)
    posterior = lambda x: 1 / (1 + np.exp(-2 * mu * x))  # noqa: E731  Pr(P | x) for equal priors
    grid = np.linspace(-12, 12, 200001)
    density = np.exp(-((grid - mu) ** 2) / 2) / np.sqrt(2 * np.pi)
    mean_p = np.sum(posterior(grid) * density) * (grid[1] - grid[0])  # E_P f; E_N f = 1 − E_P f by symmetry
    expected = beta + (1 - beta) * (1 - mean_p) / mean_p  # EN's known upward bias
    result = elkan_noto(posterior(component), posterior(mixture))
    assert result.raw_beta == pytest.approx(expected, abs=0.01)
    assert result.raw_beta > beta + 0.05
    # exact when the score vanishes on N
    rng = np.random.default_rng(1)
    p_scores = rng.uniform(0.2, 1.0, 5000)
    u_scores = np.concatenate([rng.uniform(0.2, 1.0, 2000), np.zeros(3000)])
    assert elkan_noto(p_scores, u_scores).beta == pytest.approx(0.4, abs=0.02)


# ----------------------------------------------------------------------------- shared behaviour

def test_clipping_is_flagged():
    rng = np.random.default_rng(0)
    component, mixture = rng.normal(0, 1, 500), rng.normal(3, 1, 500)  # U looks more like P than P
    result = bbe(component, mixture)
    assert result.clipped and result.beta == 1.0 and result.raw_beta > 1.0
    en = elkan_noto(rng.uniform(0, 0.5, 100), rng.uniform(0.5, 1, 100))
    assert en.clipped and en.beta == 1.0 and en.raw_beta > 1.0
    low = make_result(-0.2, {})
    assert low.clipped and low.beta == 0.0 and low.raw_beta == -0.2
    inside = bbe(*gaussian_scores(2, 0.5, 500, 0))
    assert not inside.clipped and inside.beta == inside.raw_beta


def test_estimators_registry():
    rng = np.random.default_rng(0)
    component, mixture = rng.beta(5, 2, 300), np.concatenate([rng.beta(5, 2, 150), rng.beta(2, 5, 150)])
    assert set(ESTIMATORS) == {"bbe", "bbe-reference", "km1", "km2", "en"}
    # β = 0.5; Elkan–Noto with f(x) = x is biased to E_U x / E_P x = (0.5·5/7 + 0.5·2/7)/(5/7) = 0.7
    expected = {"bbe": (0.5, 0.06), "km1": (0.5, 0.05), "km2": (0.5, 0.05), "en": (0.7, 0.04)}
    for name, (beta, tolerance) in expected.items():
        result = ESTIMATORS[name](component, mixture)
        assert result.beta == pytest.approx(beta, abs=tolerance), name
        json.dumps(result.details)
    reference = ESTIMATORS["bbe-reference"](component, mixture)
    assert reference.details["variant"] == "reference"
    assert reference.beta == pytest.approx(reference.details["upper_bound"])


@pytest.mark.parametrize("call, message", [
    (lambda: bbe([0.1, np.nan, 0.3], [0.2, 0.4]), "NaN or infinite"),
    (lambda: bbe([0.1, 0.2], [0.2, np.inf]), "NaN or infinite"),
    (lambda: bbe([], [0.1, 0.2]), "at least 2"),
    (lambda: bbe([0.5], [0.1, 0.2]), "at least 2"),
    (lambda: bbe(np.zeros((5, 2)), np.zeros(5)), "shape"),
    (lambda: bbe(["a", "b"], [0.1, 0.2]), "numeric"),
    (lambda: bbe([0.1, 0.2], [0.1, 0.2], delta=0), "delta"),
    (lambda: bbe([0.1, 0.2], [0.1, 0.2], gamma=-1), "gamma"),
    (lambda: bbe([0.1, 0.2], [0.1, 0.2], variant="scott"), "variant"),
    (lambda: bbe([0.1, 0.2], [0.1, 0.2], variant="reference", reference_bound="middle"), "bound"),
    (lambda: bbe([0.9, 1.0], [0.1, 0.2], variant="reference"), "no usable threshold"),
    (lambda: km(np.zeros((5, 2)), np.zeros((5, 3))), "dimension"),
    (lambda: km([0.1, 0.2], [0.1, 0.2], rule="KM1"), "rule"),
    (lambda: km([0.1, 0.2], [0.1, 0.2], n_bins=1), "n_bins"),
    (lambda: km([0.1, 0.2], [0.1, 0.2], subsample=1), "subsample"),
    (lambda: km([0.1, 0.2], [0.1, 0.2], epsilon=0), "epsilon"),
    (lambda: km([0.1, 0.2], [0.1, 0.2], lambda_max=1.01), "lambda_max"),
    (lambda: elkan_noto([0.1, 1.2], [0.1, 0.2]), r"\[0, 1\]"),
    (lambda: elkan_noto([0.0, 0.0], [0.1, 0.2]), "all 0"),
])
def test_bad_input_raises_input_error(call, message):
    with pytest.raises(InputError, match=message) as error:
        call()
    assert "\n" not in str(error.value)
