"""Stage 4: occupancy measures and expert-ratio estimation on real (small) annotations."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from vpil_data.artifacts import Store
from vpil_data.errors import InputError
from vpil_data.mpe import algorithm1, pair_count
from vpil_data.mpe.classifier import ClassifierConfig
from vpil_data.stages import annotate, estimate_alpha, occupancy
from vpil_data import feedback
from vpil_data.kinds import Transitions
from vpil_data.kinds.annotation import TRUTH_FILE
from vpil_data.kinds import Gamma
from vpil_data.kinds import AlphaEstimate, Annotation

SMALL_CLASSIFIER = ClassifierConfig(hidden=(32, 16), max_epochs=5, batch_size=256)
FITTED_CLASSIFIER = dataclasses.replace(SMALL_CLASSIFIER, batch_size=64, max_epochs=20)  # fitted, not just started


def estimate_gamma(gamma, config):
    """Algorithm 1 on Γ± of kinds, converted as the stage converts them."""
    return algorithm1.estimate(*estimate_alpha.gamma_sides(gamma), config.settings())


def test_algorithm_1_sits_below_kinds_stages_and_artifacts():
    """mpe is a floor below the kinds: Algorithm 1 reads arrays and imports none of them."""
    import ast

    tree = ast.parse(open(algorithm1.__file__, encoding="utf-8").read())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    imported |= {a.name for node in ast.walk(tree) if isinstance(node, ast.Import) for a in node.names}
    above = ("vpil_data.kinds", "vpil_data.stages", "vpil_data.artifacts", "vpil_data.report")
    assert not [m for m in imported if m.startswith(above)], imported


@pytest.mark.parametrize("alpha", [0.1, 0.3, 0.5, 0.9])
def test_alpha_from_beta_inverts_both_directions(alpha):
    assert algorithm1.alpha_from_beta((1 - alpha) / (1 + alpha), "under") == pytest.approx(alpha)
    assert algorithm1.alpha_from_beta(alpha / (2 - alpha), "over") == pytest.approx(alpha)


def test_transition_weights():
    ids = np.array([1, 1, 1, 2, 2])
    steps = np.array([0, 1, 2, 0, 1])
    uniform = occupancy.transition_weights(ids, steps, 1.0)  # every trajectory weighs 1/2, whatever its length
    assert np.allclose(uniform, [1 / 6, 1 / 6, 1 / 6, 1 / 4, 1 / 4])
    discounted = occupancy.transition_weights(ids, steps, 0.5)
    assert discounted.sum() == pytest.approx(1.0)
    assert discounted[:3].sum() == pytest.approx(0.5) and discounted[3:].sum() == pytest.approx(0.5)
    assert discounted[0] / discounted[1] == pytest.approx(2.0)


def test_occupancy_counts_every_copy_of_a_trajectory(pipeline):
    """In the paper's expected mode an episode can be drawn twice: each copy weighs 1/n."""
    store, _, pool = pipeline
    drawn = annotate.run(annotate.AnnotateConfig(pool.ref, 1 / 3, 6, mode="expected", seed=4, name="copies"),
                         store).artifact
    art = occupancy.run(occupancy.OccupancyConfig(drawn.ref, bins=10), store).artifact
    from vpil_data.formats.tables import read_table, rows
    weights = rows(read_table(art.file("weights.parquet"), "occupancy-weights"))
    plus_ids, _ = Annotation.of(drawn).gamma_episodes()
    repeated = next(i for i in plus_ids if plus_ids.count(i) > 1)
    mass = sum(w["weight"] for w in weights if w["side"] == "plus" and w["episode_id"] == repeated)
    assert mass == pytest.approx(plus_ids.count(repeated) / len(plus_ids))


def test_recover_expert_inverts_theorem_2():
    rng = np.random.default_rng(0)
    p_expert, p_non_expert = rng.dirichlet(np.ones(50)), rng.dirichlet(np.ones(50))
    for alpha in (0.1, 0.2, 0.5):
        p_plus = (2 * alpha - alpha**2) * p_expert + (1 - alpha) ** 2 * p_non_expert
        p_minus = alpha**2 * p_expert + (1 - alpha**2) * p_non_expert
        assert np.allclose(feedback.recover_expert(p_plus, p_minus, alpha), p_expert, atol=1e-12)


@pytest.fixture(scope="module")
def annotation(pipeline):
    store, _, pool = pipeline
    return annotate.run(annotate.AnnotateConfig(pool.ref, 1 / 3, 6, seed=3, name="stage4"), store).artifact


def test_occupancy_artifact(pipeline, annotation):
    store, _, _ = pipeline
    art = occupancy.run(occupancy.OccupancyConfig(annotation.ref, gamma=0.99, bins=10), store).artifact
    assert {"weights.parquet", "normalisation.json", "recovery.png"} <= set(art.manifest["files"])
    m = art.manifest["metrics"]
    assert m["alpha"] == pytest.approx(1 / 3)
    assert m["tv_recovered_vs_true_expert"] != pytest.approx(m["tv_gamma_plus_vs_true_expert"])
    # at α = 1 Theorem 2's recovery is p+ itself: the two distances must then agree exactly
    whole = occupancy.run(occupancy.OccupancyConfig(annotation.ref, gamma=0.99, alpha=1.0, bins=10), store).artifact
    assert whole.metrics.tv_recovered_vs_true_expert == pytest.approx(whole.metrics.tv_gamma_plus_vs_true_expert,
                                                                         abs=1e-12)
    assert whole.metrics.recovered_negative_mass == 0.0
    with pytest.raises(InputError, match="--gamma"):
        occupancy.run(occupancy.OccupancyConfig(annotation.ref, gamma=0), store)


def test_estimate_alpha_artifact_and_blindness(pipeline, annotation, tmp_path):
    store, _, _ = pipeline
    config = estimate_alpha.EstimateAlphaConfig(annotation.ref, "bbe", ("under", "over"), iterations=2,
                                                classifier=SMALL_CLASSIFIER, seed=1, name="est")
    art = estimate_alpha.run(config, store).artifact
    results = {r["direction"]: r for r in json.loads(art.file("estimate.json").read_text())}
    for direction in ("under", "over"):  # the metrics report the last iteration's eq. 7 of β̂
        assert art.metrics.alpha_of(direction) == results[direction]["alpha"]
        if not results[direction]["clipped"]:
            assert results[direction]["alpha"] == pytest.approx(
                algorithm1.alpha_from_beta(results[direction]["beta"], direction))
    assert art.metrics.alpha == art.metrics.alpha_under
    assert art.metrics.alpha_interval == results["under"]["alpha_interval"]
    assert art.metrics.held_out_auc == results["under"]["trace"][0]["held_out_auc"]
    assert art.metrics.extra["protocol"] == art.manifest["config"]["protocol"] == "measured"
    assert art.metrics.flags == algorithm1.alpha_flags(list(results.values()))
    assert {"estimate.json", "trace.parquet", "alpha.png"} <= set(art.manifest["files"])
    # The truth file removed, the estimate is the same: the estimator never reads it.
    copy = Store(tmp_path / "copy")
    shutil.copytree(store.root, copy.root)
    (copy.resolve(f"annotation/{annotation.ref}").path / TRUTH_FILE).unlink()
    blind = estimate_alpha.run(config, copy, force=True).artifact
    assert blind.metrics.alpha_under == art.metrics.alpha_under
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
        estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(tiny.ref, "bbe", classifier=SMALL_CLASSIFIER), store)
    counted = estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(tiny.ref, pair_classifier=SMALL_CLASSIFIER),
                                 store).artifact  # the pair count on its one decided pair: exact, nothing to classify
    assert counted.metrics.alpha == 0.5 and not counted.is_guess and counted.interval == [0.5, 0.5]


def test_auto_counts_the_pairs_of_a_pairwise_annotation_and_runs_algorithm_1_without_them(pipeline, tmp_path):
    """auto: the pair count where the annotation records pairs, BBE on Γ± where it does not; the
    pair count never reads the truth, and ``pairs`` on an annotation without pairs is refused."""
    store, _, pool = pipeline
    pairwise = annotate.run(annotate.AnnotateConfig(pool.ref, 1 / 3, 6, seed=1, name="auto-pairs"), store).artifact
    assert Annotation.of(pairwise).metrics.decided_pairs >= 2  # one per cross-fitting fold at least
    expected = annotate.run(annotate.AnnotateConfig(pool.ref, 1 / 3, 6, mode="expected", seed=5, name="auto-exp"),
                            store).artifact
    counted = estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(pairwise.ref, pair_classifier=SMALL_CLASSIFIER,
                                                                    name="auto-c"), store).artifact
    assert counted.estimator == "pairs" and counted.results() == []
    found = counted.pair_count()
    metrics = Annotation.of(pairwise).metrics
    assert (found["pairs"], found["decided"], found["tied"]) == (metrics.pairs, metrics.decided_pairs,
                                                                 metrics.tied_pairs)
    assert counted.metrics.alpha == found["alpha"] == (found["decided"] + 2 * found["tied_expert_pairs"]) / 6
    assert counted.metrics.guess == pair_count.is_guess(found)
    assert {"pair_count.json", "alpha.png"} <= set(counted.manifest["files"])
    copy = Store(tmp_path / "copy")
    shutil.copytree(store.root, copy.root)
    (copy.resolve(f"annotation/{pairwise.ref}").path / TRUTH_FILE).unlink()
    blind = estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(pairwise.ref, pair_classifier=SMALL_CLASSIFIER,
                                                                  name="auto-c"), copy, force=True).artifact
    assert blind.manifest["files"]["pair_count.json"]["sha256"] == counted.manifest["files"]["pair_count.json"]["sha256"]
    on_gamma = estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(expected.ref, classifier=SMALL_CLASSIFIER,
                                                                     name="auto-e"), store).artifact
    assert on_gamma.estimator == "bbe" and on_gamma.results()[0]["direction"] == "under"
    assert "pair_classifier" not in on_gamma.manifest["config"]  # at its default: older estimates keep fingerprints
    with pytest.raises(InputError, match="records no pairs .*--estimator bbe"):
        estimate_alpha.run(estimate_alpha.EstimateAlphaConfig(expected.ref, "pairs"), store)
    assert estimate_alpha.protocol_config("paper", pairwise.ref).estimator == "bbe"  # Algorithm 1 as printed


def synthetic_gamma(experts_plus=20, experts_minus=4, per_side=40, expert_length=100, other_length=20, seed=0,
                    separation=2.0, shared_steps=0):
    """Γ± of 2-D episodes: experts near +separation and long, non-experts near −separation and
    short; the first ``shared_steps`` of every episode come from one distribution (like the
    start of every hopper episode)."""
    rng = np.random.default_rng(seed)
    next_id = iter(range(10_000))

    def side(n_experts):
        obs, ids, steps = [], [], []
        for k in range(per_side):
            expert = k < n_experts
            length = expert_length if expert else other_length
            episode = rng.normal(separation if expert else -separation, 1.0, (length, 2))
            episode[:shared_steps] = rng.normal(0.0, 1.0, (min(shared_steps, length), 2))
            obs.append(episode)
            ids.append(np.full(length, next(next_id))), steps.append(np.arange(length))
        obs, ids = np.concatenate(obs), np.concatenate(ids)
        return Transitions(obs, np.zeros((len(obs), 1), np.float32), ids, np.concatenate(steps),
                                    np.unique(ids, return_inverse=True)[1])

    plus, minus = side(experts_plus), side(experts_minus)
    return Gamma(plus, minus, sorted(set(plus.episode_ids.tolist())), sorted(set(minus.episode_ids.tolist())))


def test_equal_weight_per_episode_recovers_the_trajectory_level_ratio():
    # Trajectory fractions c = 20/40 in Γ+, d = 4/40 in Γ−: β = (1−c)/(1−d), α = (1−β)/(1+β) ≈ 0.286.
    # Counted per transition (experts 5× longer), the same pools imply α ≈ 0.59.
    beta = (1 - 0.5) / (1 - 0.1)
    alpha = (1 - beta) / (1 + beta)
    gamma = synthetic_gamma()
    config = estimate_alpha.EstimateAlphaConfig("unused", iterations=1, per_episode=50, score_level="transition",
                                                classifier=SMALL_CLASSIFIER)
    balanced = estimate_gamma(gamma, config)[0]
    assert balanced["alpha"] == pytest.approx(alpha, abs=0.05)
    per_transition = estimate_gamma(gamma, dataclasses.replace(config, per_episode=0))[0]
    assert per_transition["alpha"] > alpha + 0.2


def test_episode_scores_recover_alpha_where_transitions_overlap():
    # Half of every episode is shared and the rest overlaps: no (s, a) region is non-expert
    # only, so per-transition MPE over-estimates β (α̂ too low); whole trajectories separate.
    beta = (1 - 0.5) / (1 - 0.1)
    alpha = (1 - beta) / (1 + beta)
    config = estimate_alpha.EstimateAlphaConfig("unused", iterations=1, per_episode=40, classifier=FITTED_CLASSIFIER)
    errors = {"transition": [], "episode": []}
    for seed in range(3):
        gamma = synthetic_gamma(expert_length=40, other_length=40, separation=1.0, shared_steps=20, seed=seed)
        for level in errors:
            estimate = estimate_gamma(gamma, dataclasses.replace(config, score_level=level))[0]
            errors[level].append(alpha - estimate["alpha"])
    assert abs(np.mean(errors["episode"])) < 0.04
    assert np.mean(errors["transition"]) > 0.08


@pytest.mark.parametrize("score_level,selection,directions", [
    ("transition", "paper", ("under", "over")),
    ("episode", "reference", ("over", "under")),
])
def test_directions_share_iteration_one_and_do_not_depend_on_each_other(score_level, selection, directions):
    gamma = synthetic_gamma(expert_length=20)
    config = estimate_alpha.EstimateAlphaConfig("unused", directions=directions, iterations=2, per_episode=20,
                                                score_level=score_level, selection=selection,
                                                classifier=SMALL_CLASSIFIER)
    both = estimate_gamma(gamma, config)
    alone = [estimate_gamma(gamma, dataclasses.replace(config, directions=(d,)))[0] for d in directions]
    as_json = lambda results: json.dumps(results, sort_keys=True, default=float)  # noqa: E731
    assert as_json(both) == as_json(alone)
    assert [result["direction"] for result in both] == list(directions)
    under, over = (result["trace"][0] for result in sorted(both, key=lambda r: r["direction"] != "under"))
    # one set of classifiers, two readings (eq. 7)
    assert under["held_out_auc"] == over["held_out_auc"] and under["validation_loss"] == over["validation_loss"]
    # ... each near its own β: non-expert fractions 0.5 of Γ+ and 0.9 of Γ− give β_under = 0.5/0.9,
    # expert fractions 0.5 and 0.1 give β_over = 0.1/0.5 (this Γ± does not follow the paper's model exactly)
    assert under["beta"] == pytest.approx(0.5 / 0.9, abs=0.1)
    assert 0.1 / 0.5 - 0.02 < over["beta"] < 0.1 / 0.5 + 0.15  # BBE's bias is upward


def test_trajectory_means_and_whole_trajectory_selection():
    ids = np.array([4, 4, 9, 9, 9, 2])
    means = algorithm1.trajectory_means(np.array([0.0, 1.0, 0.3, 0.3, 0.6, 0.8]), ids)
    np.testing.assert_allclose(means, [0.5, 0.5, 0.4, 0.4, 0.4, 0.8])
    gamma = synthetic_gamma(expert_length=20)
    config = estimate_alpha.EstimateAlphaConfig("unused", iterations=2, per_episode=20, score_level="episode",
                                                classifier=SMALL_CLASSIFIER)
    trace = estimate_gamma(gamma, config)[0]["trace"]
    assert trace[1]["train_plus"] % 20 == 0 and trace[1]["train_minus"] % 20 == 0  # whole episodes only


def test_balanced_rows_draws_the_same_count_from_every_episode():
    ids = np.repeat([3, 7, 9], [5, 300, 40])
    rows = algorithm1.balanced_rows(ids, 50, np.random.default_rng(0))
    assert np.bincount(ids[rows], minlength=10)[[3, 7, 9]].tolist() == [50, 50, 50]
    assert len(np.unique(rows[ids[rows] == 7])) == 50  # long episodes: without replacement


def test_episode_folds_keep_episodes_whole_and_balanced():
    ids = np.repeat(np.arange(11), 4)
    folds = algorithm1.episode_folds(ids, 3, np.random.default_rng(0))
    for episode in range(11):
        assert len(set(folds[ids == episode].tolist())) == 1
    assert sorted(np.bincount(folds[::4]).tolist()) == [3, 4, 4]


def test_reference_selection_swaps_the_scheduled_fractions():
    gamma = synthetic_gamma(expert_length=20)
    config = estimate_alpha.EstimateAlphaConfig("unused", iterations=3, selection="reference", per_episode=20,
                                                score_level="transition", classifier=SMALL_CLASSIFIER)
    trace = estimate_gamma(gamma, config)[0]["trace"]
    n = 40 * 20
    assert (trace[0]["train_plus"], trace[0]["train_minus"]) == (n, n)
    for step, thrown in zip(trace[1:], (0.1, 0.3)):  # chosen after iterations 1 and 2
        previous = trace[trace.index(step) - 1]["alpha"]
        moved_out = round((1 - previous) ** 2 * thrown * n)
        moved_in = round(previous**2 * thrown * n)
        assert step["train_plus"] == n - moved_out + moved_in
        assert step["train_minus"] == n - moved_in + moved_out


def expert_share(rows_per_trajectory, episode_ids, experts):
    """The fraction of rows that come from expert episodes (the test knows which are)."""
    rows = np.asarray(rows_per_trajectory)
    return rows[np.isin(episode_ids, experts)].sum() / rows.sum()


@pytest.mark.parametrize("score_level", ["transition", "episode"])
def test_paper_selection_makes_d_plus_more_expert_and_d_minus_less(score_level):
    # synthetic_gamma numbers Γ+ episodes 0-39 (experts 0-19) and Γ− episodes 40-79 (experts 40-43).
    gamma = synthetic_gamma(expert_length=20)
    experts = list(range(20)) + list(range(40, 44))
    config = estimate_alpha.EstimateAlphaConfig("unused", iterations=3, per_episode=20, score_level=score_level,
                                                classifier=FITTED_CLASSIFIER, bootstrap_resamples=0)
    result = estimate_gamma(gamma, config)[0]
    plus, minus = result["trajectories"]["plus"], result["trajectories"]["minus"]
    gamma_plus = expert_share(plus["drawn_rows"], plus["episode_id"], experts)
    gamma_minus = expert_share(minus["drawn_rows"], minus["episode_id"], experts)
    assert (gamma_plus, gamma_minus) == (0.5, 0.1)
    for step in result["trace"]:
        selected = step["selection"]
        assert sum(selected["d_plus"]["minus"]) == sum(selected["d_minus"]["plus"]) == 0  # no swaps: subsets
        assert expert_share(selected["d_plus"]["plus"], plus["episode_id"], experts) > gamma_plus + 0.2
        assert expert_share(selected["d_minus"]["minus"], minus["episode_id"], experts) < gamma_minus


def test_a_trajectory_drawn_twice_weighs_twice():
    # Γ+ holds its 10 expert episodes twice each (20 expert trajectories of 40); counted once
    # per episode Γ+ would be 10 experts of 30, and α̂ far lower (0.15 instead of 0.29).
    gamma = synthetic_gamma(experts_plus=10, experts_minus=3, expert_length=20, per_side=30)
    plus = gamma.plus
    twice = np.concatenate([np.flatnonzero(plus.episode_ids == episode) for episode in range(10)])
    rows = np.concatenate([np.arange(len(plus.episode_ids)), twice])
    trajectories = np.concatenate([plus.trajectories, 30 + plus.trajectories[twice]])
    doubled = Transitions(plus.observations[rows], plus.actions[rows], plus.episode_ids[rows],
                                   plus.steps[rows], trajectories)
    gamma = Gamma(doubled, gamma.minus, gamma.plus_episodes + list(range(10)), gamma.minus_episodes)
    config = estimate_alpha.EstimateAlphaConfig("unused", per_episode=20, classifier=FITTED_CLASSIFIER,
                                                bootstrap_resamples=0)
    result = estimate_gamma(gamma, config)[0]
    described = result["trajectories"]["plus"]
    assert len(described["episode_id"]) == 40 and described["episode_id"][:2] == [0, 0]
    assert described["drawn_rows"] == [20] * 40
    assert result["trace"][0]["estimator_details"]["n_mixture"] == 40  # under: Γ+ is the mixture
    beta = (1 - 0.5) / (1 - 0.1)
    assert result["alpha"] == pytest.approx((1 - beta) / (1 + beta), abs=0.06)


def test_copies_of_an_episode_share_a_fold():
    ids = np.array([5, 5, 8, 8, 5, 5, 3, 3])  # episode 5 drawn twice
    trajectories = algorithm1.trajectory_units(ids, np.array([0, 0, 1, 1, 2, 2, 3, 3]))
    assert trajectories.tolist() == [1, 1, 3, 3, 2, 2, 0, 0]  # ranked by (episode id, trajectory)
    folds = algorithm1.episode_folds(ids, 2, np.random.default_rng(0))
    assert folds[0] == folds[4]


def test_an_episode_on_both_sides_is_never_scored_by_a_classifier_that_saw_it():
    """The paper's expected protocol draws Γ+ and Γ− with replacement from the same
    trajectories. Here both sides are draws from one set of 40 episodes, each with a
    memorisable signature: no classifier can tell the sides apart (AUC 1/2), unless it
    scores an episode it was trained on from the other side (then the AUC falls far below)."""
    rng = np.random.default_rng(0)
    signature = rng.normal(0.0, 3.0, (40, 2))

    def side(ids):
        obs = np.concatenate([signature[i] + rng.normal(0, 0.1, (30, 2)) for i in ids])
        episode_ids = np.repeat(ids, 30)
        return Transitions(obs, np.zeros((len(obs), 1), np.float32), episode_ids,
                                    np.tile(np.arange(30), len(ids)), np.repeat(np.arange(len(ids)), 30))

    plus_ids, minus_ids = rng.choice(40, 40), rng.choice(40, 40)
    gamma = Gamma(side(plus_ids), side(minus_ids), plus_ids.tolist(), minus_ids.tolist())
    config = estimate_alpha.EstimateAlphaConfig("unused", per_episode=30, bootstrap_resamples=0,
                                                classifier=ClassifierConfig(hidden=(256, 256), max_epochs=60, patience=5))
    auc = estimate_gamma(gamma, config)[0]["trace"][0]["held_out_auc"]
    assert abs(auc - 0.5) < 0.1, auc  # folded per side, it is 0.33
    folds = algorithm1.shared_folds(np.array([1, 2, 3]), np.array([0, 1, 0]),
                                    np.array([3, 4, 2]), np.array([1, 1, 0]))
    assert folds.tolist() == [0, 1, 1]  # 3 and 2 take their Γ+ folds, 4 (Γ− only) keeps its own


def test_protocols_name_their_settings_and_flags_override_them():
    measured = estimate_alpha.protocol_config("measured", "ann", seed=3)
    assert measured == estimate_alpha.EstimateAlphaConfig("ann", seed=3)
    paper = estimate_alpha.protocol_config("paper", "ann")
    assert (paper.protocol, paper.score_level, paper.iterations, paper.selection) == ("paper", "transition", 3, "paper")
    assert (paper.classifier.optimizer, paper.classifier.batch_size, paper.classifier.max_epochs) == (
        "sgd-paper", 1024, 1000)
    overridden = estimate_alpha.protocol_config("paper", "ann", iterations=1, optimizer="adam", score_level=None)
    assert (overridden.iterations, overridden.classifier.optimizer, overridden.score_level) == (1, "adam", "transition")
    assert overridden.classifier.batch_size == 1024 and overridden.protocol == "paper"
    assert estimate_alpha.protocol_value("paper", "optimizer") == "sgd-paper"
    with pytest.raises(InputError, match="unknown protocol"):
        estimate_alpha.protocol_config("folklore", "ann")
    with pytest.raises(InputError, match="setting"):
        estimate_alpha.protocol_config("paper", "ann", iteration=2)


def test_paper_sgd_decays_its_step_size_every_step():
    import torch

    from vpil_data.mpe.classifier import train_classifier

    seen = []
    original = torch.optim.SGD.step

    def recording_step(self, *args, **kwargs):
        seen.append(self.param_groups[0]["lr"])
        return original(self, *args, **kwargs)

    rng = np.random.default_rng(0)
    positive, negative = rng.normal(1, 1, (300, 2)), rng.normal(-1, 1, (300, 2))
    torch.optim.SGD.step = recording_step
    try:
        train_classifier(positive, negative, dataclasses.replace(SMALL_CLASSIFIER, optimizer="sgd-paper", max_epochs=2),
                         np.random.default_rng(0))
        paper, seen[:] = list(seen), []
        train_classifier(positive, negative, dataclasses.replace(SMALL_CLASSIFIER, optimizer="sgd-reference",
                                                                 max_epochs=2), np.random.default_rng(0))
    finally:
        torch.optim.SGD.step = original
    np.testing.assert_allclose(paper, 5e-4 * 0.99 ** np.arange(len(paper)))
    assert len(paper) > 2 and seen == [5e-4] * len(seen)


def test_bbe_reference_reads_the_lower_bound_in_the_over_direction():
    gamma = synthetic_gamma(expert_length=20)
    config = estimate_alpha.EstimateAlphaConfig("unused", "bbe-reference", ("under", "over"), per_episode=20,
                                                score_level="transition", classifier=SMALL_CLASSIFIER,
                                                bootstrap_resamples=0)
    under, over = (r["trace"][0] for r in estimate_gamma(gamma, config))
    assert under["raw_beta"] == under["estimator_details"]["upper_bound"]
    assert over["raw_beta"] == over["estimator_details"]["lower_bound"]


def test_well_separated_gamma_gives_a_narrow_interval_around_alpha():
    beta = (1 - 0.5) / (1 - 0.1)
    alpha = (1 - beta) / (1 + beta)
    gamma = synthetic_gamma(experts_plus=100, experts_minus=20, per_side=200, expert_length=10, other_length=10,
                            separation=3.0)
    config = estimate_alpha.EstimateAlphaConfig("unused", per_episode=10, classifier=SMALL_CLASSIFIER)
    results = estimate_gamma(gamma, config)
    low, high = results[0]["alpha_interval"]
    assert low < alpha < high and high - low < algorithm1.MAX_INTERVAL_WIDTH
    assert results[0]["bootstrap_resamples"] == 200 and results[0]["bootstrap_failures"] == 0
    assert algorithm1.alpha_flags(results) == []
    fewer = estimate_gamma(gamma, dataclasses.replace(config, bootstrap_resamples=50))[0]
    assert fewer["alpha"] == results[0]["alpha"]  # the bootstrap draws on a stream of its own


def test_overlapping_gamma_is_flagged():
    gamma = synthetic_gamma(expert_length=20, separation=0.0)
    config = estimate_alpha.EstimateAlphaConfig("unused", per_episode=20, classifier=SMALL_CLASSIFIER)
    results = estimate_gamma(gamma, config)
    assert results[0]["trace"][0]["held_out_auc"] < algorithm1.MIN_SEPARATING_AUC
    flags = algorithm1.alpha_flags(results)
    assert any("barely separate" in flag and "more trajectories" in flag for flag in flags)


def test_cli_protocol_with_a_flag_over_it_and_warnings_on_stderr(pipeline, annotation, monkeypatch):
    from click.testing import CliRunner

    from vpil_cli import commands  # noqa: F401  (registers the commands)
    from vpil_cli.main import cli

    store, _, _ = pipeline
    small_paper = {**estimate_alpha.PROTOCOLS["paper"],
                   "classifier": dataclasses.replace(estimate_alpha.PAPER_CLASSIFIER, hidden=(32, 16), max_epochs=3)}
    monkeypatch.setitem(estimate_alpha.PROTOCOLS, "paper", small_paper)
    monkeypatch.setattr(algorithm1, "MIN_SEPARATING_AUC", 1.01)  # so that a flag is raised whatever the scores
    result = CliRunner().invoke(cli, ["--store", str(store.root), "estimate-alpha", "--annotation", annotation.ref,
                                      "--protocol", "paper", "--iterations", "1", "--name", "cli-paper"])
    assert result.exit_code == 0, result.output
    art = AlphaEstimate.resolve(store, "cli-paper")
    config = art.manifest["config"]
    assert (config["protocol"], config["iterations"], config["score_level"]) == ("paper", 1, "transition")
    assert config["classifier"]["optimizer"] == "sgd-paper" and art.metrics.extra["protocol"] == "paper"
    warnings = [line[len("warning: "):] for line in result.stderr.splitlines() if line.startswith("warning: ")]
    assert art.metrics.flags and warnings == art.metrics.flags
    assert "interval" in result.stderr and "protocol paper" in result.stderr


def test_an_interval_is_flagged_only_when_wide_absolutely_and_relative_to_alpha():
    def result(alpha, low, high):
        return {"direction": "under", "alpha": alpha, "clipped": False, "alpha_interval": [low, high],
                "interval_level": 0.95, "trace": [{"held_out_auc": 0.8}]}

    assert algorithm1.alpha_flags([result(0.5, 0.37, 0.67)]) == []  # ±30 % at α = 0.5: known well enough
    assert algorithm1.alpha_flags([result(0.1, 0.05, 0.2)]) == []  # narrower than 0.2
    flags = algorithm1.alpha_flags([result(0.046, 0.0, 0.429)])  # the overlapping InvertedPendulum tiers
    assert len(flags) == 1 and "[0.000, 0.429]" in flags[0] and "more trajectories" in flags[0]
