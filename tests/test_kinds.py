"""Typed artifact kinds: conversion, inputs by kind, default names that chain and stay unique."""

import pytest

from vpil_data.errors import InputError
from vpil_data.kinds import CLASSES, Annotation, Demonstrators, Pool, typed


def test_kinds_read_their_inputs_by_kind(pipeline):
    store, trained, pool = pipeline
    assert isinstance(pool, Pool) and pool.demonstrators() == Demonstrators.resolve(store, trained.ref)
    assert pool.env == trained.env
    plain = store.resolve(f"pool/{pool.ref}")  # what the store hands out: an untyped Artifact
    assert type(plain) is not Pool and typed(plain) == pool and Pool.of(plain).episodes() == pool.episodes()
    with pytest.raises(InputError, match="is of kind pool, not annotation"):
        Annotation.of(plain)
    with pytest.raises(InputError, match="made from no annotation"):
        pool.input(Annotation)
    assert set(CLASSES) == {"demonstrators", "pool", "annotation", "occupancy", "alpha-estimate", "policy"}


def test_default_names_chain_and_carry_their_kind(pipeline):
    store, trained, pool = pipeline
    assert trained.child_name(Pool.SUFFIX) == "tiny-pool" == pool.name
    assert pool.child_name(Annotation.SUFFIX) == "tiny-annotation"  # the pool's own suffix is replaced
    assert pool.child_name("-gail") == "tiny-gail"
    # an artifact named before the suffixes existed keeps its name as the stem
    old = Pool(pool.kind, "hopper2", 1, pool.path, pool.manifest)
    assert old.child_name(Annotation.SUFFIX) == "hopper2-annotation"


def test_display_ref_qualifies_only_a_shared_name(pipeline, tmp_path):
    import shutil

    from vpil_data import api
    from vpil_data.artifacts import Store

    shared, trained, pool = pipeline
    assert shared.display_ref(pool) == pool.ref and shared.display_ref(trained) == trained.ref
    shutil.copytree(shared.root, tmp_path / "store")
    store = Store(tmp_path / "store")  # a copy: the session's store keeps its names unique
    clash = api.collect(store, demonstrators=trained.ref, episodes=1, name=trained.name)
    assert store.display_ref(clash) == f"pool/{clash.ref}"
    assert store.display_ref(Demonstrators.resolve(store, trained.ref)) == f"demonstrators/{trained.ref}"
    assert Pool.of(store.resolve(store.display_ref(clash))) == clash


def test_each_kind_reads_its_metrics_into_a_frozen_record(pipeline):
    import dataclasses

    from vpil_data.kinds import Policy, PoolMetrics, TierSummary

    _, trained, pool = pipeline
    recorded = pool.manifest["metrics"]
    metrics = pool.metrics
    assert isinstance(metrics, PoolMetrics) and metrics.episodes == recorded["episodes"] == 9
    assert metrics.total_steps == recorded["total_steps"] and list(metrics.tiers) == list(recorded["tiers"])
    assert metrics.tiers["expert"] == TierSummary(**recorded["tiers"]["expert"])
    assert metrics.extra == {}
    with pytest.raises(dataclasses.FrozenInstanceError):
        metrics.episodes = 1
    assert trained.metrics.obs_dim == recorded_obs_dim(trained) and trained.metrics.tiers["expert"].checkpoint_step > 0
    # a policy made before an optional metric existed reads it as None; one without a metric every
    # policy records is refused as damaged, in one line
    shared = {"method": "gail", "final_return_mean": 1.0, "final_return_std": 0.5, "final_normalised_return": 0.1,
              "env_steps": 64, "wall_time_s": 2.0, "a_method_own": [1, 2]}
    old = Policy("policy", "old", 1, pool.path, {**pool.manifest, "metrics": shared})
    assert old.metrics.final_stochastic_return_mean is None and old.metrics.seeds_together is None
    assert old.metrics.extra == {"a_method_own": [1, 2]}
    lacking = {key: value for key, value in shared.items() if key != "env_steps"}
    broken = Policy("policy", "old", 1, pool.path, {**pool.manifest, "metrics": lacking})
    with pytest.raises(InputError, match="policy old@1 is damaged: its manifest's metrics lack env_steps"):
        broken.metrics


def recorded_obs_dim(demonstrators):
    return demonstrators.manifest["metrics"]["obs_dim"]
