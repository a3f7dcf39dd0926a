"""Careless input, each a one-line error with exit status 2 and nothing written."""

import pytest
from test_cli import assert_bad_input, vpil


@pytest.mark.parametrize("args, words", [
    (["demonstrators", "train", "--env", "InvertedPendulum-v5", "--steps", "1"], ["too few checkpoints", "4096"]),
    (["demonstrators", "train", "--env", "InvertedPendulum-v5", "--steps", "2048"], ["too few checkpoints"]),
    (["inspect", "anything", "--max-steps", "-1"], ["--max-steps"]),
    (["evaluate", "some-policy", "--seed", "-1"], ["--seed"]),
])
def test_bad_settings_anywhere(tmp_path, args, words):
    store = tmp_path / "store"
    assert_bad_input(vpil(store, *args), *words)
    assert not list(store.glob("*/*/*/manifest.json"))


@pytest.mark.parametrize("args, words", [
    (["annotate", "--pool", "{pool}", "--alpha", "0.3", "--n-trajectories", "6", "--non-expert-mix", "nan,1"],
     ["--non-expert-mix", "finite"]),
    (["train", "--annotation", "{pool}", "--d-lr", "nan"], ["finite"]),
    (["train", "--annotation", "{pool}", "--gradient-penalty", "inf"], ["finite"]),
    (["annotate", "export-pairs", "--pool", "{pool}", "--seed", "-1"], ["--seed"]),
    (["export", "mcap", "{pool}", "{store}/pool"], ["inside the store"]),
    (["evaluate", "whatever", "--mcap", "{store}/pool/x.mcap"], ["inside the store"]),
])
def test_bad_settings_on_a_real_store(pipeline, args, words):
    store, _, pool = pipeline
    before = sorted(store.root.rglob("*"))
    filled = [a.format(pool=pool.ref, store=store.root) for a in args]
    assert_bad_input(vpil(store.root, *filled), *words)
    assert sorted(store.root.rglob("*")) == before


def test_label_files_are_bounded_and_forgiving(tmp_path):
    import json

    from vpil_data.errors import InputError
    from vpil_data.formats import labels

    bom = tmp_path / "bom.csv"
    bom.write_bytes("\ufeffleft,right,verdict\n0,1,left\n".encode("utf-8"))  # as a spreadsheet saves it
    assert [(lab.left, lab.right, lab.verdict) for lab in labels.read_labels(bom, range(4))] == [(0, 1, "left")]
    with pytest.raises(InputError, match="not a regular file"):
        labels.read_labels(__import__("pathlib").Path("/dev/zero"), range(4))
    many = tmp_path / "many.jsonl"
    many.write_text("".join(json.dumps({"left": i, "right": i + 1, "verdict": "maybe"}) + "\n" for i in range(0, 500, 2)))
    with pytest.raises(InputError) as error:
        labels.read_labels(many, range(600))
    assert "250 bad line(s)" in str(error.value) and "and 230 more" in str(error.value)
    assert len(str(error.value)) < 3_000
    long_name = tmp_path / "long.jsonl"
    long_name.write_text(json.dumps({"left": 0, "right": 1, "verdict": "tie", "annotator": "x" * 101}) + "\n")
    with pytest.raises(InputError, match="line 1"):
        labels.read_labels(long_name, range(4))
    big = tmp_path / "big.jsonl"
    with open(big, "wb") as handle:
        handle.truncate(labels.MAX_FILE_BYTES + 1)
    with pytest.raises(InputError, match="larger than"):
        labels.read_labels(big, range(4))


def test_a_store_path_with_brackets_is_printed_as_it_is(pipeline, tmp_path):
    import shutil

    store, trained, _ = pipeline
    odd = tmp_path / "st[/x]"
    shutil.copytree(store.root, odd)
    result = vpil(odd, "collect", "--demonstrators", trained.ref, "--episodes", "1", "--name", "bracketed")
    assert result.returncode == 0, result.stderr
    assert "st[/x]" in result.stderr and result.stdout.strip().splitlines()[-1] == "bracketed@1"
