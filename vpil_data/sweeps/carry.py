"""Carry a sweep's results from one store to another without its pools (``vpil pack``, ``vpil unpack``).

A pack is a folder laid out as a store: ``<kind>/<name>/<version>/`` for every artifact a
sweep's finished tasks made and everything they were made from, ``sweeps/<name>/`` with the
sweep's spec and journal, and ``pack.json`` (``schemas/pack.schema.json``). A pool, the one
large kind (some 30 MB a task against 0.1 MB for a policy), travels as its manifest alone:
unpacking collects it again from its demonstrators and config, which is seeded and
deterministic on the same physics, and places it only where every file comes out byte for
byte as its manifest records, so every artifact made from it elsewhere verifies here. The
demonstrators vpil ships are not packed. Packing into an existing pack adds what it lacks
(an artifact it holds already must be the same one), so a pack can grow across machines:
unpack, run more of the sweep, pack again.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import jsonschema

import vpil_schemas
from vpil_data import api, builtin
from vpil_data.artifacts.store import (KINDS, MANIFEST, Artifact, Store, file_problem, fingerprint_matches,
                                       read_manifest)
from vpil_data.errors import InputError
from vpil_data.api import CollectConfig, McapScene
from vpil_data.stages.base import Progress
from vpil_data.sweeps.runner import Journal, lookup
from vpil_data.sweeps.spec import SweepSpec, check_name

INDEX = "pack.json"
REBUILT = ("pool",)
"""Kinds packed as their manifest alone and collected again on unpacking."""
KIND_OF_STAGE = {"demonstrators": "demonstrators", "pool": "pool", "annotation": "annotation",
                 "estimate": "alpha-estimate", "train": "policy"}


@dataclass
class Carried:
    """What :func:`pack` or :func:`unpack` did: artifacts placed now, ones already there, pools collected again."""

    placed: list[str] = field(default_factory=list)
    present: list[str] = field(default_factory=list)
    rebuilt: list[str] = field(default_factory=list)
    journal_lines: int = 0
    amended: list[str] = field(default_factory=list)
    """Sweeps whose spec at the destination was replaced by an amendment of it (:func:`~vpil_data.sweeps.runner.check_amendment`)."""


def pack(store: Store, sweep: str, folder: Path) -> Carried:
    """Add sweep ``sweep``'s finished artifacts (and their inputs) to the pack ``folder``.

    Raises:
        InputError: no such sweep, a damaged artifact, or a pack that holds another artifact
            (or another spec of the sweep) where this one would go.
    """
    check_name(sweep)
    folder = Path(folder)
    store.refuse_output_inside(folder, "the pack")
    journal = Journal(store, sweep)
    spec = journal.spec()
    tasks, outcomes = lookup(spec, store, journal)
    artifacts: dict[tuple[str, str], Artifact] = {}
    for task in tasks:
        outcome = outcomes[task.key]
        if outcome.status != "done":
            continue
        for ref in outcome.refs.values():
            for _, artifact in store.lineage(store.resolve(ref, KIND_OF_STAGE[task.stage])):
                if not artifact.path.is_relative_to(builtin.ROOT):
                    artifacts[(artifact.kind, artifact.ref)] = artifact
    problems = [f"{a.kind}/{a.ref}: {p}" for a in artifacts.values() for p in store.verify(a, deep=False)]
    if problems:
        raise InputError(f"{problems[0]}: nothing was packed (vpil verify lists every problem)")
    index = _read_index(folder) if (folder / INDEX).exists() else {"format": "vpil-pack", "schema_version": 1,
                                                                   "rebuilt": list(REBUILT), "sweeps": []}
    carried = Carried()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        for artifact in artifacts.values():
            placed = _pack_one(artifact, folder)
            (carried.placed if placed else carried.present).append(f"{artifact.kind}/{artifact.ref}")
        _merge_journal(journal, Journal(Store(folder), sweep), spec, store, carried)
        if sweep not in index["sweeps"]:
            index["sweeps"].append(sweep)
            _write_atomically(folder / INDEX, json.dumps(index, indent=1) + "\n")
    except OSError as error:
        raise InputError(f"cannot write the pack {folder}: {error.strerror}") from None
    return carried


def unpack(store: Store, folder: Path, progress: Progress | None = None) -> Carried:
    """Place every artifact of the pack ``folder`` in ``store`` (pools collected again and
    compared byte for byte), and its sweeps' specs and journal lines.

    Every packed file is checked against its manifest before anything is written.

    Raises:
        InputError: a damaged pack, a pool that comes out otherwise here (other physics), or a
            store that holds another artifact at a packed one's version.
    """
    folder = Path(folder)
    index = _read_index(folder)
    packed = _packed(folder, index)
    carried = Carried()
    left = dict(packed)
    inputs = {key: [(e["kind"], e["ref"]) for e in _manifest(path)["inputs"]] for key, path in packed.items()}
    while left:
        ready = [key for key in left if not any(parent in left for parent in inputs[key])]
        if not ready:
            raise InputError(f"the pack {folder} has artifacts whose inputs form a loop: it is damaged")
        for key in sorted(ready, key=lambda k: KINDS.index(k[0])):
            path = left.pop(key)
            if key[0] in index["rebuilt"]:
                placed = _rebuild(store, path, progress)
                if placed:
                    carried.rebuilt.append(f"{key[0]}/{key[1]}")
            else:
                _, placed = store.adopt(path)
            (carried.placed if placed else carried.present).append(f"{key[0]}/{key[1]}")
    for sweep in index["sweeps"]:
        source = Journal(Store(folder), sweep)
        _merge_journal(source, Journal(store, sweep), source.spec(), store, carried)
    return carried


def _merge_journal(source: Journal, target: Journal, spec: SweepSpec, store: Store, carried: Carried) -> None:
    """Append to ``target`` the lines of ``source`` it lacks, after recording ``spec`` there; another
    spec under the name there takes ``spec`` as its amendment (made at the source with ``vpil sweep
    --amend``), judged on ``store``, the one that holds every artifact of both (the source when
    packing, the destination when unpacking)."""
    amended = target.spec_path.exists() and not target.spec().same_grid(spec)
    target.start(spec, amend_on=store)
    if amended:
        carried.amended.append(spec.name)
    held = {_line(entry) for entry in target.entries()}
    added = [entry for entry in source.entries() if _line(entry) not in held]
    for entry in added:
        target.append(entry)
    carried.journal_lines += len(added)


def _pack_one(artifact: Artifact, folder: Path) -> bool:
    """Copy one artifact into the pack (a rebuilt kind: its manifest alone); ``False`` if there already."""
    target = folder / artifact.kind / artifact.name / str(artifact.version)
    manifest = (artifact.path / MANIFEST).read_bytes()
    if target.exists():
        if (target / MANIFEST).read_bytes() != manifest:
            raise InputError(f"the pack {folder} holds another {artifact.kind} {artifact.ref}: "
                             "pack into a new folder, or from the store it was packed from")
        return False
    staging = Path(tempfile.mkdtemp(prefix=".packing-", dir=_mkdir(target.parent)))
    try:
        staging.chmod(0o755)  # mkdtemp's 0700 would keep the pack from others who read it
        (staging / MANIFEST).write_bytes(manifest)
        if artifact.kind not in REBUILT:
            for relative in artifact.manifest["files"]:
                (staging / relative).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(artifact.path / relative, staging / relative)
        os.rename(staging, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return True


def _rebuild(store: Store, packed: Path, progress: Progress | None) -> bool:
    """Collect a packed pool again and place it with its packed manifest; ``False`` if the store holds it."""
    manifest = _manifest(packed)
    what = f"pool {manifest['ref']}"
    try:
        held = store.resolve(manifest["ref"], "pool")
    except InputError:
        held = None
    if held is not None:
        store.adopt(packed, files_from=held.path)  # the same one, or the one-line refusal
        return False
    config = _collect_config(manifest["config"])
    scratch = Store(store.root / ".tmp" / f"pool-rebuild-{os.getpid()}-{uuid.uuid4().hex[:8]}", store.command)
    try:
        for entry in manifest["inputs"]:  # the scratch store sees the inputs this store holds
            source = store.resolve(entry["ref"], entry["kind"])
            if not source.path.is_relative_to(builtin.ROOT):
                scratch.adopt(source.path)
        rebuilt = api.run(config, scratch, progress).artifact
        if rebuilt.manifest["fingerprint"] != manifest["fingerprint"]:
            raise InputError(f"{what}: its config and inputs give another pool here (fingerprint "
                             f"{rebuilt.manifest['fingerprint'][:12]}, packed {manifest['fingerprint'][:12]})")
        for relative, record in sorted(manifest["files"].items()):
            if file_problem(rebuilt.path / relative, record, rebuilt.path):
                ours = rebuilt.manifest["environment"]
                theirs = manifest["environment"]
                differ = ", ".join(f"{k} {ours.get(k)} here, {v} there" for k, v in sorted(theirs.items())
                                   if ours.get(k) != v) or "the same package versions"
                raise InputError(f"{what} collected here differs from the packed one ({relative}; {differ}): "
                                 "unpack it where it was made, or pack the pool's files with it")
        store.adopt(packed, files_from=rebuilt.path)
    finally:
        shutil.rmtree(scratch.root, ignore_errors=True)
    return True


def _collect_config(recorded: dict[str, Any]) -> CollectConfig:
    """The collect config a pool's manifest records (its derived entries, env_id and env_kwargs, left out)."""
    settings = {f.name: recorded[f.name] for f in fields(CollectConfig) if f.name in recorded}
    if "mcap_scene" in settings:
        settings["mcap_scene"] = McapScene(**settings["mcap_scene"])
    return CollectConfig(**settings)


def _packed(folder: Path, index: dict[str, Any]) -> dict[tuple[str, str], Path]:
    """Every artifact folder of the pack, by (kind, ref), each checked against its manifest."""
    found: dict[tuple[str, str], Path] = {}
    for kind in KINDS:
        for path in sorted((folder / kind).glob("*/*")):
            if path.name.startswith("."):
                continue  # a folder a killed pack left
            manifest = _manifest(path)
            what = f"{kind}/{path.parent.name}/{path.name} in the pack {folder}"
            if (manifest["kind"], manifest["name"], str(manifest["version"])) != (kind, path.parent.name, path.name):
                raise InputError(f"{what}: its manifest is of {manifest['kind']} {manifest['ref']}")
            if not fingerprint_matches(manifest):
                raise InputError(f"{what}: the manifest's config or inputs were edited")
            if kind not in index["rebuilt"]:
                for relative, record in sorted(manifest["files"].items()):
                    problem = file_problem(path / relative, record, path)
                    if problem:
                        raise InputError(f"{what}: {relative} {problem}; nothing was unpacked")
            found[(kind, manifest["ref"])] = path
    return found


def _manifest(path: Path) -> dict[str, Any]:
    return read_manifest(path, "the pack is damaged")


def _read_index(folder: Path) -> dict[str, Any]:
    try:
        index = json.loads((folder / INDEX).read_text())
        vpil_schemas.validate("pack", index)
    except FileNotFoundError:
        raise InputError(f"{folder} is not a pack: it has no {INDEX} (vpil pack SWEEP FOLDER makes one)") from None
    except (ValueError, jsonschema.ValidationError) as error:
        raise InputError(f"{folder / INDEX} is damaged: {str(error).splitlines()[0]}") from None
    for sweep in index["sweeps"]:
        check_name(sweep)
    return index


def _line(entry: dict[str, Any]) -> str:
    return json.dumps(entry, sort_keys=True, ensure_ascii=False)


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


def _write_atomically(path: Path, text: str) -> None:
    staged = path.with_name(f".{path.name}.{os.getpid()}")
    staged.write_text(text)
    os.replace(staged, path)
