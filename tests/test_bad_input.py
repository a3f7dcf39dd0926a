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
