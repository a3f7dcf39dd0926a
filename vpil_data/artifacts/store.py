"""A folder of immutable, versioned artifacts.

Layout: ``<root>/<kind>/<name>/<version>/`` holds ``manifest.json`` and the data files.
A stage writes into a :class:`Draft` under ``<root>/.tmp/`` and the draft is renamed into
place only after every file is hashed and the manifest validates, so a stage that fails
or is killed leaves no half artifact; an existing version is never overwritten.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import shutil
import socket
import tempfile
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterator

import jsonschema

import vpil_schemas
from vpil_data import __version__
from vpil_data import builtin
from vpil_data.artifacts.hashing import canonical_json, sha256_file, sha256_json, strict_json
from vpil_data.errors import InputError

KINDS = ("demonstrators", "pool", "annotation", "occupancy", "alpha-estimate", "policy")
MANIFEST = "manifest.json"
MAX_NAME = 100
_NAME = re.compile(rf"[a-z0-9][a-z0-9._-]{{0,{MAX_NAME - 1}}}")  # used with fullmatch: no trailing newline
# Drafts and staging folders carry their owner, host+pid: on a store shared by several hosts
# (a Ray cluster's) a process can tell only its own host's dead drafts.
_DRAFT = re.compile(r"^(?:[a-z-]+-.*-|\.)(?:(?P<host>[A-Za-z0-9-]+)\+)?(?P<pid>\d+)-[^/]*$")
_HOST = re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname()) or "host"
_REF = re.compile(r"^(?:(?P<kind>[a-z-]+)/)?(?P<name>[a-z0-9][a-z0-9._-]*)(?:@(?P<version>\d+))?$")


def parse_ref(ref: str) -> tuple[str | None, str, int | None]:
    """Split ``[kind/]name[@version]`` into its parts; raise :class:`InputError` if malformed.

    ``builtin/NAME`` is the shipped artifact ``builtin-NAME`` (:mod:`vpil_data.builtin`).
    """
    match = _REF.match(ref.strip())
    if match and match["kind"] == "builtin":
        return None, builtin.PREFIX + match["name"], int(match["version"]) if match["version"] else None
    if not match or (match["kind"] and match["kind"] not in KINDS):
        raise InputError(f"malformed ref {ref!r}: expected [kind/]name[@version], e.g. hopper-v5-ppo@1")
    version = int(match["version"]) if match["version"] else None
    return match["kind"], match["name"], version


def slug(text: str) -> str:
    """A valid artifact name made from any text (``Hopper-v5`` -> ``hopper-v5``)."""
    name = re.sub(r"[^a-z0-9._-]+", "-", text.lower()).strip("-._")
    return name or "artifact"


@dataclass(frozen=True)
class Artifact:
    """A committed artifact: read-only folder plus its parsed manifest."""

    kind: str
    name: str
    version: int
    path: Path
    manifest: dict[str, Any]

    @property
    def ref(self) -> str:
        return f"{self.name}@{self.version}"

    @property
    def config(self) -> dict[str, Any]:
        return self.manifest["config"]

    @property
    def metrics(self) -> dict[str, Any]:
        return self.manifest["metrics"]

    def file(self, relative: str) -> Path:
        """Path of a data file listed in the manifest, checked against it before anything reads it.

        The file must have the size and sha256 its manifest records (hashed once per process
        while it stays unchanged on disk: ~20 ms for a 300-episode Hopper pool), and be a
        plain file, not a link; otherwise a one-line :class:`InputError` names the artifact
        and the file, so no stage computes on damaged data.
        """
        record = self.manifest["files"].get(relative)
        if record is None:
            raise InputError(f"{self.kind} {self.ref} has no file {relative!r}")
        path = self.path / relative
        problem = file_problem(path, record, self.path)
        if problem:
            raise InputError(f"{self.kind} {self.ref} is damaged: {relative} {problem}; nothing was computed from it "
                             f"(vpil verify {self.kind}/{self.ref} lists every problem)")
        return path

    @property
    def manifest_sha256(self) -> str:
        return sha256_file(self.path / MANIFEST)


_CHECKED: dict[tuple[str, int, int], str] = {}
"""(path, size, mtime) -> sha256 of files already hashed in this process."""


def file_problem(path: Path, record: dict[str, Any], artifact_root: Path) -> str | None:
    """What is wrong with one of an artifact's files against its manifest record, or None."""
    for part in [path, *path.parents]:
        if part == artifact_root:
            break
        if part.is_symlink():
            return "is a symbolic link (an artifact holds its own files)"
    if not path.is_file():
        return "is missing"
    stat = path.stat()
    if stat.st_size != record["size"]:
        return f"has size {stat.st_size}, its manifest says {record['size']}"
    key = (str(path), stat.st_size, stat.st_mtime_ns)
    if key not in _CHECKED:
        _CHECKED[key] = sha256_file(path)
    if _CHECKED[key] != record["sha256"]:
        del _CHECKED[key]
        return "has changed: its sha256 differs from the manifest"
    return None


_FULL = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
_FULL_WORDS = ("No space left", "Disk quota", "File too large", "file write failed", "errno = 28", "errno = 27",
               "unexpected pos", "PytorchStreamWriter failed")  # torch's words for a short write


def out_of_space(error: BaseException, where: Path) -> bool:
    """Whether ``error`` (an OSError, or the RuntimeError that h5py or torch make of one) means the
    disk (or a quota, or a file-size limit) was full while writing under ``where``."""
    if isinstance(error, OSError) and error.errno in _FULL:
        return True
    if isinstance(error, (OSError, RuntimeError)) and any(w in str(error) for w in _FULL_WORDS):
        return True
    try:
        return os.statvfs(where).f_bavail == 0
    except OSError:
        return False


def full_disk_error(where: Path) -> InputError:
    """The one line a write that ran out of space ends in."""
    return InputError(f"cannot write to {where}: the disk is full (or a quota or file-size limit was reached); "
                      "nothing was committed: free some space and run it again")


def place_problem(artifact: Artifact) -> str | None:
    """What is wrong with where an artifact lies against what its manifest says it is, or None: a
    version folder moved or copied by hand (``pool/P/1`` to ``pool/P/7``, or under another kind)
    would otherwise be taken for the artifact its new place names."""
    said = (artifact.manifest["kind"], artifact.manifest["name"], artifact.manifest["version"])
    if said != (artifact.kind, artifact.name, artifact.version):
        return (f"lies at {artifact.kind}/{artifact.name}/{artifact.version} but its manifest is of "
                f"{said[0]} {said[1]}@{said[2]}: it was moved or copied by hand")
    return None


class Draft:
    """An artifact being written. Write files under :attr:`path`, set :attr:`metrics`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.metrics: dict[str, Any] = {}


class NotInStore(LookupError):
    """A lookup-only store was asked for an artifact it does not hold (:meth:`Store.lookup_only`)."""


class Store:
    """The artifact store rooted at a folder (``--store``, ``$VPIL_STORE`` or ``./vpil-store``)."""

    def __init__(self, root: str | os.PathLike[str] | None = None, command: str | None = None) -> None:
        self.root = Path(root or os.environ.get("VPIL_STORE") or "vpil-store").absolute()
        self.command = command  # the command line recorded in what this store writes (None: from Python)
        self.looking_only = False

    def lookup_only(self) -> "Store":
        """This store for finding, not making: a stage run on it returns the artifact its config
        and inputs made before, and raises :class:`NotInStore` (before any work) where there
        is none. It takes no locks and writes nothing, so it never waits on a running stage.
        What ``vpil sweep --dry-run`` and ``vpil report`` see the store through."""
        lookup = Store(self.root, self.command)
        lookup.looking_only = True
        return lookup

    # -- reading -----------------------------------------------------------------------

    def _load(self, kind: str, name: str, version: int) -> Artifact:
        path = self._folder(kind, name) / str(version)
        try:
            manifest = json.loads((path / MANIFEST).read_text())
            vpil_schemas.validate("manifest", manifest)
        except FileNotFoundError:
            raise InputError(f"{kind} {name}@{version} has no manifest at {path}") from None
        except (json.JSONDecodeError, jsonschema.ValidationError) as error:
            first_line = str(error).splitlines()[0]
            raise InputError(f"corrupt manifest in {path}: {first_line}") from None
        return Artifact(kind, name, version, path, manifest)

    def _folder(self, kind: str, name: str) -> Path:
        """Where ``kind/name``'s versions live: in the store, else (for a ``builtin-`` name the
        store does not hold) among the artifacts shipped with vpil."""
        own = self.root / kind / name
        if name.startswith(builtin.PREFIX) and not own.is_dir():
            return builtin.ROOT / kind / name
        return own

    def versions(self, kind: str, name: str) -> list[int]:
        folder = self._folder(kind, name)
        if not folder.is_dir():
            return []
        return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit())

    def resolve(self, ref: str, kind: str | None = None) -> Artifact:
        """Find the artifact ``ref`` names (newest version when none is given).

        ``kind`` narrows the search; without it every kind is searched and a name that
        exists under two kinds must be written ``kind/name``.
        """
        ref_kind, name, version = parse_ref(ref)
        if ref_kind and kind and ref_kind != kind:
            raise InputError(f"{ref!r} is a {ref_kind} ref, but a {kind} is needed here")
        kinds = [ref_kind or kind] if (ref_kind or kind) else [k for k in KINDS if self.versions(k, name)]
        found = [(k, self.versions(k, name)) for k in kinds]
        found = [(k, v) for k, v in found if v]
        wanted = kind or ref_kind or "artifact"
        if not found:
            raise InputError(f"unknown {wanted} {ref!r} in store {self.root}")
        if len(found) > 1:
            raise InputError(f"{ref!r} is ambiguous: write one of " + ", ".join(f"{k}/{name}" for k, _ in found))
        found_kind, available = found[0]
        if version is None:
            version = available[-1]
        elif version not in available:
            raise InputError(f"unknown {wanted} {name}@{version}: versions are {available}")
        return self._load(found_kind, name, version)

    def refuse_output_inside(self, path: str | os.PathLike[str], what: str) -> None:
        """An output written outside the store's control must not land inside it: committed
        artifacts never change, and drafts are the store's own."""
        target, root = Path(path).absolute().resolve(), self.root.resolve()
        if target == root or root in target.parents:
            raise InputError(f"{what} {path} is inside the store {self.root}: write it somewhere else")

    def display_ref(self, artifact: Artifact) -> str:
        """The shortest ref every command accepts as it is: ``name@version``, or
        ``kind/name@version`` where another kind holds the same name."""
        shared = any(self.versions(k, artifact.name) for k in KINDS if k != artifact.kind)
        return f"{artifact.kind}/{artifact.ref}" if shared else artifact.ref

    def list(self, kind: str | None = None, broken: list[str] | None = None, shipped: bool = False) -> list[Artifact]:
        """Every artifact (of ``kind``) in the store; with ``shipped``, also those shipped with
        vpil that the store does not shadow. With ``broken``, an artifact whose manifest cannot
        be read is described there and left out instead of failing the whole listing."""
        result = []
        roots = (self.root, builtin.ROOT) if shipped else (self.root,)
        for k in [kind] if kind else KINDS:
            names = {p.name for root in roots if (root / k).is_dir() for p in (root / k).iterdir()
                     if p.is_dir() and (root == self.root or p.name.startswith(builtin.PREFIX))}
            for name in sorted(names):
                for version in self.versions(k, name):
                    try:
                        result.append(self._load(k, name, version))
                    except InputError as error:
                        if broken is None:
                            raise
                        broken.append(str(error))
        return result

    def find_fingerprint(self, kind: str, name: str, fingerprint: str) -> Artifact | None:
        """The newest version of ``kind/name`` a stage made from the same config and inputs."""
        for version in reversed(self.versions(kind, name)):
            artifact = self._load(kind, name, version)
            if artifact.manifest["fingerprint"] == fingerprint:
                return artifact
        return None

    def verify(self, artifact: Artifact, deep: bool = True, checked: set[tuple[str, str]] | None = None) -> list[str]:
        """Every problem of an artifact, one line each (empty when intact).

        Re-hashes every file against the manifest, looks for unlisted files and links,
        recomputes the fingerprint from the manifest's config and inputs (an edited config
        no longer matches it), checks each input's manifest is the one used and, with
        ``deep``, does all of that for every input down the lineage. Problems of an input
        start with its kind and ref. ``checked`` receives the (kind, ref) of every artifact
        looked at, each once however many paths lead to it.
        """
        problems: list[str] = []
        seen: set[tuple[str, str]] = set() if checked is None else checked
        self._verify(artifact, deep, problems, seen, prefix="")
        return problems

    def _verify(self, artifact: Artifact, deep: bool, problems: list[str], seen: set, prefix: str) -> None:
        seen.add((artifact.kind, artifact.ref))
        manifest = artifact.manifest
        misplaced = place_problem(artifact)
        if misplaced:
            problems.append(f"{prefix}the artifact {misplaced}")
        for relative, record in sorted(manifest["files"].items()):
            problem = file_problem(artifact.path / relative, record, artifact.path)
            if problem:
                problems.append(f"{prefix}{relative} {problem}")
        for path in sorted(artifact.path.rglob("*")):
            relative = str(path.relative_to(artifact.path))
            if path.is_symlink() and relative not in manifest["files"]:
                problems.append(f"{prefix}{relative} is a symbolic link (an artifact holds its own files)")
            elif path.is_file() and relative not in manifest["files"] and relative != MANIFEST:
                problems.append(f"{prefix}unlisted file {relative}")
        if not fingerprint_matches(manifest):
            problems.append(f"{prefix}the manifest's config or inputs were edited: they no longer give its fingerprint")
        for entry in manifest["inputs"]:
            where = f"{prefix}input {entry['kind']}/{entry['ref']}"
            try:
                parent = self.resolve(entry["ref"], entry["kind"])
            except InputError as error:
                problems.append(f"{where}: {error}")
                continue
            if parent.manifest_sha256 != entry["manifest_sha256"]:
                problems.append(f"{where}: its manifest changed after this artifact was made from it")
            if deep and (parent.kind, parent.ref) not in seen:
                self._verify(parent, deep, problems, seen, prefix=f"{parent.kind}/{parent.ref}: ")

    def lineage(self, artifact: Artifact) -> list[tuple[int, Artifact]]:
        """The artifact and its inputs, depth first, each with its depth."""
        result = [(0, artifact)]
        for entry in artifact.manifest["inputs"]:
            parent = self.resolve(entry["ref"], entry["kind"])
            result.extend((depth + 1, a) for depth, a in self.lineage(parent))
        return result

    # -- writing -----------------------------------------------------------------------

    @contextlib.contextmanager
    def writing(self, fingerprint: str) -> Iterator[None]:
        """Hold the lock of one fingerprint: two stages with the same config and inputs run one
        after the other, so the second finds the first one's artifact instead of computing it
        again (and they never share a checkpoint). The lock is the kernel's (``flock``), so a
        killed holder releases it."""
        if self.looking_only:
            yield
            return
        locks = self.root / ".locks"
        try:
            locks.mkdir(parents=True, exist_ok=True)
            handle = open(locks / f"{fingerprint[:32]}.lock", "a+")
        except OSError as error:
            raise InputError(f"cannot write to store {self.root}: {error.strerror}") from None
        with handle:
            fcntl.flock(handle, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(handle, fcntl.LOCK_UN)

    def stale_drafts(self) -> list[Path]:
        """Draft and staging folders whose writing process is gone (killed before it could
        clean up): never an artifact, and safe to remove. A live writer's drafts are kept."""
        candidates = list((self.root / ".tmp").glob("*")) + list(self.root.glob("*/*/.*"))
        stale = []
        for path in candidates:
            match = _DRAFT.match(path.name)
            if not (path.is_dir() and match):
                continue
            held = _writer_holds(path)  # the writer's lock: seen across PID namespaces, unlike its pid
            if held is None:  # a staging folder, or a draft of a version before the locks
                held = match["host"] not in (None, _HOST) or process_alive(int(match["pid"]))
            if not held:
                stale.append(path)
        return sorted(stale)

    def remove_stale_drafts(self) -> list[Path]:
        """Remove :meth:`stale_drafts`; return what was removed (``vpil gc``, and before every write)."""
        removed = self.stale_drafts()
        for path in removed:
            shutil.rmtree(path, ignore_errors=True)
            _draft_lock(path).unlink(missing_ok=True)
        return removed

    @staticmethod
    def fingerprint(kind: str, config: dict[str, Any], inputs: list[Artifact]) -> str:
        """sha256 of the kind, the config and the inputs' manifest hashes (what ``verify`` recomputes)."""
        return _fingerprint(kind, config, [a.manifest_sha256 for a in inputs])

    def create(
        self,
        kind: str,
        name: str,
        config: dict[str, Any],
        inputs: list[Artifact],
        write: Callable[[Draft], None],
        environment: dict[str, str] | None = None,
    ) -> Artifact:
        """Run ``write(draft)`` in a fresh temporary folder, then commit the result.

        The new artifact gets the next free version of ``kind/name``. If ``write`` raises
        (or the process dies) the temporary folder is removed and nothing is committed.
        """
        if kind not in KINDS:
            raise ValueError(f"unknown artifact kind {kind!r}")
        if self.looking_only:
            raise NotInStore(f"{kind} {name}: not in the store")
        if not _NAME.fullmatch(name):
            raise InputError(f"invalid artifact name {name!r}: use up to {MAX_NAME} lower-case letters, digits, "
                             "'.', '_' and '-', starting with a letter or digit")
        canonical_json(config)  # fail early on a config that cannot be serialised
        tmp_root = self.root / ".tmp"
        try:
            tmp_root.mkdir(parents=True, exist_ok=True)
            self.remove_stale_drafts()
            draft_dir = Path(tempfile.mkdtemp(prefix=f"{kind}-{name}-{_HOST}+{os.getpid()}-", dir=tmp_root))
            holder = open(_draft_lock(draft_dir), "a+")
            fcntl.flock(holder, fcntl.LOCK_EX)  # held while the draft lives: gc sees a live writer by it
        except OSError as error:
            raise InputError(f"cannot write to store {self.root}: {error.strerror}") from None
        try:
            draft = Draft(draft_dir)
            try:
                write(draft)
                files = {
                    str(p.relative_to(draft_dir)): {"size": p.stat().st_size, "sha256": sha256_file(p)}
                    for p in sorted(draft_dir.rglob("*"))
                    if p.is_file()
                }
                return self._commit(kind, name, config, inputs, draft, files, environment or {})
            except (OSError, RuntimeError) as error:
                if out_of_space(error, draft_dir):
                    raise full_disk_error(self.root) from None
                raise
        finally:
            shutil.rmtree(draft_dir, ignore_errors=True)
            _draft_lock(draft_dir).unlink(missing_ok=True)
            holder.close()

    def adopt(self, source: Path, files_from: Path | None = None) -> tuple[Artifact, bool]:
        """Place an artifact made in another store, as it is: the same kind, name, version and
        manifest (so what was made from it elsewhere still names it, and still verifies).

        ``source`` holds its ``manifest.json``; its files are read from ``files_from`` (default
        ``source``). Everything is checked before anything is written: the manifest against
        the schema and its fingerprint, every file against its record (no file unlisted), and
        every input present here with the manifest it was made from. Return the artifact and
        whether it was placed now (``False``: this store held the same one already).

        Raises:
            InputError: any of the checks fails, or this store holds another artifact at that
                version (a version is never overwritten).
        """
        if self.looking_only:
            raise NotInStore(f"{source}: not in the store")
        files_from = files_from or source
        manifest = read_manifest(source, "not an artifact")
        kind, name, version = manifest["kind"], manifest["name"], manifest["version"]
        what = f"{kind} {name}@{version} (from {source})"
        if kind not in KINDS or not _NAME.fullmatch(name):
            raise InputError(f"{what}: not a kind and name this store holds")
        if not fingerprint_matches(manifest):
            raise InputError(f"{what}: the manifest's config or inputs were edited: they no longer give its fingerprint")
        for relative, record in sorted(manifest["files"].items()):
            problem = file_problem(files_from / relative, record, files_from)
            if problem:
                raise InputError(f"{what}: {relative} {problem}")
        unlisted = [str(p.relative_to(files_from)) for p in sorted(files_from.rglob("*"))
                    if (p.is_file() or p.is_symlink()) and str(p.relative_to(files_from)) not in manifest["files"]
                    and str(p.relative_to(files_from)) != MANIFEST]
        if unlisted:
            raise InputError(f"{what}: unlisted file {unlisted[0]}")
        for entry in manifest["inputs"]:
            parent = self.resolve(entry["ref"], entry["kind"])
            if parent.manifest_sha256 != entry["manifest_sha256"]:
                raise InputError(f"{what}: its input {entry['kind']}/{entry['ref']} in this store is another "
                                 "artifact than the one it was made from")
        wanted = sha256_file(source / MANIFEST)
        target = self.root / kind / name / str(version)
        if (target / MANIFEST).exists():
            held = self._load(kind, name, version)
            if held.manifest_sha256 != wanted:
                raise InputError(f"{what}: this store holds another {kind} {name}@{version}; a version is never "
                                 "overwritten (unpack into a store that lacks it)")
            return held, False
        tmp_root = self.root / ".tmp"
        try:
            tmp_root.mkdir(parents=True, exist_ok=True)
            draft = Path(tempfile.mkdtemp(prefix=f"{kind}-{name}-{_HOST}+{os.getpid()}-", dir=tmp_root))
        except OSError as error:
            raise InputError(f"cannot write to store {self.root}: {error.strerror}") from None
        try:
            for relative in manifest["files"]:
                (draft / relative).parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(files_from / relative, draft / relative)
            shutil.copyfile(source / MANIFEST, draft / MANIFEST)
            target.parent.mkdir(parents=True, exist_ok=True)
            staging = target.parent / f".{_HOST}+{os.getpid()}-{uuid.uuid4().hex}"
            os.rename(draft, staging)
            try:
                os.rename(staging, target)
            except OSError:  # placed meanwhile by another process: the same one, or an error
                shutil.rmtree(staging, ignore_errors=True)
                if not (target / MANIFEST).exists():
                    raise
                return self.adopt(source, files_from)
        except OSError as error:
            if out_of_space(error, tmp_root):
                raise full_disk_error(self.root) from None
            raise
        finally:
            shutil.rmtree(draft, ignore_errors=True)
        _read_only(target)
        return self._load(kind, name, version), True

    def _commit(self, kind, name, config, inputs, draft, files, environment) -> Artifact:
        parent = self.root / kind / name
        parent.mkdir(parents=True, exist_ok=True)
        while True:
            version = (self.versions(kind, name) or [0])[-1] + 1
            manifest = {
                "schema_version": 1,
                "kind": kind,
                "name": name,
                "version": version,
                "ref": f"{name}@{version}",
                "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                "vpil_version": __version__,
                "fingerprint": self.fingerprint(kind, config, inputs),
                "config": config,
                "inputs": [{"kind": a.kind, "ref": a.ref, "manifest_sha256": a.manifest_sha256} for a in inputs],
                "files": files,
                "metrics": _jsonable(draft.metrics),
                "environment": environment,
                "command": self.command,
            }
            vpil_schemas.validate("manifest", manifest)
            staged = draft.path / MANIFEST
            staged.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
            # A unique staging name, then rename to the version folder: rename of a folder
            # onto an existing non-empty one fails, so a concurrent writer never clobbers.
            staging = parent / f".{_HOST}+{os.getpid()}-{uuid.uuid4().hex}"
            os.rename(draft.path, staging)
            try:
                os.rename(staging, parent / str(version))
            except OSError:
                os.rename(staging, draft.path)
                continue
            draft.path.mkdir()  # so the caller's cleanup finds a folder to remove
            _read_only(parent / str(version))
            return self._load(kind, name, version)


def read_manifest(folder: Path, missing: str) -> dict[str, Any]:
    """The schema-valid manifest of an artifact folder outside a store; a one-line
    :class:`InputError` (``missing`` says what a folder without one is) otherwise."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        vpil_schemas.validate("manifest", manifest)
    except FileNotFoundError:
        raise InputError(f"{folder} has no {MANIFEST}: {missing}") from None
    except (ValueError, jsonschema.ValidationError) as error:
        raise InputError(f"corrupt manifest in {folder}: {str(error).splitlines()[0]}") from None
    return manifest


def _read_only(folder: Path) -> None:
    """A committed artifact never changes: its files and folders lose their write bits (a
    command that would write into one fails, where the user runs without root)."""
    for path in sorted(folder.rglob("*"), reverse=True):
        path.chmod(0o444 if path.is_file() else 0o555)
    folder.chmod(0o555)


def fingerprint_matches(manifest: dict[str, Any]) -> bool:
    """Whether the manifest's config and inputs still give its fingerprint (an edit breaks it)."""
    recorded = [entry["manifest_sha256"] for entry in manifest["inputs"]]
    return _fingerprint(manifest["kind"], manifest["config"], recorded) == manifest["fingerprint"]


def _draft_lock(draft: Path) -> Path:
    """The lock file a draft's writer holds while it writes (beside the draft, never in it)."""
    return draft.with_name(draft.name + ".lock")


def _writer_holds(draft: Path) -> bool | None:
    """Whether a live process holds ``draft``'s lock (the kernel's ``flock``, released when its
    holder dies, whatever PID namespace it ran in); None when the draft has no lock file."""
    try:
        handle = open(_draft_lock(draft), "r")
    except FileNotFoundError:
        return None
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(handle, fcntl.LOCK_UN)
        return False


def process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def _fingerprint(kind: str, config: dict[str, Any], input_manifest_hashes: list[str]) -> str:
    return sha256_json({"kind": kind, "config": config, "inputs": input_manifest_hashes})


def _jsonable(value: Any) -> Any:
    """Metrics as strict JSON: numpy scalars and arrays become numbers and lists, NaN and
    infinities None (a manifest is read by other tools too)."""
    return strict_json(json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))))

