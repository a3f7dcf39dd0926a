"""Stage 4: occupancy measures and expert-ratio estimation on real (small) annotations."""

import shutil

import numpy as np
import pytest

from vpil_data.artifacts import Store
from vpil_data.errors import InputError
from vpil_data.mpe.classifier import ClassifierConfig
from vpil_data.stages import annotate, estimate_alpha, occupancy

SMALL_CLASSIFIER = ClassifierConfig(hidden=(32, 16), max_epochs=5, batch_size=256)


@pytest.mark.parametrize("alpha", [0.1, 0.3, 0.5, 0.9])
def test_alpha_from_beta_inverts_both_directions(alpha):
    assert estimate_alpha.alpha_from_beta((1 - alpha) / (1 + alpha), "under") == pytest.approx(alpha)
    assert estimate_alpha.alpha_from_beta(alpha / (2 - alpha), "over") == pytest.approx(alpha)


def test_transition_weights():
    ids = np.array([1, 1, 1, 2, 2])
    steps = np.array([0, 1, 2, 0, 1])
    uniform = occupancy.transition_weights(ids, steps, 1.0)
    assert np.allclose(uniform, 0.2)
    discounted = occupancy.transition_weights(ids, steps, 0.5)
    assert discounted.sum() == pytest.approx(1.0)
    assert discounted[:3].sum() == pytest.approx(0.5) and discounted[3:].sum() == pytest.approx(0.5)
    assert discounted[0] / discounted[1] == pytest.approx(2.0)


def test_recover_expert_inverts_theorem_2():
    rng = np.random.default_rng(0)
    p_expert, p_non_expert = rng.dirichlet(np.ones(50)), rng.dirichlet(np.ones(50))
    for alpha in (0.1, 0.2, 0.5):
        p_plus = (2 * alpha - alpha**2) * p_expert + (1 - alpha) ** 2 * p_non_expert
        p_minus = alpha**2 * p_expert + (1 - alpha**2) * p_non_expert
        assert np.allclose(occupancy.recover_expert(p_plus, p_minus, alpha), p_expert, atol=1e-12)


@pytest.fixture(scope="module")
def annotation(pipeline):
    store, _, pool = pipeline
    return annotate.run(annotate.AnnotateConfig(pool.ref, 1 / 3, 6, seed=3, name="stage4"), store).artifact


def test_occupancy_artifact(pipeline, annotation):
    store, _, _ = pipeline
    art = occupancy.run(occupancy.OccupancyConfig(annotation.ref, gamma=0.99, bins=10), store).artifact
    assert {"weights.parquet", "normalisation.json", "recovery.png"} <= set(art.manifest["files"])
    m = art.metrics
    assert 0 <= m["tv_recovered_vs_true_expert"] <= 1 and m["alpha"] == pytest.approx(1 / 3)
    with pytest.raises(InputError, match="--gamma"):
        occupancy.run(occupancy.OccupancyConfig(annotation.ref, gamma=0), store)


def test_estimate_alpha_artifact_and_blindness(pipeline, annotation, tmp_path):
    store, _, _ = pipeline
    config = estimate_alpha.EstimateAlphaConfig(annotation.ref, "bbe", ("under", "over"), iterations=2,
                                                classifier=SMALL_CLASSIFIER, seed=1, name="est")
    art = estimate_alpha.run(config, store).artifact
    assert 0 < art.metrics["alpha_under"] <= 1 and 0 < art.metrics["alpha_over"] <= 1
    assert art.metrics["alpha"] == art.metrics["alpha_under"]
    assert {"estimate.json", "trace.parquet", "alpha.png"} <= set(art.manifest["files"])
    # The truth file removed, the estimate is the same: the estimator never reads it.
    copy = Store(tmp_path / "copy")
    shutil.copytree(store.root, copy.root)
    (copy.resolve(f"annotation/{annotation.ref}").path / annotate.TRUTH).unlink()
    blind = estimate_alpha.run(config, copy, force=True).artifact
    assert blind.metrics["alpha_under"] == art.metrics["alpha_under"]
    assert blind.manifest["files"]["estimate.json"]["sha256"] == art.manifest["files"]["estimate.json"]["sha256"]


@pytest.mark.parametrize("change, message", [
    ({"estimator": "magic"}, "unknown estimator"),
    ({"directions": ("sideways",)}, "--direction"),
    ({"iterations": 0}, "--iterations"),
])
def test_estimate_alpha_bad_input(pipeline, annotation, change, message):
    store, _, _ = pipeline
    with pytest.raises(InputError, match=message):
        estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(annotation.ref, **change), store)


def test_too_small_to_split(pipeline):
    store, _, pool = pipeline
    tiny = annotate.run(annotate.AnnotateConfig(pool.ref, 0.5, 2, seed=0, name="tiny-ann"), store).artifact
    with pytest.raises(InputError, match="at least 2 episodes"):
        estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(tiny.ref, classifier=SMALL_CLASSIFIER), store)
