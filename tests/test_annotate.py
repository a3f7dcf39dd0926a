"""Stage 3: vague pairwise annotation, simulated and from human labels."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vpil_data.errors import InputError
from vpil_data.formats.labels import read_labels
from vpil_data.stages import annotate
from vpil_data import feedback
from vpil_data.kinds.annotation import TRUTH_FILE
from vpil_data.kinds import Annotation

# A synthetic pool table: 300 expert, 300 + 300 non-expert episodes.
POOL = [{"id": i, "tier": ("expert", "non-expert-1", "non-expert-2")[i // 300]} for i in range(900)]
EXPERT_IDS = set(range(300))


def realised(alpha, n, seed, flip_rate=0.0, mode="pairwise"):
    rng = np.random.default_rng(seed)
    experts, others = annotate.draw_pool(POOL, alpha, n, None, rng)
    if mode == "pairwise":
        pairs = feedback.simulate_pairs(experts, others, flip_rate, rng)
        plus, minus = [p.plus for p in pairs], [p.minus for p in pairs]
    else:
        pairs = []
        split = feedback.expected_sample if mode == "expected" else feedback.expected_split
        plus, minus = split(experts, others, alpha, flip_rate, rng)
    fraction = lambda ids: np.mean([i in EXPERT_IDS for i in ids])  # noqa: E731
    return fraction(plus), fraction(minus), pairs


@pytest.mark.parametrize("alpha", [0.1, 0.2, 0.3, 0.4, 0.5])
def test_realised_fractions_match_theorem_2(alpha):
    n, repeats = 100, 1500
    plus, minus = np.array([realised(alpha, n, seed)[:2] for seed in range(repeats)]).T
    # Binomial tolerance: each side holds n/2 episodes; 4 standard errors of the mean over repeats.
    for observed, paper in ((plus, 2 * alpha - alpha**2), (minus, alpha**2)):
        standard_error = math.sqrt(paper * (1 - paper) / (n / 2) / repeats)
        # Drawing exactly αN experts and pairing without replacement shifts the mean by
        # α(1 − α)/(N − 1) from the i.i.d. value; exactly that, as the second check shows.
        finite_pool_shift = alpha * (1 - alpha) / (n - 1)
        assert abs(observed.mean() - paper) <= 4 * standard_error + finite_pool_shift
    exact_minus = alpha * (alpha * n - 1) / (n - 1)
    assert abs(minus.mean() - exact_minus) <= 4 * math.sqrt(alpha**2 / (n / 2) / repeats)
    assert np.allclose(plus + minus, 2 * alpha)  # every drawn expert is on one side or the other


@pytest.mark.parametrize("alpha", [0.1, 0.2, 0.3, 0.4, 0.5])
def test_expected_split_is_exact(alpha):
    plus, minus, _ = realised(alpha, 200, seed=3, mode="expected-split")
    assert plus == pytest.approx(2 * alpha - alpha**2, abs=1e-12)
    assert minus == pytest.approx(alpha**2, abs=1e-12)


@pytest.mark.parametrize("alpha", [0.1, 0.2, 0.3, 0.4, 0.5])
def test_expected_mode_is_the_papers_formula(alpha):
    """Section 6.1: Γ+ = sample(D+, (2α−α²)N) ∪ sample(D−, (1−α)²N), Γ− = sample(D+, α²N) ∪
    sample(D−, (1−α²)N), N per side, with replacement from the drawn pool's two parts."""
    n = 100
    rng = np.random.default_rng(7)
    experts, others = annotate.draw_pool(POOL, alpha, n, None, rng)
    plus, minus = feedback.expected_sample(experts, others, alpha, 0.0, rng)
    assert len(plus) == len(minus) == n
    assert sum(i in EXPERT_IDS for i in plus) == round((2 * alpha - alpha**2) * n)
    assert sum(i in EXPERT_IDS for i in minus) == round(alpha**2 * n)  # 1 expert in Γ− at α = 0.1, not 0
    assert set(plus + minus) <= set(experts + others)
    assert len(set(plus)) < len(plus)  # drawn with replacement: (2α−α²)N > αN, so experts repeat


@pytest.mark.parametrize("flip_rate", [0.1, 0.3])
def test_flip_rate_matches(flip_rate):
    flipped = decided = 0
    for seed in range(400):
        _, _, pairs = realised(0.3, 100, seed, flip_rate)
        for p in pairs:
            if p.verdict != "tie":
                decided += 1
                flipped += p.flipped
                assert (p.plus in EXPERT_IDS) != p.flipped  # a flip puts the non-expert into Γ+
    assert abs(flipped / decided - flip_rate) <= 4 * math.sqrt(flip_rate * (1 - flip_rate) / decided)


def test_expected_fractions_with_flips():
    plus, minus = feedback.expected_fractions(0.2, 0.25)
    assert plus == pytest.approx(0.04 + 0.32 * 0.75) and minus == pytest.approx(0.04 + 0.32 * 0.25)
    assert plus + minus == pytest.approx(2 * 0.2)


@settings(max_examples=200, deadline=None)
@given(n_half=st.integers(1, 60), alpha=st.floats(0.02, 0.98), flip=st.floats(0, 1), seed=st.integers(0, 2**31),
       mode=st.sampled_from(["pairwise", "expected-split"]))
def test_pairing_loses_and_duplicates_nothing(n_half, alpha, flip, seed, mode):
    n = 2 * n_half
    if not 1 <= round(alpha * n) <= n - 1:
        return
    rng = np.random.default_rng(seed)
    experts, others = annotate.draw_pool(POOL, alpha, n, None, rng)
    if mode == "pairwise":
        pairs = feedback.simulate_pairs(experts, others, flip, rng)
        plus, minus = [p.plus for p in pairs], [p.minus for p in pairs]
        assert all({p.plus, p.minus} == {p.left, p.right} for p in pairs)
    else:
        plus, minus = feedback.expected_split(experts, others, alpha, flip, rng)
    assert len(plus) == len(minus) == n_half
    assert sorted(plus + minus) == sorted(experts + others)
    assert len(set(plus + minus)) == n


def test_draw_respects_mix_and_errors():
    rng = np.random.default_rng(0)
    experts, others = annotate.draw_pool(POOL, 0.2, 100, (3.0, 1.0), rng)
    assert len(experts) == 20 and all(i in EXPERT_IDS for i in experts)
    assert sum(300 <= i < 600 for i in others) == 60 and sum(i >= 600 for i in others) == 20
    with pytest.raises(InputError, match="pool too small"):
        annotate.draw_pool(POOL, 0.5, 800, None, rng)
    with pytest.raises(InputError, match="2 weights but the pool has"):
        annotate.draw_pool(POOL[:600], 0.2, 10, (1.0, 1.0), rng)


@pytest.mark.parametrize("change, message", [
    ({"alpha": 1.0}, "α = 1 leaves no non-expert"),
    ({"alpha": 0.0}, "inside \\(0, 1\\)"),
    ({"alpha": None}, "needs --alpha"),
    ({"n_trajectories": 7}, "even number"),
    ({"flip_rate": 1.5}, "flip-rate"),
    ({"mode": "fuzzy"}, "unknown --mode"),
    ({"labels": "x.jsonl"}, "not both"),
])
def test_config_errors(change, message):
    with pytest.raises(InputError, match=message):
        annotate.AnnotateConfig(**{"pool": "p", "alpha": 0.2, **change}).validate()


# -- human labels ------------------------------------------------------------------------------


def test_label_file_errors_are_all_reported(tmp_path):
    path = tmp_path / "labels.jsonl"
    path.write_text("\n".join([
        json.dumps({"left": 1, "right": 2, "verdict": "left"}),
        "{not json",
        json.dumps({"left": 3, "right": 3, "verdict": "tie"}),
        json.dumps({"left": 4, "right": 999, "verdict": "right"}),
        json.dumps({"left": 5, "right": 6, "verdict": "better"}),
        json.dumps({"left": 1, "right": 7, "verdict": "left"}),
        json.dumps({"left": 8, "verdict": "left"}),
    ]) + "\n")
    with pytest.raises(InputError) as error:
        read_labels(path, range(100))
    message = str(error.value)
    assert "6 bad line(s)" in message
    for expected in ("line 2: not JSON", "line 3: episode 3 paired with itself", "line 4: unknown episode id 999",
                     "line 5: verdict must be one of left, right, tie", "line 6: episode 1 already used on line 1",
                     "line 7: 'right' is a required property"):
        assert expected in message


def test_csv_labels(tmp_path):
    path = tmp_path / "labels.csv"
    path.write_text("left,right,verdict,annotator\n1,2,right,ann\n3,4,tie,\n5,x,left,\n")
    with pytest.raises(InputError, match="line 4"):
        read_labels(path, range(10))
    path.write_text("left,right,verdict,annotator\n1,2,right,ann\n3,4,tie,\n")
    labels = read_labels(path, range(10))
    assert [(l.left, l.right, l.verdict, l.annotator) for l in labels] == [(1, 2, "right", "ann"), (3, 4, "tie", "")]


@pytest.mark.parametrize("name, text, words", [
    ("a.jsonl", '{"left": 16.0, "right": 2, "verdict": "left"}', "left must be a whole number, got 16.0"),
    ("a.jsonl", '{"left": 1e1, "right": 2, "verdict": "left"}', "left must be a whole number, got 10.0"),
    ("a.jsonl", '{"left": 1, "right": 2, "left": 3, "verdict": "left"}', "the key 'left' is given twice"),
    ("a.jsonl", '{"left": 1, "right": 2, "verdict": "left", "time": "not a time"}', "is not an ISO 8601"),
    ("a.jsonl", '{"left": 1, "right": 2, "verdict": "left", "time": "2026-12-22T10:00:00"}', "names no time zone"),
    ("a.csv", "left,right,verdict\n\u0663,2,left", "line 2"),  # an Arabic-Indic three is not an id
    ("a.csv", "left,right,verdict\n1_2,3,left", "line 2"),
])
def test_label_files_are_read_strictly(tmp_path, name, text, words):
    path = tmp_path / name
    path.write_text(text + "\n")
    with pytest.raises(InputError, match=words):
        read_labels(path, range(20))


def test_a_pair_of_one_episode_is_called_what_it_is(tmp_path):
    from vpil_data.formats.labels import read_pairs

    path = tmp_path / "pairs.jsonl"
    path.write_text('{"left": 1, "right": 1}\n')
    with pytest.raises(InputError, match="episode 1 is paired with itself"):
        read_pairs(path, range(5))


def test_label_pairs_follow_verdicts():
    from vpil_data.formats.labels import Label

    labels = [Label(1, 10, 11, "left"), Label(2, 12, 13, "right")] + [Label(3 + k, 20 + 2 * k, 21 + 2 * k, "tie") for k in range(200)]
    pairs = annotate.label_pairs(labels, np.random.default_rng(0))
    assert (pairs[0].plus, pairs[0].minus) == (10, 11) and (pairs[1].plus, pairs[1].minus) == (13, 12)
    left_share = np.mean([p.plus == p.left for p in pairs[2:]])
    assert 0.35 < left_share < 0.65  # ties are split at random


# -- the stage on a real pool ----------------------------------------------------------------


def test_annotation_artifact_round_trip(pipeline, tmp_path):
    store, _, pool = pipeline
    result = annotate.run(annotate.AnnotateConfig(pool.ref, 1 / 3, 6, seed=2, name="ann"), store)
    art = result.artifact
    plus, minus = Annotation.of(art).gamma_episodes()
    assert len(plus) == len(minus) == 3
    truth = Annotation.of(art).truth()
    assert truth["realised_alpha"] == pytest.approx(1 / 3)
    assert truth["expected_expert_fraction"]["gamma_plus"] == pytest.approx(2 / 3 - 1 / 9)
    gamma = Annotation.of(art).gamma()
    assert set(gamma.plus.episode_ids.tolist()) == set(plus)
    assert gamma.plus.observations.shape[0] == gamma.plus.actions.shape[0] == len(gamma.plus.steps)
    again = annotate.run(annotate.AnnotateConfig(pool.ref, 1 / 3, 6, seed=2, name="ann"), store, force=True).artifact
    for name in ("gamma.parquet", "pairs.parquet", "truth.json"):
        assert again.manifest["files"][name]["sha256"] == art.manifest["files"][name]["sha256"], name


def test_expected_mode_artifact_keeps_every_copy(pipeline):
    store, _, pool = pipeline
    art = annotate.run(annotate.AnnotateConfig(pool.ref, 1 / 3, 6, mode="expected", seed=4, name="paper"), store).artifact
    plus, minus = Annotation.of(art).gamma_episodes()
    assert len(plus) == len(minus) == 6
    truth = Annotation.of(art).truth()
    assert truth["realised_expert_fraction"]["gamma_plus"] == pytest.approx(round((2 / 3 - 1 / 9) * 6) / 6)
    gamma = Annotation.of(art).gamma()
    # every copy is a trajectory of its own, in the order of gamma.parquet
    assert len(np.unique(gamma.plus.trajectories)) == 6
    first_rows = np.unique(gamma.plus.trajectories, return_index=True)[1]
    assert gamma.plus.episode_ids[first_rows].tolist() == plus


def test_loader_never_reads_the_truth(pipeline, tmp_path):
    import shutil

    from vpil_data.artifacts import Store

    store, _, pool = pipeline
    art = annotate.run(annotate.AnnotateConfig(pool.ref, 1 / 3, 6, seed=5, name="blind"), store).artifact
    before = Annotation.of(art).gamma()
    copy = Store(tmp_path / "copy")
    shutil.copytree(store.root, copy.root)
    stripped = copy.resolve(f"annotation/{art.ref}")
    (stripped.path / TRUTH_FILE).unlink()
    after = Annotation.of(stripped).gamma()
    assert np.array_equal(before.plus.observations, after.plus.observations)
    assert np.array_equal(before.minus.actions, after.minus.actions)
    with pytest.raises(InputError, match="lost its ground truth"):
        Annotation.of(stripped).truth()


def test_human_label_round_trip(pipeline, tmp_path):
    store, _, pool = pipeline
    pairs = annotate.export_pairs(pool, 4, seed=1)
    assert len({i for p in pairs for i in (p["left"], p["right"])}) == 8
    path = tmp_path / "labels.jsonl"
    verdicts = ["left", "right", "tie", "left"]
    path.write_text("".join(json.dumps({**p, "verdict": v, "annotator": "me"}) + "\n" for p, v in zip(pairs, verdicts)))
    art = annotate.run(annotate.AnnotateConfig(pool.ref, labels=str(path), seed=0, name="human"), store).artifact
    plus, minus = Annotation.of(art).gamma_episodes()
    assert plus[0] == pairs[0]["left"] and plus[1] == pairs[1]["right"] and minus[3] == pairs[3]["right"]
    assert art.metrics.tied_pairs == 1 and art.metrics.source == "human"
    path.write_text(path.read_text().replace('"tie"', '"dunno"'))
    with pytest.raises(InputError, match="line 3"):
        annotate.run(annotate.AnnotateConfig(pool.ref, labels=str(path), name="human2"), store)
    assert not store.versions("annotation", "human2")
