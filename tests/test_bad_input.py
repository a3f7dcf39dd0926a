"""Careless input, each a one-line error with exit status 2 and nothing written."""

import pytest
from test_cli import assert_bad_input, in_process


@pytest.mark.parametrize("args, words", [
    (["demonstrators", "train", "--env", "InvertedPendulum-v5", "--steps", "1"], ["too few checkpoints", "4096"]),
    (["demonstrators", "train", "--env", "InvertedPendulum-v5", "--steps", "2048"], ["too few checkpoints"]),
    (["inspect", "anything", "--max-steps", "-1"], ["--max-steps"]),
    (["evaluate", "some-policy", "--seed", "-1"], ["--seed"]),
])
def test_bad_settings_anywhere(tmp_path, args, words):
    store = tmp_path / "store"
    assert_bad_input(in_process(store, *args), *words)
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
    assert_bad_input(in_process(store.root, *filled), *words)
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
    result = in_process(odd, "collect", "--demonstrators", trained.ref, "--episodes", "1", "--name", "bracketed")
    assert result.returncode == 0, result.stderr
    assert "st[/x]" in result.stderr and result.stdout.strip().splitlines()[-1] == "bracketed@1"


def test_ls_lists_the_rest_when_one_manifest_is_broken(pipeline, tmp_path):
    import shutil

    store, trained, pool = pipeline
    copy = tmp_path / "store"
    shutil.copytree(store.root, copy)
    from test_faults import writable

    writable(copy / "pool" / pool.name / str(pool.version) / "manifest.json").write_text("{")
    listing = in_process(copy, "ls")
    assert listing.returncode == 0 and trained.ref in listing.stdout
    assert "broken:" in listing.stderr and "corrupt manifest" in listing.stderr


def test_a_damaged_policy_file_is_one_line_without_unpickling_advice(tmp_path):
    from vpil_data.errors import InputError
    from vpil_data.rl.policy import ActorCritic

    for content in (b"", b"\x80\x02garbage", b"PK\x03\x04" + b"\x00" * 40):
        path = tmp_path / "policy.pt"
        path.write_bytes(content)
        with pytest.raises(InputError) as error:
            ActorCritic.load(path)
        assert "not a readable vpil policy file" in str(error.value) and "weights_only" not in str(error.value)


def test_an_interrupted_training_says_whether_a_checkpoint_exists(pipeline, tmp_path):
    import shutil
    import signal

    import time

    from test_signals import drafts, vpil as start

    from vpil_data import api

    store, _, pool = pipeline
    root = tmp_path / "store"
    shutil.copytree(store.root, root)
    annotation = api.annotate(root, pool=pool.ref, alpha=0.3333, n_trajectories=6, name="stopped")
    locks = set(root.glob(".locks/*.lock"))
    process = start(root, "train", "--annotation", annotation.ref, "--method", "gail", "--steps", "200000",
                    "--checkpoint-every", "200000")
    # the run has begun once it holds its config's lock (its draft opens only when training is done)
    deadline = time.monotonic() + 120
    while set(root.glob(".locks/*.lock")) <= locks:
        assert process.poll() is None and time.monotonic() < deadline, process.communicate()
        time.sleep(0.05)
    time.sleep(1.0)  # into the run: its reference episodes, then training
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 130 and "no checkpoint was written yet" in stderr, stderr
    assert drafts(root) == []


def test_manifests_and_evaluation_records_are_strict_json(store):
    import json

    def strict(text):
        return json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in a JSON file"))

    def write(draft):
        draft.metrics.update({"fine": 1.5, "undefined": float("nan"), "nested": [float("inf"), 2]})

    artifact = store.create("pool", "strict", {}, [], write)
    metrics = strict((artifact.path / "manifest.json").read_text())["metrics"]
    assert metrics == {"fine": 1.5, "undefined": None, "nested": [None, 2]}


def test_committed_artifacts_are_read_only(pipeline):
    import stat

    _, trained, pool = pipeline
    for artifact in (trained, pool):
        for path in [artifact.path, *artifact.path.rglob("*")]:
            assert not path.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH), path


@pytest.mark.parametrize("format_name", ["mcap", "minari"])
def test_a_full_disk_during_export_is_one_line_and_leaves_nothing(pipeline, tmp_path, monkeypatch, format_name):
    import errno

    from vpil_data import api
    from vpil_data.errors import InputError
    from vpil_data.formats import mcap_log, minari_export

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    if format_name == "mcap":
        monkeypatch.setattr(mcap_log.os, "fsync", full)
    else:
        monkeypatch.setattr(minari_export.json, "dump", full)
    store, _, pool = pipeline
    out = tmp_path / "out"
    with pytest.raises(InputError, match="No space left on device"):
        api.export(store, pool, format_name, out)
    assert not out.exists() or not [p for p in out.rglob("*") if p.is_file()]
