"""The pair count (α̂ from a pairwise annotation's records) and the cause it answers: with distinct
non-expert tiers split unevenly between Γ+ and Γ−, Algorithm 1 on Γ± alone comes out far too high."""

import dataclasses

import numpy as np
import pytest

from vpil_data.errors import InputError
from vpil_data.mpe import algorithm1, pair_count
from vpil_data.mpe.algorithm1 import GammaSide
from vpil_data.mpe.classifier import ClassifierConfig
from vpil_data.mpe.pair_count import PairCountSettings, PairRecords

CLASSIFIER = ClassifierConfig(hidden=(32, 16), max_epochs=20, batch_size=64)
CENTRES = {"expert": (2.5, 0.0), "non-expert-1": (-1.0, -1.5), "non-expert-2": (-1.0, 1.5)}
STEPS = 20


def annotated(pairs: list[tuple[str, str, bool]], seed: int = 0):
    """Γ± and pair records of synthetic 2-D episodes, one per trajectory of ``pairs``.

    Each pair is (tier sent to Γ+, tier sent to Γ−, decided); every trajectory is an episode of
    its own, its rows drawn around its tier's centre. Returns Γ+, Γ−, the records and the
    realised α.
    """
    rng = np.random.default_rng(seed)
    sides = {"plus": [], "minus": []}
    plus_ids, minus_ids = [], []
    for k, (plus_tier, minus_tier, _) in enumerate(pairs):
        for side, tier, episode, ids in (("plus", plus_tier, 2 * k, plus_ids), ("minus", minus_tier, 2 * k + 1, minus_ids)):
            sides[side].append((episode, rng.normal(CENTRES[tier], 0.6, (STEPS, 2))))
            ids.append(episode)

    def side(episodes):
        return GammaSide(np.concatenate([x for _, x in episodes]), np.repeat([e for e, _ in episodes], STEPS),
                         np.repeat(np.arange(len(episodes)), STEPS))

    records = PairRecords(np.array(plus_ids), np.array(minus_ids), np.array([d for _, _, d in pairs]))
    experts = sum((p == "expert") + (m == "expert") for p, m, _ in pairs)
    return side(sides["plus"]), side(sides["minus"]), records, experts / (2 * len(pairs))


def vague_pairs(split: str) -> list[tuple[str, str, bool]]:
    """N = 100 at α = 0.2 under vague feedback: 16 decided expert–non-expert pairs, 2 ties of two
    experts, 32 ties of two non-experts. ``even``: each non-expert tier half on each side;
    ``uneven``: every decided pair's non-expert from tier 1, every mixed tie's tier 2 sent to Γ+,
    so Γ+ holds no tier-1 trajectory (a draw the random annotator makes in a milder form)."""
    decided = [("expert", "non-expert-1" if split == "uneven" or k % 2 else "non-expert-2", True) for k in range(16)]
    expert_ties = [("expert", "expert", False)] * 2
    if split == "uneven":
        other_ties = [("non-expert-2", "non-expert-1", False)] * 24 + [("non-expert-2", "non-expert-2", False)] * 8
    else:
        other_ties = [("non-expert-1", "non-expert-1", False)] * 16 + [("non-expert-2", "non-expert-2", False)] * 16
    return decided + expert_ties + other_ties


def count(plus, minus, records, seed=0):
    return pair_count.estimate(plus, minus, records, PairCountSettings(2, STEPS, CLASSIFIER, seed))


def test_an_uneven_tier_split_drives_algorithm_1_high_and_the_pair_count_stays_exact():
    """The cause of the tail: Γ± imply α = 0.2 in both annotations, but where Γ− holds a tier that Γ+
    lacks, BBE's top bin is that tier and its ratio q_u/q_p is near 0: β̂ too low, α̂ too high."""
    settings = algorithm1.AlphaSettings("bbe", ("under",), 1, 2, "paper", STEPS, "episode", CLASSIFIER, 0, 0)
    found = {}
    for split in ("even", "uneven"):
        plus, minus, records, realised = annotated(vague_pairs(split))
        assert realised == 0.2
        found[split] = algorithm1.estimate(plus, minus, settings)[0]["alpha"]
        counted = count(plus, minus, records)
        assert counted["alpha"] == pytest.approx(0.2) and counted["tied_expert_pairs"] == 2
        assert counted["alpha_interval"][0] <= 0.2 <= counted["alpha_interval"][1]
        assert pair_count.pair_flags(counted) == []
    assert abs(found["even"] - 0.2) < 0.08
    assert found["uneven"] > 0.2 + 0.2


@pytest.mark.parametrize("expert_ties", [0, 3, 5])
def test_the_tied_experts_are_counted_whole(expert_ties):
    pairs = ([("expert", "non-expert-1", True)] * 12 + [("expert", "expert", False)] * expert_ties
             + [("non-expert-1", "non-expert-2", False)] * (30 - expert_ties))
    plus, minus, records, realised = annotated(pairs, seed=expert_ties)
    counted = count(plus, minus, records)
    assert counted["decided"] == 12 and counted["tied"] == 30
    assert counted["tied_expert_pairs"] == expert_ties
    assert counted["alpha"] == pytest.approx(realised)
    assert counted["held_out_auc"] > 0.99
    # every episode scored, each by a classifier that never saw it (2 folds, each fitted without its own)
    assert sorted(counted["episode_scores"]["episode_id"]) == sorted(records.plus_ids.tolist() + records.minus_ids.tolist())


def test_tied_expert_share_is_adjusted_for_an_imperfect_classifier():
    """Adjusted classify-and-count: with scores that overlap, a threshold miscounts the ties, the
    means' adjustment does not."""
    rng = np.random.default_rng(1)
    expert, other = rng.uniform(0.4, 1.0, 20_000), rng.uniform(0.0, 0.7, 20_000)
    tied = np.concatenate([rng.uniform(0.4, 1.0, 3_000), rng.uniform(0.0, 0.7, 7_000)])  # π = 0.3
    assert pair_count.tied_expert_share(expert, other, tied) == pytest.approx(0.3, abs=0.01)
    assert abs(np.mean(tied > 0.55) - 0.3) > 0.05
    assert pair_count.tied_expert_share(expert, other, np.array([])) == 0.0
    assert np.isnan(pair_count.tied_expert_share(other, expert, tied))  # the sides do not separate the right way


def test_an_annotator_who_splits_non_expert_tiers_is_flagged():
    """34 of 50 decided with α̂ near 0.5: random pairs decide about 25 under vague feedback."""
    assert pair_count.excess_decided(34, 50, 0.52) > pair_count.EXCESS_DECIDED_Z
    assert abs(pair_count.excess_decided(25, 50, 0.5)) < 1
    pairs = ([("expert", "non-expert-1", True)] * 10 + [("non-expert-2", "non-expert-1", True)] * 22
             + [("non-expert-1", "non-expert-1", False)] * 18)
    plus, minus, records, realised = annotated(pairs)
    counted = count(plus, minus, records)
    assert counted["alpha"] > realised + 0.15  # every decided pair is read as holding an expert
    assert any("non-expert tiers apart" in flag for flag in pair_count.pair_flags(counted))


def test_no_decided_pair_is_a_clipped_guess_and_too_few_leave_the_ties_unclassified():
    plus, minus, records, _ = annotated([("non-expert-1", "non-expert-2", False)] * 10)
    counted = count(plus, minus, records)
    assert counted["clipped"] and counted["alpha"] == 1e-6 and pair_count.is_guess(counted)
    assert any("no pair was decided" in flag for flag in pair_count.pair_flags(counted))
    plus, minus, records, realised = annotated([("expert", "non-expert-1", True)] + [("expert", "expert", False)] * 2
                                               + [("non-expert-1", "non-expert-2", False)] * 7)
    counted = count(plus, minus, records)  # one decided pair, two folds: a fold's classifier would see no expert
    assert counted["alpha"] == 1 / 20 and counted["held_out_auc"] is None and pair_count.is_guess(counted)
    assert any("fewer pairs were decided than there are cross-fitting folds" in flag
               for flag in pair_count.pair_flags(counted))
    with pytest.raises(InputError, match="records no pairs"):
        count(plus, minus, PairRecords(np.array([], int), np.array([], int), np.array([], bool)))
    absent = dataclasses.replace(records, plus_ids=records.plus_ids + 1000)
    with pytest.raises(InputError, match="in neither"):
        count(plus, minus, absent)


def test_flips_leave_the_decided_count_and_shrink_the_tie_count():
    """A flipped pair still holds one expert, so D is exact; its labels blur the references."""
    pairs = ([("expert", "non-expert-1", True)] * 16 + [("non-expert-1", "expert", True)] * 4
             + [("expert", "expert", False)] * 5 + [("non-expert-1", "non-expert-2", False)] * 25)
    plus, minus, records, realised = annotated(pairs)
    counted = count(plus, minus, records)
    assert counted["decided"] == 20
    assert realised - 0.1 <= counted["alpha"] <= realised + 1e-9


def test_the_same_seed_gives_the_same_count():
    plus, minus, records, _ = annotated([("expert", "non-expert-1", True)] * 4 + [("expert", "expert", False)]
                                        + [("non-expert-1", "non-expert-2", False)] * 5)
    first, again = count(plus, minus, records, seed=3), count(plus, minus, records, seed=3)
    assert first == again
