"""Several annotators' label files: combined into one verdict per pair, and Cohen's κ between them."""

import hashlib
import json

import pytest

from test_cli import assert_bad_input, in_process
from vpil_data.agreement import cohen_kappa, pairwise_agreement
from vpil_data.errors import InputError
from vpil_data.formats.labels import combine_labels, read_label_files, read_labels
from vpil_data.formats.tables import read_table, rows
from vpil_data.kinds import Annotation
from vpil_data.kinds.annotation import PAIRS_FILE
from vpil_data.stages import annotate


def write_labels(path, rows_, annotator=None):
    """A JSONL label file of ``(left, right, verdict)`` rows, each naming ``annotator`` if given."""
    extra = {} if annotator is None else {"annotator": annotator}
    path.write_text("".join(json.dumps({"left": a, "right": b, "verdict": v, **extra}) + "\n" for a, b, v in rows_))
    return path


# -- Cohen's κ ----------------------------------------------------------------------------------


@pytest.mark.parametrize("first, second, observed, chance, kappa", [
    # p_o = 2/3; marginals (2/3, 0, 1/3) and (1/3, 1/3, 1/3) over (left, right, tie): p_e = 2/9 + 1/9 = 1/3;
    # κ = (2/3 − 1/3) / (1 − 1/3) = 1/2
    (["left", "left", "tie"], ["left", "right", "tie"], 2 / 3, 1 / 3, 1 / 2),
    # perfect disagreement of two balanced annotators: p_o = 0, p_e = 1/4 + 1/4, κ = −0.5 / 0.5
    (["left", "right"], ["right", "left"], 0.0, 1 / 2, -1.0),
    # p_e = 1: both said tie on every pair (so p_o = 1): reported as κ = 1
    (["tie", "tie", "tie"], ["tie", "tie", "tie"], 1.0, 1.0, 1.0),
    # full agreement with spread marginals: p_e = 3 · (1/3)², κ = 1
    (["left", "right", "tie"], ["left", "right", "tie"], 1.0, 1 / 3, 1.0),
    # agreement at chance: p_o = p_e = 1/2, κ = 0
    (["left", "left", "right", "right"], ["left", "right", "left", "right"], 1 / 2, 1 / 2, 0.0),
    # counts [[4, 1, 0], [1, 2, 0], [0, 0, 2]]: p_o = 8/10, marginals (5, 3, 2)/10 both,
    # p_e = (25 + 9 + 4)/100 = 0.38, κ = 0.42/0.62 = 21/31
    (["left"] * 5 + ["right"] * 3 + ["tie"] * 2,
     ["left"] * 4 + ["right"] + ["left"] + ["right"] * 2 + ["tie"] * 2, 0.8, 0.38, 21 / 31),
])
def test_kappa_by_hand(first, second, observed, chance, kappa):
    assert cohen_kappa(first, second) == pytest.approx((observed, chance, kappa), abs=1e-12)
    assert cohen_kappa(second, first) == pytest.approx((observed, chance, kappa), abs=1e-12)  # symmetric


def test_kappa_of_nothing_shared():
    assert cohen_kappa([], []) == (None, None, None)
    with pytest.raises(ValueError, match="same items"):
        cohen_kappa(["left"], [])


# -- combining files ------------------------------------------------------------------------------


@pytest.fixture
def three_annotators(tmp_path):
    """alice, bob (named by the file stem) and carol (named by the rows) over episodes 0-13."""
    alice = write_labels(tmp_path / "a.jsonl", [(0, 1, "left"), (2, 3, "left"), (4, 5, "left"), (6, 7, "left"),
                                                (10, 11, "tie")], annotator="alice")
    bob = write_labels(tmp_path / "bob.jsonl", [(1, 0, "right"), (2, 3, "right"), (5, 4, "left"), (6, 7, "tie"),
                                                (10, 11, "tie")])
    carol = write_labels(tmp_path / "c.csv", [], annotator="carol")
    carol.write_text("left,right,verdict,annotator\n4,5,left,carol\n6,7,right,carol\n9,8,left,carol\n"
                     "11,10,right,carol\n12,13,tie,carol\n")
    return read_label_files([alice, bob, carol], range(14))


def test_files_name_their_annotators(three_annotators):
    assert [f.annotator for f in three_annotators] == ["alice", "bob", "carol"]


def test_combined_verdict_is_the_majority_else_a_tie(three_annotators):
    combined = {(label.left, label.right): (label.verdict, label.annotator) for label in combine_labels(three_annotators)}
    assert combined == {
        (0, 1): ("left", "alice+bob"),  # bob's "right" on (1, 0) is "left" on (0, 1): unanimous
        (2, 3): ("tie", "alice+bob"),  # one each way, no majority
        (4, 5): ("left", "alice+bob+carol"),  # bob's (5, 4) left is right on (4, 5): 2 of 3 say left
        (6, 7): ("tie", "alice+bob+carol"),  # left, tie, right: no majority
        (10, 11): ("tie", "alice+bob+carol"),  # tie, tie and carol's (11, 10) right = left: tie has 2 of 3
        (9, 8): ("left", "carol"),  # one annotator's pair keeps its verdict and orientation
        (12, 13): ("tie", "carol"),
    }
    # each pair once, at its first appearance and in its first orientation
    assert [(label.left, label.right) for label in combine_labels(three_annotators)] == [
        (0, 1), (2, 3), (4, 5), (6, 7), (10, 11), (9, 8), (12, 13)]


def test_agreement_between_every_two_files(three_annotators):
    # Read with the smaller id on the left. alice vs bob on (0,1) (2,3) (4,5) (6,7) (10,11):
    # L L L L T against L R R T T: p_o = 2/5, p_e = (4/5)(1/5) + (1/5)(2/5) = 6/25, κ = (10/25 − 6/25)/(19/25) = 4/19.
    # alice vs carol on (4,5) (6,7) (10,11): L L T against L R L: p_o = 1/3, p_e = (2/3)(2/3) = 4/9, κ = −1/5.
    # bob vs carol on the same: R T T against L R L: p_o = 0, p_e = (1/3)(1/3) = 1/9, κ = −1/8.
    found = {a.annotators: (a.shared_pairs, a.observed, a.chance, a.kappa) for a in pairwise_agreement(three_annotators)}
    assert found == {("alice", "bob"): pytest.approx((5, 2 / 5, 6 / 25, 4 / 19)),
                     ("alice", "carol"): pytest.approx((3, 1 / 3, 4 / 9, -1 / 5)),
                     ("bob", "carol"): pytest.approx((3, 0.0, 1 / 9, -1 / 8))}


def test_annotators_sharing_no_pair(tmp_path):
    files = read_label_files([write_labels(tmp_path / "x.jsonl", [(0, 1, "left")]),
                              write_labels(tmp_path / "y.jsonl", [(2, 3, "left")])], range(4))
    [agreement] = pairwise_agreement(files)
    assert agreement.as_metrics() == {"annotators": ["x", "y"], "shared_pairs": 0, "observed_agreement": None,
                                      "chance_agreement": None, "kappa": None}


def test_an_episode_paired_differently_by_two_files(tmp_path):
    first = write_labels(tmp_path / "first.jsonl", [(0, 1, "left"), (2, 3, "left")])
    second = write_labels(tmp_path / "second.jsonl", [(3, 2, "tie"), (4, 5, "left"), (1, 6, "right")])
    with pytest.raises(InputError) as error:
        read_label_files([first, second], range(7))
    message = str(error.value)
    assert "1 conflict(s)" in message and "\n" not in message
    assert f"episode 1 is in pair (0, 1) on {first} line 1 but in pair (1, 6) on {second} line 3" in message


@pytest.mark.parametrize("content, message", [
    ({"a.jsonl": [(0, 1, "left", "ann"), (2, 3, "left", "bob")], "b.jsonl": [(4, 5, "left", None)]},
     "a.jsonl: a label file combined with others must hold one annotator's labels, but its rows name 'ann' "
     "(line 1), 'bob' (line 2)"),
    ({"a.jsonl": [(0, 1, "left", "ann"), (2, 3, "left", None)], "b.jsonl": [(4, 5, "left", None)]},
     "'ann' (line 1), none (line 2)"),
    ({"a.jsonl": [(0, 1, "left", "same")], "b.jsonl": [(4, 5, "left", "same")]}, "both name annotator 'same'"),
    ({"a.jsonl": [(0, 1, "left", None)], "sub/a.jsonl": [(4, 5, "left", None)]}, "both name annotator 'a'"),
    ({"a+b.jsonl": [(0, 1, "left", None)], "b.jsonl": [(4, 5, "left", None)]}, "holds '+'"),
    ({"a.jsonl": [(0, 1, "left", None)], "b.jsonl": [(4, 5, "worse", None)]}, "b.jsonl: 1 bad line(s): line 1"),
])
def test_bad_annotators(tmp_path, content, message):
    paths = []
    for name, rows_ in content.items():
        path = tmp_path / name
        path.parent.mkdir(exist_ok=True)
        path.write_text("".join(json.dumps({"left": a, "right": b, "verdict": v, **({"annotator": n} if n else {})})
                                + "\n" for a, b, v, n in rows_))
        paths.append(path)
    with pytest.raises(InputError) as error:
        read_label_files(paths, range(10))
    assert message in str(error.value)


def test_a_file_given_twice(tmp_path):
    path = write_labels(tmp_path / "a.jsonl", [(0, 1, "left")])
    with pytest.raises(InputError, match="given twice"):
        read_label_files([path, tmp_path / "." / "a.jsonl"], range(2))


# -- the stage and the command line -------------------------------------------------------------


def two_annotators(pool, tmp_path):
    """alice and bob on pool episodes e0-e7: (e0, e1) disagree (a tie), (e2, e3) agree, (e4, e5) both tie,
    (e6, e7) bob alone. κ on the three shared pairs: L L T against R L T, p_o = 2/3, p_e = 1/3, κ = 1/2."""
    e = sorted(r["id"] for r in pool.episodes())
    alice = write_labels(tmp_path / "alice.jsonl", [(e[0], e[1], "left"), (e[2], e[3], "left"), (e[4], e[5], "tie")])
    bob = write_labels(tmp_path / "bob.jsonl", [(e[1], e[0], "left"), (e[2], e[3], "left"), (e[5], e[4], "tie"),
                                                (e[6], e[7], "right")])
    return e, alice, bob


def test_two_files_make_one_annotation_with_kappa(pipeline, tmp_path):
    store, _, pool = pipeline
    e, alice, bob = two_annotators(pool, tmp_path)
    made = in_process(store.root, "annotate", "--pool", pool.ref, "--labels", str(bob), "--labels", str(alice),
                "--name", "two-annotators")
    assert made.returncode == 0, made.stderr
    assert "κ" in made.stderr and "0.500" in made.stderr  # the annotate command prints the agreement too
    art = Annotation.resolve(store, "two-annotators")
    assert art.metrics.annotator_agreement == [{"annotators": ["alice", "bob"], "shared_pairs": 3,
                                                   "observed_agreement": 2 / 3, "chance_agreement": 1 / 3,
                                                   "kappa": 0.5}]
    assert art.metrics.pairs == 4 and art.metrics.tied_pairs == 2
    assert art.config["labels"] == [str(alice), str(bob)]  # sorted: the order of --labels does not matter
    table = [(r["left"], r["right"], r["verdict"], r["annotator"]) for r in rows(read_table(art.path / PAIRS_FILE,
                                                                                          "pairs"))]
    assert table == [(e[0], e[1], "tie", "alice+bob"), (e[2], e[3], "left", "alice+bob"),
                     (e[4], e[5], "tie", "alice+bob"), (e[6], e[7], "right", "bob")]
    shown = in_process(store.root, "show", "annotation/two-annotators")
    assert shown.returncode == 0, shown.stderr
    agreement_line = next(line for line in shown.stdout.splitlines() if "alice & bob" in line)
    assert "3" in agreement_line and "0.667" in agreement_line and "0.500" in agreement_line
    again = annotate.run(annotate.AnnotateConfig(pool.ref, labels=(str(alice), str(bob)), name="two-annotators"), store)
    assert again.reused and again.artifact.ref == art.ref


def test_cross_file_conflict_writes_nothing(pipeline, tmp_path):
    store, _, pool = pipeline
    e = sorted(r["id"] for r in pool.episodes())
    alice = write_labels(tmp_path / "alice.jsonl", [(e[0], e[1], "left")])
    bob = write_labels(tmp_path / "bob.jsonl", [(e[2], e[3], "left"), (e[0], e[4], "tie")])
    result = in_process(store.root, "annotate", "--pool", pool.ref, "--labels", str(alice), "--labels", str(bob),
                  "--name", "conflicting")
    assert_bad_input(result, f"episode {e[0]} is in pair ({e[0]}, {e[1]}) on {alice} line 1",
                     f"in pair ({e[0]}, {e[4]}) on {bob} line 2")
    assert store.versions("annotation", "conflicting") == []


def test_one_file_keeps_the_config_and_fingerprint_it_had(pipeline, tmp_path):
    """One --labels file: the config, and so the fingerprint, that the code before several files
    wrote (the dict below is that format, spelled out; the fingerprint is recomputed by hand)."""
    store, _, pool = pipeline
    e, alice, _ = two_annotators(pool, tmp_path)
    for labels in (str(alice), (str(alice),)):  # a string, or a 1-tuple as the CLI passes it
        art = annotate.run(annotate.AnnotateConfig(pool.ref, labels=labels, seed=5, name="one-file"), store).artifact
        expected = {"pool": pool.ref, "alpha": None, "n_trajectories": 100, "mode": "pairwise", "flip_rate": 0.0,
                    "non_expert_mix": None, "labels": str(alice.resolve()),
                    "labels_sha256": hashlib.sha256(alice.read_bytes()).hexdigest(), "seed": 5, "name": "one-file"}
        assert art.manifest["config"] == expected
        canonical = json.dumps({"kind": "annotation", "config": expected, "inputs": [pool.manifest_sha256]},
                               sort_keys=True, separators=(",", ":"))
        assert art.manifest["fingerprint"] == hashlib.sha256(canonical.encode()).hexdigest()
        assert set(art.manifest["metrics"]) == {"gamma_plus", "gamma_minus", "pairs", "decided_pairs", "tied_pairs", "source"}
        assert art.version == 1  # the second spelling found the first's artifact
    table = rows(read_table(art.path / PAIRS_FILE, "pairs"))
    assert [(r["left"], r["right"], r["verdict"], r["annotator"]) for r in table] == [
        (label.left, label.right, label.verdict, "human") for label in read_labels(alice, e)]
