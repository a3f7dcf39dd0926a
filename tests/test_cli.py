"""The command line as a user meets it: last line is the ref, bad input exits 2 in one line."""

import json
import os
import shutil
import subprocess
import sys

import pytest


def vpil(store, *args):
    """The CLI as a user starts it, a process of its own: for what needs one (its entry point, signals);
    the other tests call :func:`in_process`, which skips the interpreter's start (torch's import)."""
    command = [sys.executable, "-m", "vpil_cli", "--store", str(store), *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=300)


def assert_bad_input(result, *words):
    assert result.returncode == 2, result.stderr
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    for word in words:
        assert word in lines[0], lines[0]


def test_commands_on_a_real_store(pipeline):
    store, trained, pool = pipeline
    listing = vpil(store.root, "ls")
    assert listing.returncode == 0 and trained.ref in listing.stdout
    shown = in_process(store.root, "show", f"pool/{pool.ref}", "--json")
    assert json.loads(shown.stdout)["ref"] == pool.ref
    verified = in_process(store.root, "verify", f"pool/{pool.ref}")
    assert verified.returncode == 0 and "intact" in verified.stdout
    lineage = in_process(store.root, "lineage", f"pool/{pool.ref}")
    assert "demonstrators" in lineage.stdout and trained.ref in lineage.stdout
    table = in_process(store.root, "demonstrators", "show", trained.ref)
    assert table.returncode == 0 and "non-expert-1" in table.stdout and "±" in table.stdout


def test_inspect_mcap_pool_and_episode(pipeline):
    store, _, pool = pipeline
    log = in_process(store.root, "inspect", str(pool.path / "trajectories.mcap"))
    assert log.returncode == 0
    for key in ("library:", "messages:", "duration:", "/observation", "/action", "/episode"):
        assert key in log.stdout
    h5 = in_process(store.root, "inspect", str(pool.path / "trajectories.h5"), "--episode", "2")
    assert h5.returncode == 0 and "observations" in h5.stdout and "episode 2" in h5.stdout
    by_ref = in_process(store.root, "inspect", f"pool/{pool.ref}")
    assert by_ref.returncode == 0 and "returns per tier" in by_ref.stdout and "fingerprint" in by_ref.stdout


def test_collect_prints_ref_last(pipeline):
    store, trained, _ = pipeline
    result = in_process(store.root, "collect", "--demonstrators", f"demonstrators/{trained.ref}", "--episodes", "1",
                  "--name", "one-each")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "one-each@1"


@pytest.mark.parametrize("args, words", [
    (["demonstrators", "train", "--env", "NoSuchEnv-v9"], ["unknown env id"]),
    (["demonstrators", "train", "--env", "CartPole-v1"], ["Discrete action space", "Box"]),
    (["demonstrators", "train", "--env", "Hopper-v5", "--steps", "-10"], ["--steps must be positive"]),
    (["collect", "--demonstrators", "nothing@3"], ["unknown demonstrators"]),
    (["show", "Not A Ref"], ["malformed ref"]),
    (["inspect", "missing.mcap"], ["no such file"]),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, args, words):
    store = tmp_path / "store"
    assert_bad_input(in_process(store, *args), *words)  # the process's own exit: test_negative_episodes and others
    assert not any(p.name == "manifest.json" for p in store.rglob("*")) if store.exists() else True


def test_negative_episodes(pipeline):
    store, trained, _ = pipeline
    assert_bad_input(in_process(store.root, "collect", "--demonstrators", trained.ref, "--episodes", "-1"), "--episodes")


def test_truncated_files_are_bad_input(pipeline, tmp_path):
    _, _, pool = pipeline
    for name in ("trajectories.h5", "trajectories.mcap"):
        cut = tmp_path / name
        data = (pool.path / name).read_bytes()
        cut.write_bytes(data[: len(data) // 2])
        assert_bad_input(in_process(tmp_path / "s", "inspect", str(cut)), str(cut))


def in_process(store, *args):
    """The CLI in this process (no interpreter start), with the result shaped as :func:`vpil`'s."""
    from types import SimpleNamespace

    from click.testing import CliRunner

    from vpil_cli import commands  # noqa: F401  (registers the commands)
    from vpil_cli.main import cli, gather_variadic

    result = CliRunner().invoke(cli, gather_variadic(["--store", str(store), *map(str, args)]))  # as main() reads argv
    return SimpleNamespace(returncode=result.exit_code, stderr=result.stderr, stdout=result.stdout)


def test_inspect_does_not_trust_declared_sizes(pipeline, tmp_path):
    """A pool episode that declares 10**9 steps in sparse chunks, an MCAP record that declares
    3 GiB, and a FIFO: each one line and exit 2, never a MemoryError or a hang."""
    import struct

    import h5py
    import numpy as np

    _, _, pool = pipeline
    for steps, words in ((10**9 - 1, "is outside 0 to 10,000,000"), (5_000_000, "declares")):
        sparse = tmp_path / f"sparse-{steps}.h5"
        with h5py.File(sparse, "w") as file:
            group = file.create_group("episode_0")
            group.attrs["id"], group.attrs["total_steps"] = np.int64(0), np.int64(steps)
            for name, text in (("tier", b"expert"), ("demonstrator", b"x")):
                group.attrs.create(name, np.array(text, dtype=h5py.string_dtype("utf-8", len(text))))
            group.create_group("infos")
            for name, shape, dtype in (("observations", (steps + 1, 11), "f8"), ("actions", (steps, 3), "f4"),
                                       ("rewards", (steps,), "f8"), ("terminations", (steps,), "?"),
                                       ("truncations", (steps,), "?")):
                group.create_dataset(name, shape=shape, dtype=dtype, chunks=(1024, *shape[1:]))  # nothing written
        assert_bad_input(in_process(tmp_path / "s", "inspect", str(sparse), "--episode", "0"), words)
    data = bytearray((pool.path / "trajectories.mcap").read_bytes())
    footer = len(data) - 8 - 29  # the footer record: opcode, length, summary_start, summary_offset_start, crc
    summary_start = struct.unpack_from("<Q", data, footer + 9)[0]
    struct.pack_into("<Q", data, summary_start + 1, 3 << 30)  # the first summary record declares 3 GiB
    struct.pack_into("<I", data, footer + 25, 0)  # no summary CRC to give it away
    huge = tmp_path / "huge.mcap"
    huge.write_bytes(bytes(data))

    def small_memory():  # as on a machine with less memory than the record declares
        import resource
        resource.setrlimit(resource.RLIMIT_DATA, (2 << 30, 2 << 30))

    inspected = subprocess.run([sys.executable, "-m", "vpil_cli", "--store", str(tmp_path / "s"), "inspect", str(huge)],
                               capture_output=True, text=True, timeout=300, preexec_fn=small_memory)
    assert_bad_input(inspected, "corrupt MCAP", "declares")
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    assert_bad_input(in_process(tmp_path / "s", "inspect", str(fifo)), "not a regular file")


def test_corrupt_and_tampered_artifacts(pipeline, tmp_path):
    store, trained, _ = pipeline
    copy = tmp_path / "store"
    shutil.copytree(store.root, copy)
    target = copy / "demonstrators" / trained.name / str(trained.version)
    (target / "tiers.parquet").write_bytes(b"garbage")
    assert_bad_input(in_process(copy, "verify", f"demonstrators/{trained.ref}"), "failed verification")
    (target / "manifest.json").write_text("{")
    assert_bad_input(in_process(copy, "show", f"demonstrators/{trained.ref}"), "corrupt manifest")


def test_unwritable_store(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    result = in_process(blocker / "store", "demonstrators", "train", "--env", "InvertedPendulum-v5", "--steps", "100")
    assert_bad_input(result, "cannot write to store")
    assert result.stderr.startswith("error: ")  # no blank line (a progress bar's) before it


def test_annotate_cli_and_label_round_trip(pipeline, tmp_path):
    store, _, pool = pipeline
    made = in_process(store.root, "annotate", "--pool", pool.ref, "--alpha", "0.3333", "--n-trajectories", "6",
                "--name", "cli-ann")
    assert made.returncode == 0, made.stderr
    assert made.stdout.strip().splitlines()[-1] == "cli-ann@1"
    shown = in_process(store.root, "show", "cli-ann")
    assert "expert fraction" in shown.stdout and "expected" in shown.stdout
    exported = in_process(store.root, "annotate", "export-pairs", "--pool", pool.ref, "--n", "3")
    pairs = [json.loads(line) for line in exported.stdout.splitlines()]
    assert len(pairs) == 3 and all(set(p) == {"left", "right"} for p in pairs)
    labels = tmp_path / "labels.jsonl"
    labels.write_text("".join(json.dumps({**p, "verdict": "left"}) + "\n" for p in pairs))
    human = in_process(store.root, "annotate", "--pool", pool.ref, "--labels", str(labels), "--name", "cli-human")
    assert human.returncode == 0 and human.stdout.strip().splitlines()[-1] == "cli-human@1"


@pytest.mark.parametrize("args, words", [
    (["--alpha", "1"], ["α = 1"]),
    (["--alpha", "0.3", "--n-trajectories", "10"], ["pool too small"]),
    (["--alpha", "0.3", "--flip-rate", "-0.1"], ["--flip-rate"]),
    (["--labels", "missing.jsonl"], ["cannot read label file"]),
])
def test_annotate_bad_input(pipeline, args, words):
    store, _, pool = pipeline
    before = store.versions("annotation", "bad")
    assert_bad_input(in_process(store.root, "annotate", "--pool", pool.ref, "--name", "bad", *args), *words)
    assert store.versions("annotation", "bad") == before == []


def test_every_stage_prints_a_ref_that_show_accepts(pipeline, tmp_path):
    """Chained with default names, each stage's last line is a ref `vpil show` takes as it is."""
    store, trained, _ = pipeline
    copy = tmp_path / "store"
    shutil.copytree(store.root, copy)
    last = lambda result: result.stdout.strip().splitlines()[-1]  # noqa: E731
    pool = in_process(copy, "collect", "--demonstrators", trained.ref, "--episodes", "3")
    annotation = in_process(copy, "annotate", "--pool", last(pool), "--alpha", "0.3333", "--n-trajectories", "6")
    occupancy = in_process(copy, "occupancy", "--annotation", last(annotation))
    estimate = in_process(copy, "estimate-alpha", "--annotation", last(annotation), "--bootstrap", "5")
    policy = in_process(copy, "train", "--annotation", last(annotation), "--method", "bc", "--eval-episodes", "2")
    refs = [last(r) for r in (pool, annotation, occupancy, estimate, policy)]
    assert [ref.split("@")[0] for ref in refs] == ["tiny-pool", "tiny-annotation", "tiny-occupancy", "tiny-alpha",
                                                   "tiny-bc"]
    for ref in [trained.ref, *refs]:  # read in this process: what a stage printed is what show takes
        assert in_process(copy, "show", ref).returncode == 0, ref
    assert in_process(copy, "verify", refs[-1]).returncode == 0 and in_process(copy, "lineage", refs[-1]).returncode == 0
    # a name two kinds share is printed kind-qualified, and that is accepted too
    clash = in_process(copy, "collect", "--demonstrators", trained.ref, "--episodes", "1", "--name", trained.name)
    assert last(clash) == f"pool/{trained.name}@1"
    assert in_process(copy, "show", last(clash)).returncode == 0
