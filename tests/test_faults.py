"""Fault injection: damaged stored data is never computed on, and `verify` finds every problem."""

import json
import shutil

import pytest

from vpil_data import api
from vpil_data.artifacts import Store
from vpil_data.errors import InputError


@pytest.fixture(scope="module")
def made(pipeline, tmp_path_factory):
    """The session store plus an annotation, an α estimate and a BC policy, made once."""
    from test_train import TINY

    store, trained, pool = pipeline
    root = tmp_path_factory.mktemp("faults") / "store"
    shutil.copytree(store.root, root)
    copy = Store(root)
    annotation = api.annotate(copy, pool=pool.ref, alpha=0.3333, n_trajectories=6, name="faults")
    # Algorithm 1 (its estimate.json and trace.parquet among the files damaged below)
    estimate = api.estimate_alpha(copy, annotation=annotation, estimator="bbe", bootstrap_resamples=5, hidden=(16,),
                                  max_epochs=2)
    policy = api.train(copy, annotation=annotation, method="bc", eval_episodes=2, adversarial=TINY)
    return root, trained.ref, pool.ref, annotation.ref, estimate.ref, policy.ref


@pytest.fixture
def copied(made, tmp_path):
    """A fresh copy of the made store, to damage freely."""
    root, *refs = made
    shutil.copytree(root, tmp_path / "store")
    copy = Store(tmp_path / "store")
    kinds = (api.Demonstrators, api.Pool, api.Annotation, api.AlphaEstimate, api.Policy)
    return (copy, *(kind.resolve(copy, ref) for kind, ref in zip(kinds, refs)))


def writable(path):
    """Committed artifacts are read-only (0444/0555); as any user but root, a test that damages
    one on purpose must make it writable first."""
    folder = path.parent
    while True:  # every folder up to and including the version folder
        folder.chmod(0o755)
        if folder.name.isdigit():
            break
        folder = folder.parent
    if path.exists():
        path.chmod(0o644)
    return path


def flip_a_byte(path):
    writable(path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def artifacts_of(store):
    return sorted(str(p.parent.relative_to(store.root)) for p in store.root.glob("*/*/*/manifest.json"))


CONSUMERS = {
    "demonstrators": lambda s, t, p, a, e, pi: api.collect(s, demonstrators=t.ref, episodes=1, name="from-damaged"),
    "pool": lambda s, t, p, a, e, pi: api.annotate(s, pool=p.ref, alpha=0.3333, n_trajectories=6, name="from-damaged"),
    "annotation": lambda s, t, p, a, e, pi: api.occupancy(s, annotation=a.ref, name="from-damaged"),
    "alpha-estimate": lambda s, t, p, a, e, pi: api.train(s, annotation=a.ref, method="compiler-e",
                                                          alpha_estimate=e.ref, accept_flagged_alpha=True, steps=512,
                                                          name="from-damaged"),
    "policy": lambda s, t, p, a, e, pi: api.evaluate(s, pi, episodes=1),
}
DAMAGED = [("demonstrators", "tiers.parquet"), ("demonstrators", "policies/expert.pt"),
           ("pool", "trajectories.h5"), ("pool", "episodes.parquet"), ("annotation", "gamma.parquet"),
           ("annotation", "pairs.parquet"), ("alpha-estimate", "estimate.json"), ("policy", "policy.pt"),
           ("policy", "evaluation.json")]


FAULTS = ([(kind, relative, fault) for kind, relative in DAMAGED for fault in ("flip", "truncate", "delete")]
          + [(kind, "manifest.json", "edit") for kind in CONSUMERS])


@pytest.mark.parametrize("kind, relative, fault", FAULTS)
def test_a_stage_refuses_a_damaged_input_and_writes_nothing(copied, kind, relative, fault):
    store, trained, pool, annotation, estimate, policy = copied
    target = {"demonstrators": trained, "pool": pool, "annotation": annotation, "alpha-estimate": estimate,
              "policy": policy}[kind]
    path = writable(store.resolve(f"{kind}/{target.ref}").path / relative)
    if fault == "edit":  # a config value changed by hand, the manifest still valid JSON and schema
        manifest = json.loads(path.read_text())
        manifest["config"]["seed"] = manifest["config"].get("seed", 0) + 1
        path.write_text(json.dumps(manifest))
    elif fault == "flip":
        flip_a_byte(path)
    elif fault == "truncate":
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        path.unlink()
    before = artifacts_of(store)
    with pytest.raises(InputError) as error:
        CONSUMERS[kind](store, trained, pool, annotation, estimate, policy)
    message = str(error.value)
    assert f"{kind} {target.ref} is damaged" in message and "\n" not in message
    assert (relative in message) if fault != "edit" else ("were edited" in message)
    assert artifacts_of(store) == before and not any((store.root / ".tmp").iterdir())


def test_verify_follows_the_lineage_recomputes_fingerprints_and_lists_every_problem(copied):
    store, trained, pool, annotation, _, _ = copied
    assert store.verify(annotation) == []
    flip_a_byte(pool.path / "trajectories.h5")
    flip_a_byte(trained.path / "tiers.parquet")
    problems = store.verify(annotation)  # the child of a damaged pool is not "intact"
    assert any(p.startswith(f"pool/{pool.ref}: trajectories.h5") for p in problems)
    assert any(p.startswith(f"demonstrators/{trained.ref}: tiers.parquet") for p in problems)
    assert store.verify(annotation, deep=False) == []  # --shallow checks the artifact itself only
    # an edited config no longer gives the recorded fingerprint
    manifest_path = writable(annotation.path / "manifest.json")
    manifest = json.loads(manifest_path.read_text())
    manifest["config"]["alpha"] = 0.9
    manifest_path.write_text(json.dumps(manifest))
    edited = store.resolve(f"annotation/{annotation.ref}")
    shallow = store.verify(edited, deep=False)
    assert any("no longer give its fingerprint" in p for p in shallow)


def test_an_artifact_moved_by_hand_is_not_taken_for_another(copied):
    store, trained, pool, _, _, _ = copied
    moved = pool.path.parent / "7"
    writable(pool.path / "manifest.json")
    shutil.move(pool.path, moved)  # pool/P/1 -> pool/P/7
    at_seven = store.resolve(f"pool/{pool.name}@7")
    assert any("moved or copied by hand" in p for p in store.verify(at_seven))
    with pytest.raises(InputError, match=f"manifest is of pool {pool.name}@1"):
        api.annotate(store, pool=f"{pool.name}@7", alpha=0.3333, n_trajectories=6, name="from-moved")
    assert not store.root.joinpath("annotation", "from-moved").exists()
    under = store.root / "demonstrators" / pool.name / "1"  # and under another kind
    under.parent.mkdir(parents=True)
    shutil.move(moved, under)
    assert any("manifest is of pool" in p for p in store.verify(store.resolve(f"demonstrators/{pool.name}@1")))


def test_a_link_inside_an_artifact_is_refused(copied, tmp_path):
    store, trained, pool, annotation, _, _ = copied
    outside = tmp_path / "outside.parquet"
    episodes = writable(pool.path / "episodes.parquet")
    shutil.copy(episodes, outside)
    episodes.unlink()
    episodes.symlink_to(outside)  # same bytes, but they live outside the store
    with pytest.raises(InputError, match="symbolic link"):
        api.annotate(store, pool=pool.ref, alpha=0.3333, n_trajectories=6, name="from-link")
    assert any("symbolic link" in p for p in store.verify(pool))


def test_every_file_of_every_input_kind_is_checked(made, tmp_path):
    """Beyond the files each consumer reads: a byte flipped in any file of any artifact a
    stage builds on (checkpoints, curves, plots, logs included) stops that stage."""
    root, *refs = made
    kinds = (api.Demonstrators, api.Pool, api.Annotation, api.AlphaEstimate, api.Policy)
    originals = {kind.KIND: kind.resolve(Store(root), ref) for kind, ref in zip(kinds, refs)}
    checked = 0
    for kind_name, artifact in originals.items():
        for relative in artifact.manifest["files"]:
            copy_root = tmp_path / f"{kind_name}-{relative.replace('/', '-')}"
            shutil.copytree(root, copy_root)
            store = Store(copy_root)
            flip_a_byte(store.resolve(f"{kind_name}/{artifact.ref}").path / relative)
            inputs = [kind.of(store.resolve(f"{kind.KIND}/{ref}")) for kind, ref in zip(kinds, refs)]  # unchecked
            with pytest.raises(InputError, match=f"{kind_name} {artifact.ref} is damaged"):
                CONSUMERS[kind_name](store, *inputs)
            assert not any((copy_root / ".tmp").iterdir())
            shutil.rmtree(copy_root)
            checked += 1
    assert checked >= 20


def _with_file_size_limit(limit: int):
    """A child whose writes past ``limit`` bytes fail as on a full disk (EFBIG, the signal ignored)."""
    import resource
    import signal

    def limited():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return limited


def test_a_full_disk_is_one_line_and_leaves_nothing_half_written(copied):
    import subprocess
    import sys

    from test_cli import assert_bad_input

    store, trained, pool, annotation, _, _ = copied

    def vpil_limited(limit, *args):
        return subprocess.run([sys.executable, "-m", "vpil_cli", "--store", str(store.root), *args],
                              capture_output=True, text=True, timeout=300, preexec_fn=_with_file_size_limit(limit))

    before = artifacts_of(store)
    collected = vpil_limited(20_000, "collect", "--demonstrators", trained.ref, "--episodes", "3", "--name", "full")
    assert_bad_input(collected, "the disk is full")
    trained_run = vpil_limited(30_000, "train", "--annotation", annotation.ref, "--method", "gail", "--steps", "2048",
                               "--preset", "rl-zoo-hopper", "--eval-every", "2048", "--eval-episodes", "2",
                               "--checkpoint-every", "512", "--name", "full")
    assert_bad_input(trained_run, "the disk is full")
    assert artifacts_of(store) == before  # nothing committed
    assert not list((store.root / ".tmp").glob("*")) and not list(store.root.glob(".runs/*/*.partial"))
