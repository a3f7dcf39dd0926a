"""The artifact store: versions, manifests, atomic commits, reuse, verify, lineage."""

import json
import signal
import subprocess
import sys
import textwrap

import pytest

import vpil_schemas
from vpil_data.artifacts import Store, parse_ref
from vpil_data.errors import InputError
from vpil_data.kinds import Pool
from vpil_data.stages.base import find_or_create


def write_file(text):
    def write(draft):
        (draft.path / "data.txt").write_text(text)
        draft.metrics["chars"] = len(text)

    return write


def test_create_writes_valid_manifest_with_hashes(store):
    artifact = store.create("pool", "p", {"a": 1}, [], write_file("hello"))
    assert artifact.ref == "p@1"
    manifest = json.loads((artifact.path / "manifest.json").read_text())
    vpil_schemas.validate("manifest", manifest)
    assert manifest["files"]["data.txt"]["size"] == 5
    assert manifest["metrics"] == {"chars": 5}
    assert manifest["config"] == {"a": 1}


def test_versions_increment_and_never_overwrite(store):
    first = store.create("pool", "p", {"a": 1}, [], write_file("one"))
    second = store.create("pool", "p", {"a": 1}, [], write_file("two"))
    assert (first.version, second.version) == (1, 2)
    assert (first.path / "data.txt").read_text() == "one"
    assert store.resolve("p").version == 2
    assert store.resolve("p@1").path == first.path


def test_failed_write_leaves_nothing(store):
    def boom(draft):
        (draft.path / "partial.bin").write_bytes(b"x" * 100)
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        store.create("pool", "p", {}, [], boom)
    assert store.list() == []
    assert not (store.root / "pool" / "p" / "1").exists()
    assert list((store.root / ".tmp").iterdir()) == []


def test_killed_process_leaves_no_artifact(tmp_path):
    root = tmp_path / "store"
    script = textwrap.dedent(f"""
        import time
        from vpil_data.artifacts import Store
        def write(draft):
            (draft.path / "big.bin").write_bytes(b"x" * 1000)
            print("writing", flush=True)
            time.sleep(60)
        Store({str(root)!r}).create("pool", "p", {{}}, [], write)
    """)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "writing"
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert Store(root).list() == []
    with pytest.raises(InputError, match="unknown"):
        Store(root).resolve("p")


def test_find_or_create_reuses_same_config_and_force_makes_new(store):
    first = find_or_create(store, Pool, "p", {"a": 1}, [], write_file("x"))
    again = find_or_create(store, Pool, "p", {"a": 1}, [], write_file("x"))
    other = find_or_create(store, Pool, "p", {"a": 2}, [], write_file("x"))
    forced = find_or_create(store, Pool, "p", {"a": 1}, [], write_file("x"), force=True)
    assert not first.reused and again.reused and again.artifact.ref == first.artifact.ref
    assert not other.reused and other.artifact.version == 2
    assert not forced.reused and forced.artifact.version == 3


def test_fingerprint_depends_on_inputs(store):
    parent_a = store.create("demonstrators", "d", {"x": 1}, [], write_file("a"))
    parent_b = store.create("demonstrators", "d", {"x": 1}, [], write_file("b"))
    assert Store.fingerprint("pool", {}, [parent_a]) != Store.fingerprint("pool", {}, [parent_b])


@pytest.mark.parametrize("ref", ["", "Bad Name", "p@x", "nokind/p", "p@1@2"])
def test_malformed_refs_rejected(ref):
    with pytest.raises(InputError, match="malformed ref"):
        parse_ref(ref)


def test_resolve_errors(store):
    store.create("pool", "same", {}, [], write_file("a"))
    store.create("annotation", "same", {}, [], write_file("b"))
    with pytest.raises(InputError, match="unknown pool 'nope'"):
        store.resolve("nope", "pool")
    with pytest.raises(InputError, match="ambiguous"):
        store.resolve("same")
    assert store.resolve("pool/same").kind == "pool"
    with pytest.raises(InputError, match="versions are"):
        store.resolve("same@7", "pool")
    with pytest.raises(InputError, match="is a pool ref"):
        store.resolve("pool/same", "annotation")


def test_verify_detects_tampering_and_extra_files(store):
    artifact = store.create("pool", "p", {}, [], write_file("hello"))
    assert store.verify(artifact) == []
    (artifact.path / "data.txt").write_text("jello")
    (artifact.path / "stray.txt").write_text("?")
    problems = store.verify(artifact)
    assert any("sha256 differs" in p for p in problems)
    assert any("unlisted file stray.txt" in p for p in problems)
    (artifact.path / "data.txt").unlink()
    assert any("data.txt is missing" in p for p in store.verify(artifact))


def test_verify_detects_changed_input(store):
    parent = store.create("demonstrators", "d", {}, [], write_file("a"))
    child = store.create("pool", "p", {}, [parent], write_file("b"))
    assert store.verify(child) == []
    manifest = json.loads((parent.path / "manifest.json").read_text())
    manifest["metrics"]["edited"] = True
    (parent.path / "manifest.json").write_text(json.dumps(manifest))
    assert any("manifest changed" in p for p in store.verify(child))


def test_corrupt_manifest_is_input_error(store):
    artifact = store.create("pool", "p", {}, [], write_file("a"))
    (artifact.path / "manifest.json").write_text("{not json")
    with pytest.raises(InputError, match="corrupt manifest"):
        store.resolve("p")


def test_lineage_walks_inputs(store):
    d = store.create("demonstrators", "d", {}, [], write_file("a"))
    p = store.create("pool", "p", {}, [d], write_file("b"))
    lineage = store.lineage(p)
    assert [(depth, a.kind, a.ref) for depth, a in lineage] == [(0, "pool", "p@1"), (1, "demonstrators", "d@1")]


def test_unwritable_store_is_input_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(InputError, match="cannot write to store"):
        Store(blocker / "store").create("pool", "p", {}, [], write_file("a"))


def test_store_root_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("VPIL_STORE", str(tmp_path / "env-store"))
    assert Store().root == tmp_path / "env-store"
    assert Store(tmp_path / "explicit").root == tmp_path / "explicit"


def test_invalid_name_rejected(store):
    with pytest.raises(InputError, match="invalid artifact name"):
        store.create("pool", "Bad Name", {}, [], write_file("a"))


def _copy_out(artifact, folder):
    """An artifact's folder as another store would hand it over (writable, outside this store)."""
    import shutil

    shutil.copytree(artifact.path, folder)
    for path in [folder, *folder.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)
    return folder


def test_adopt_places_an_artifact_as_it_is_and_checks_it_first(store, tmp_path):
    parent = store.create("pool", "p", {"a": 1}, [], write_file("one"))
    child = store.create("annotation", "c", {"b": 2}, [parent], write_file("two"))
    other = Store(tmp_path / "other")
    with pytest.raises(InputError, match="unknown pool"):  # its input is not there yet
        other.adopt(_copy_out(child, tmp_path / "child"))
    placed, new = other.adopt(_copy_out(parent, tmp_path / "parent"))
    assert new and placed.manifest_sha256 == parent.manifest_sha256 and not other.verify(placed)
    placed, new = other.adopt(tmp_path / "child")
    assert new and placed.ref == child.ref and not other.verify(placed)
    assert other.adopt(tmp_path / "child")[1] is False  # the same one again: nothing to do
    extra = _copy_out(child, tmp_path / "extra")
    (extra / "notes.txt").write_text("x")
    with pytest.raises(InputError, match="unlisted file notes.txt"):
        Store(tmp_path / "third").adopt(extra)
    edited = _copy_out(parent, tmp_path / "edited")
    manifest = json.loads((edited / "manifest.json").read_text())
    manifest["config"]["a"] = 2
    (edited / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(InputError, match="no longer give its fingerprint"):
        Store(tmp_path / "third").adopt(edited)
    changed = _copy_out(parent, tmp_path / "changed")
    (changed / "data.txt").write_text("eno")
    with pytest.raises(InputError, match="data.txt has changed"):
        Store(tmp_path / "third").adopt(changed)
    assert not (tmp_path / "third" / "pool").exists()
    clash = Store(tmp_path / "clash")
    clash.create("pool", "p", {"a": 9}, [], write_file("nine"))
    with pytest.raises(InputError, match="never overwritten"):
        clash.adopt(tmp_path / "parent")
    assert (clash.resolve("pool/p@1").path / "data.txt").read_text() == "nine"
