"""Run a sweep's tasks on a backend, in dependency order, resumable through the store.

First every task is looked up (a lookup-only store finds what exists and does nothing else);
then the rest run as soon as the task they depend on is done, as many at once as the backend
takes. A task that fails is recorded with its error and its dependants are skipped; the other
tasks go on. A worker that dies has its tasks run again (up to :data:`ATTEMPTS` times). Two
sweeps over one store never make the same artifact twice: every stage holds its config's
fingerprint lock while it makes it, and the second finds the first one's artifact.

The journal, ``<store>/sweeps/<name>/journal.jsonl``, has one line per finished task (its
status, refs or error, time), appended and flushed to disk as each task ends; the spec the
sweep ran is beside it, ``spec.json``.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import multiprocessing

import jsonschema

import vpil_schemas
from vpil_data.artifacts.store import Artifact, Store, process_alive
from vpil_data.errors import InputError
from vpil_data.imitation import registry
from vpil_data.kinds import Policy
from vpil_data.stages.base import Progress, no_progress
from vpil_data.sweeps.grid import Outcome, Task, execute, execute_row, expand, row_units
from vpil_data.sweeps.spec import SweepSpec, check_name, from_dict

ATTEMPTS = 3
"""Times a task is started before a worker death counts as its failure."""
FALLBACK_STEPS_PER_S = 3_900
"""Env steps per second of one cell's training (five seeds together, COMPILER, COMPILER-E or
GAIL on Hopper) on the 2-core reference machine (docs/benchmarks.md, "A sweep row in one
process": 3,866), for cost estimates when the store has no training of its own."""
FALLBACK_ROW_STEPS_PER_S = 5_600
"""Env steps per second of one row (75 members: three methods × five α × five seeds on Hopper)
on the same machine and in the same run (5,646), for rows' cost when the store has none."""


class StoreNotVisible(RuntimeError):
    """A worker cannot see the store the sweep writes to."""


# -- the journal --------------------------------------------------------------------------


class Journal:
    """``<store>/sweeps/<name>/``: the spec (written once) and one line per finished task."""

    def __init__(self, store: Store, name: str) -> None:
        check_name(name)  # a name, not a path: "../pool" would reach out of sweeps/
        self.folder = store.root / "sweeps" / name
        self.path = self.folder / "journal.jsonl"
        self.spec_path = self.folder / "spec.json"

    def check(self, spec: SweepSpec, amend_on: Store | None = None) -> list[str]:
        """A one-line error if this store holds a sweep of the same name with another grid (the
        order of its lists aside): what :meth:`start` refuses, said by a dry run too. With
        ``amend_on``, the store that holds the sweep's artifacts, another grid is an amendment:
        return the finished tasks it changes (:func:`check_amendment`), which run again."""
        return self._changes(self._recorded(), spec, amend_on)

    def start(self, spec: SweepSpec, amend_on: Store | None = None) -> list[str]:
        """Record the spec; refuse a different spec under the same name (with ``amend_on``,
        record it in place of the old one, and return the finished tasks it changes)."""
        recorded = self._recorded()
        changed = self._changes(recorded, spec, amend_on)
        if recorded is not None and recorded.same_grid(spec):
            return changed
        wanted = json.dumps(spec.to_dict(), indent=1, sort_keys=True) + "\n"
        staged = self.folder / f".spec.{os.getpid()}.json"
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            staged.write_text(wanted)
            os.replace(staged, self.spec_path)
        except OSError as error:  # a read-only or full store: before any task, one line
            with contextlib.suppress(OSError):
                staged.unlink(missing_ok=True)
            raise InputError(f"cannot write to store {self.folder.parent.parent}: {error.strerror}") from None
        return changed

    def _recorded(self) -> SweepSpec | None:
        return self.spec() if self.spec_path.exists() else None

    def _changes(self, recorded: SweepSpec | None, spec: SweepSpec, amend_on: Store | None) -> list[str]:
        # compared as specs: a field added later keeps its default
        if recorded is None or recorded.same_grid(spec):
            return []
        if amend_on is None:
            raise InputError(f"this store has a sweep named {spec.name} with another spec "
                             f"({self.spec_path}): give the new one another name, or --amend it")
        return check_amendment(recorded, spec, amend_on, self.entries())

    def spec(self) -> SweepSpec:
        try:
            return from_dict(_spec_tables(json.loads(self.spec_path.read_text())), str(self.spec_path))
        except FileNotFoundError:
            raise InputError(f"no sweep named {self.folder.name} in store {self.folder.parent.parent}") from None
        except json.JSONDecodeError as error:
            raise InputError(f"{self.spec_path} is damaged: {error}") from None

    def record(self, outcome: Outcome, backend: str) -> None:
        entry = {"key": outcome.key, "status": outcome.status, "refs": outcome.refs, "errors": outcome.errors,
                 "reused": outcome.reused, "env_steps": outcome.env_steps, "seconds": outcome.seconds,
                 "backend": backend, "host": socket.gethostname(), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        self.append(entry)

    def append(self, entry: dict[str, Any]) -> None:
        """Add one line (a :meth:`record`, or a line carried from another store's journal)."""
        vpil_schemas.validate("sweep-journal", entry)
        line = (json.dumps(entry, sort_keys=True, ensure_ascii=False) + "\n").encode()
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            size = os.fstat(fd).st_size
            if size and os.pread(fd, 1, size - 1) != b"\n":
                line = b"\n" + line  # end a line torn by a kill, so this one stays whole
            written = 0
            while written < len(line):  # one write per line, normally: two sweeps' lines never interleave
                written += os.write(fd, line[written:])
            os.fsync(fd)
        finally:
            os.close(fd)

    def entries(self) -> list[dict[str, Any]]:
        """Every recorded line. A line a sweep killed mid-append left unfinished (cut short: it
        does not end its object) is left out; any other damage is an error naming the line."""
        if not self.path.exists():
            return []
        *complete, torn = self.path.read_bytes().split(b"\n")
        entries = []
        for number, raw in enumerate(complete, 1):
            if _torn(raw):
                continue  # a line a killed sweep left unfinished (the next append closed it)
            try:
                entry = json.loads(raw)
                vpil_schemas.validate("sweep-journal", entry)
            except (ValueError, jsonschema.ValidationError) as error:
                raise InputError(f"{self.path} line {number} is damaged: {str(error).splitlines()[0]}") from None
            entries.append(entry)
        return entries


def _torn(raw: bytes) -> bool:
    try:
        json.loads(raw)
        return False
    except ValueError:
        return not raw.rstrip().endswith(b"}")


def _spec_tables(data: dict[str, Any]) -> dict[str, Any]:
    """A spec's :meth:`SweepSpec.to_dict` back in the TOML's shape."""
    data = dict(data)
    data["figure3"] = {"estimators": data.pop("estimators"), "seeds": data.pop("estimate_seeds", 1),
                       "options": data.pop("estimate_options", {})}
    data["figure4"] = {"noise": data.pop("noise"), "alphas": data.pop("noise_alphas")}
    return data


# -- backends -------------------------------------------------------------------------------


class Backend(Protocol):
    """Where a sweep's units run: a unit is one task, or a row of train cells (a list of tasks),
    and its future's result is their outcomes."""

    name: str
    slots: int  # units it runs at once
    retries: bool  # whether it starts a unit again itself when its worker dies

    def submit(self, unit: list[Task], spec: SweepSpec, store_root: Path, token: str,
               parents: list[str | None]) -> Future: ...

    def close(self, abandon: bool = False) -> None:
        """Release the workers; ``abandon``: stop the running tasks instead of waiting for them."""


def run_task(unit: list[Task], spec: SweepSpec, store_root: str, token: str, parents: list[str | None]) -> list[Outcome]:
    """A unit in a worker: check the store is the sweep's, then :func:`execute` its task, or
    :func:`execute_row` its train cells together."""
    root = Path(store_root)
    if not (root / "sweeps" / spec.name / f".visible-{token}").exists():
        raise StoreNotVisible(f"store {root} is not visible from host {socket.gethostname()}: on a cluster the store "
                              "must be a folder every node sees (a shared file system) at the same path")
    if len(unit) == 1:
        return [execute(unit[0], spec, Store(root), parents[0])]
    return execute_row(unit, spec, Store(root), parents)


def task_process_context() -> multiprocessing.context.BaseContext:
    """Where each local task's process comes from: forked from a forkserver that has imported
    this module (so torch, MuJoCo and every stage) once, where the platform has one; spawned
    elsewhere. Either way the process starts clean (the server is a fresh single-threaded
    interpreter that only imported); a forked one starts in a fraction of a second, where a
    spawned one imports torch again (docs/benchmarks.md, "Starting a sweep's tasks")."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([__name__])  # read when the server starts: the first task's submit
    return context


def die_with(pid: int) -> None:
    """In a task's process: kill this process when process ``pid`` (the sweep) ends, even by
    SIGKILL, which runs no cleanup. Its parent is the forkserver, which lives as long as a task
    does, so the kernel's parent-death signal cannot do it; a thread waits on the sweep's pidfd
    (Linux), or polls it elsewhere. The task's env workers die with it (their parent-death signal)."""
    def watch() -> None:
        try:
            handle = os.pidfd_open(pid)
        except ProcessLookupError:
            handle = None  # already gone
        except (AttributeError, OSError):  # no pidfd here: poll
            while process_alive(pid):
                time.sleep(1.0)
            handle = None
        if handle is not None:
            select.select([handle], [], [])
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="die-with-sweep", daemon=True).start()


class LocalBackend:
    """Processes on this machine: each task in a process of its own (:func:`task_process_context`),
    so a process that dies takes only its own task with it."""

    name = "local"
    retries = False

    def __init__(self, workers: int | None = None) -> None:
        # each training steps its envs on every core already: one task per two cores
        self.slots = workers or max(1, (os.cpu_count() or 1) // 2)
        self._executors: dict[Future, ProcessPoolExecutor] = {}

    def submit(self, unit, spec, store_root, token, parents) -> Future:
        # the unit's process dies with the sweep, even by SIGKILL (and then the forkserver and
        # multiprocessing's resource tracker, which wait for every process that holds their pipes)
        executor = ProcessPoolExecutor(1, mp_context=task_process_context(), initializer=die_with,
                                       initargs=(os.getpid(),))
        future = executor.submit(run_task, unit, spec, str(store_root), token, parents)
        self._executors[future] = executor
        future.add_done_callback(self._release)
        return future

    def _release(self, future: Future) -> None:
        executor = self._executors.pop(future, None)
        if executor is not None:
            executor.shutdown(wait=False)

    def processes(self) -> list[int]:
        """The pids of the running tasks' processes."""
        return [pid for executor in list(self._executors.values()) for pid in list(executor._processes or {})]

    def close(self, abandon: bool = False) -> None:
        for future, executor in list(self._executors.items()):
            if abandon:
                for process in list((executor._processes or {}).values()):
                    process.terminate()
            executor.shutdown(wait=not abandon, cancel_futures=True)
        self._executors.clear()


class RayBackend:
    """Tasks on a Ray cluster (``address``), or on a local Ray started here (``None``), which
    listens on 127.0.0.1 only (:func:`loopback_only`); an address that accepts no connection is
    a one-line error within seconds.

    Ray starts a task again when its worker or node dies (up to :data:`ATTEMPTS` starts in
    all); the store must be a folder every node sees at the same path, which each task checks
    before it starts.
    """

    name = "ray"
    retries = True

    def __init__(self, address: str | None = None, slots: int | None = None, cpus_per_task: int = 2) -> None:
        if address is None:
            loopback_only()
        elif address != "auto":
            check_reachable(address)
        try:
            import ray
        except ImportError:
            raise InputError("--backend ray needs Ray: pip install 'vpil[ray]'") from None
        self._ray = ray
        if not ray.is_initialized():
            # Ray installs its own SIGTERM handler (which exits 15 with its stack); the caller's
            # own (the CLI's: unwind, exit 130 with one line) stay in charge
            main = threading.current_thread() is threading.main_thread()
            handlers = {number: signal.getsignal(number) for number in (signal.SIGINT, signal.SIGTERM)} if main else {}
            if address is None:
                start_reaper()  # first: the Ray started here goes with this process, even killed in ray.init
            try:
                # "local": a Ray of our own. Without it ray.init joins whatever cluster $RAY_ADDRESS or
                # /tmp/ray/ray_current_cluster names (another user's, another sweep's), on any interface.
                ray.init(address=address or "local", include_dashboard=False, log_to_driver=False)
            except ConnectionError as error:
                raise InputError(f"cannot reach the Ray cluster at {address}: {error}") from None
            finally:
                for number, handler in handlers.items():
                    signal.signal(number, handler)
        cpus = int(ray.cluster_resources().get("CPU", 1))
        cpus_per_task = max(1, min(cpus_per_task, cpus))  # a training steps its envs on every core it has
        self.slots = slots or max(1, cpus // cpus_per_task)
        self._remote = ray.remote(num_cpus=cpus_per_task, max_retries=ATTEMPTS - 1)(run_task)
        self._refs: dict[Future, Any] = {}

    def submit(self, unit, spec, store_root, token, parents) -> Future:
        ref = self._remote.remote(unit, spec, str(store_root), token, parents)
        future = ref.future()
        self._refs[future] = ref
        future.add_done_callback(lambda done: self._refs.pop(done, None))
        return future

    def close(self, abandon: bool = False) -> None:
        if abandon:
            for ref in list(self._refs.values()):
                self._ray.cancel(ref, force=True)
        self._refs.clear()


RAY_SINGLE_MACHINE = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
"""Ray's switch for its single-machine mode: at ``0`` the node's address is 127.0.0.1, so the GCS,
the raylet and every worker listen on the loopback interface only (Ray has no authentication:
on every interface, anyone on the network could run code in them)."""


def loopback_only() -> None:
    """Make the Ray started in this process (and the processes it starts) listen on 127.0.0.1 only."""
    os.environ[RAY_SINGLE_MACHINE] = "0"  # read by ray_constants when Ray is imported, in every process it starts
    try:
        from ray._private import ray_constants
    except ImportError:
        return
    ray_constants.ENABLE_RAY_CLUSTER = False  # Ray imported already: the flag it read then


_REAPER = r"""
import os, signal, sys, time
watched = int(sys.argv[1])
def started(pid):
    try:
        with open(f"/proc/{pid}/stat") as stat:
            fields = stat.read().rsplit(")", 1)[1].split()
        return int(fields[1]), fields[19], fields[0]  # parent, start time, state
    except (OSError, IndexError, ValueError):
        return None
def alive(pid):
    info = started(pid)
    return info is not None and info[2] not in "ZX"
def family():
    table = {int(p): started(p) for p in os.listdir("/proc") if p.isdigit()}
    found, grown = {}, True
    while grown:
        grown = False
        for pid, info in table.items():
            if info and pid not in found and pid != os.getpid() and (info[0] == watched or info[0] in found):
                found[pid] = info[1]
                grown = True
    return found
known = {}
while alive(watched):
    known.update(family())
    time.sleep(0.5)
for pid, start in known.items():  # the watched process is gone: what it started goes too
    info = started(pid)
    if info and info[1] == start:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass
"""


def start_reaper() -> None:
    """Start a small process that, when this one ends (by SIGKILL too, which runs no cleanup),
    kills every process this one started and their children, whoever adopted them since: a
    local Ray's raylet and GCS, and its dashboard and runtime-env agents, which Ray itself
    leaves running after its driver is killed. Linux (``/proc``); elsewhere it does nothing."""
    if not os.path.isdir("/proc/self"):
        return
    subprocess.Popen([sys.executable, "-c", _REAPER, str(os.getpid())], stdin=subprocess.DEVNULL,
                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def check_reachable(address: str, seconds: float = 3.0) -> None:
    """A one-line error unless ``HOST:PORT`` accepts a connection within ``seconds`` (Ray itself
    retries an unreachable address for minutes)."""
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"--address {address!r}: give the Ray cluster's HOST:PORT (ray start --head prints it)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=seconds).close()
    except OSError as error:
        raise InputError(f"cannot reach the Ray cluster at {address}: {error.strerror or error}") from None


def worker_died(error: BaseException) -> bool:
    """Whether a future's error means its worker process died (not that the task failed)."""
    if isinstance(error, BrokenProcessPool):
        return True
    kind = type(error).__name__
    return kind in ("WorkerCrashedError", "NodeDiedError", "RaySystemError", "OwnerDiedError", "ActorDiedError")


# -- the scheduler ---------------------------------------------------------------------------


@dataclass
class SweepResult:
    """Every task's outcome, in the grid's order, and the journal's folder."""

    tasks: list[Task]
    outcomes: dict[str, Outcome]
    journal: Path
    seconds: float = 0.0
    postponed: list[str] = field(default_factory=list)  # keys of the train tasks ``hours`` left for the next run

    @property
    def failed(self) -> list[Outcome]:
        return [self.outcomes[t.key] for t in self.tasks if self.outcomes[t.key].status == "failed"]


def lookup(spec: SweepSpec, store: Store, journal: Journal | None = None,
           amend: bool = False) -> tuple[list[Task], dict[str, Outcome]]:
    """Each task's outcome as the store holds it now (``done`` or ``missing``); runs nothing.

    A train cell whose missing seeds the ``journal`` recorded as diverged is done: the seed
    would diverge again the same way (same seed, same config), so it is a result, not work left.
    ``amend``: the journal may hold another spec of the name that ``spec`` amends (:func:`check_amendment`).
    """
    if journal is not None:
        journal.check(spec, store if amend else None)
    return _lookup(spec, store, journal.entries() if journal else [])


def plan(spec: SweepSpec, store: Store, amend: bool = False) -> tuple[list[Task], dict[str, Outcome], list[str]]:
    """What :func:`run` would find, running and writing nothing: each task's outcome
    (:func:`lookup`) and, with ``amend``, the finished tasks the spec changes (:meth:`Journal.check`)."""
    journal = Journal(store, spec.name)
    changed = journal.check(spec, store if amend else None)
    return (*_lookup(spec, store, journal.entries()), changed)


def _lookup(spec: SweepSpec, store: Store, entries: list[dict[str, Any]]) -> tuple[list[Task], dict[str, Outcome]]:
    tasks = expand(spec)
    looking = store.lookup_only()
    latest = {entry["key"]: entry for entry in entries}
    outcomes: dict[str, Outcome] = {}
    for task in tasks:
        parent = outcomes.get(task.depends) if task.depends else None
        if task.depends and parent.status != "done":
            outcomes[task.key] = Outcome(task.key, "missing")
            continue
        outcome = execute(task, spec, looking, parent.ref if parent else None)
        recorded = latest.get(task.key)
        # the record speaks for this task only where its seeds that trained are the ones found (an
        # amended spec may have changed the task since)
        if (task.stage == "train" and outcome.status == "missing" and recorded and recorded["status"] == "done"
                and all(outcome.refs.get(seed) == ref for seed, ref in recorded["refs"].items())):
            diverged = {seed: why for seed, why in recorded["errors"].items() if seed not in outcome.refs}
            if set(outcome.refs) | set(diverged) == {str(seed) for seed in task.seeds}:
                outcome.status, outcome.errors = "done", diverged
        outcomes[task.key] = outcome
    return tasks, outcomes


def check_amendment(old: SweepSpec, new: SweepSpec, store: Store, entries: list[dict[str, Any]]) -> list[str]:
    """The tasks finished under spec ``old`` in ``store`` that spec ``new`` changes (another config,
    or no longer in the grid): an amendment runs them again under ``new``, and their artifacts stay
    in the store. A task that finished with every seed diverged has no artifact to tell whether it
    changed: it stops the amendment (one line)."""
    old_tasks, old_outcomes = _lookup(old, store, entries)
    _, new_outcomes = _lookup(new, store, entries)
    changed = []
    for task in old_tasks:
        before = old_outcomes[task.key]
        if before.status != "done":
            continue
        if not before.refs:
            raise InputError(f"sweep {new.name}: the finished task {task.key!r} has every seed diverged, so "
                             "whether the new spec changes it cannot be told: give the new spec another name")
        after = new_outcomes.get(task.key)
        if after is None or after.status != "done" or after.refs != before.refs:
            changed.append(task.key)
    return changed


def training_rate(store: Store, rows: bool = True) -> tuple[float, str]:
    """Env steps per second (all members of a learner together) of the store's own trainings
    of that kind (rows, or one cell's seeds: the median of its policies'), else of the
    reference machine (:data:`FALLBACK_ROW_STEPS_PER_S`, :data:`FALLBACK_STEPS_PER_S`); and
    which of the two it is."""
    measured = sorted(rate for rate, in_row in map(_steps_per_s, store.list(Policy.KIND)) if rate and in_row == rows)
    if measured:
        return measured[len(measured) // 2], "this store's trainings"
    return (FALLBACK_ROW_STEPS_PER_S if rows else FALLBACK_STEPS_PER_S), "the 2-core reference machine's"


def estimate_seconds(spec: SweepSpec, tasks: list[Task], outcomes: dict[str, Outcome], store: Store,
                     rows: bool = True) -> float:
    """Training time of the missing train tasks at :func:`training_rate`."""
    rate, _ = training_rate(store, rows)
    return _seconds([t for t in tasks if outcomes[t.key].status != "done"], spec, rate)


def _seconds(tasks: list[Task], spec: SweepSpec, rate: float) -> float:
    """Training time of ``tasks`` (their env steps, every seed) at ``rate`` env steps per second."""
    return sum(spec.steps_for(t.env_id) * len(t.seeds) / rate for t in tasks
               if t.stage == "train" and registry.get(t.method).takes_env_steps)


def _steps_per_s(artifact: Artifact) -> tuple[float | None, bool]:
    """Env steps per second of a policy's training (all the members it trained with: a learner's
    wall time is shared) and whether it trained in a row of several cells; None where it
    recorded none (or its manifest is broken)."""
    try:
        m = Policy.of(artifact).metrics
    except InputError:
        return None, False
    members = m.members_together or len(m.seeds_together or [0])
    in_row = members > len(m.seeds_together or [0])  # more members than one cell's seeds
    return (m.env_steps * members / m.wall_time_s if m.env_steps and m.wall_time_s else None), in_row


PENDING_MARKER_AGE_S = 60.0
"""A pending marker older than this is a sweep's that died while it made its marker."""


def hold_marker(folder: Path, token: str) -> tuple[Path, Any]:
    """Make the sweep's visibility marker ``folder/.visible-TOKEN`` and hold its shared lock until
    the handle is closed. The marker is made under another name, locked, then renamed: a marker
    that can be seen is already held, so a sweep starting beside this one (which removes the
    markers nobody holds) cannot take it for a dead run's."""
    pending = folder / f".pending-{token}"
    holder = open(pending, "a+")
    fcntl.flock(holder, fcntl.LOCK_SH)  # held while the sweep runs: a marker nobody holds is a dead run's
    marker = folder / f".visible-{token}"
    os.replace(pending, marker)
    return marker, holder


def remove_stale_markers(store: Store) -> list[Path]:
    """Remove the store-visibility markers (``sweeps/NAME/.visible-TOKEN``) of sweeps that are no
    longer running (killed before they could: each running sweep holds its marker's lock), and
    pending ones of sweeps that died while making theirs; return what was removed (``vpil gc``,
    and the start of every sweep)."""
    removed = []
    now = time.time()
    pending = [m for m in store.root.glob("sweeps/*/.pending-*") if now - _modified(m) > PENDING_MARKER_AGE_S]
    for marker in sorted([*store.root.glob("sweeps/*/.visible-*"), *pending]):
        try:
            with open(marker, "r") as handle:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            continue  # a live sweep's
        except OSError:
            continue
        marker.unlink(missing_ok=True)
        removed.append(marker)
    return removed


def _modified(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return time.time()  # gone meanwhile: not stale


def check_limits(row_members: int | None, hours: float | None) -> None:
    """A one-line error unless the limits :func:`run` takes are positive."""
    if row_members is not None and row_members < 1:
        raise InputError(f"--row-members must be positive, got {row_members}")
    if hours is not None and not (0 < hours < float("inf")):
        raise InputError(f"--hours must be a positive number of hours, got {hours}")


def run(spec: SweepSpec, store: Store, backend: Backend, progress: Progress = no_progress, rows: bool = True,
        row_members: int | None = None, hours: float | None = None, amend: bool = False) -> SweepResult:
    """Run every task that the store does not hold yet; return all outcomes.

    ``rows``: the train cells of an env run together, as rows (:func:`~vpil_data.sweeps.grid.row_units`),
    each row in one process; ``False`` runs one cell per process (for comparison and debugging).
    ``row_members``: the members a row holds at most (default: what memory allows), so that
    each row ends sooner. ``hours``: start no training whose estimated time (its env steps at
    :func:`training_rate`) would end it past this many hours from now; what it leaves is
    :attr:`SweepResult.postponed`, for the next run. With both, a sweep fits a session whose
    store is carried to the next one (:mod:`vpil_data.sweeps.carry`). ``amend``: ``spec`` may
    replace another spec of its name that the store holds, where :func:`check_amendment` allows.
    """
    check_limits(row_members, hours)
    start = time.perf_counter()
    rate, _ = training_rate(store, rows)
    journal = Journal(store, spec.name)
    journal.start(spec, store if amend else None)
    token = uuid.uuid4().hex
    remove_stale_markers(store)
    marker, holder = hold_marker(journal.folder, token)
    finished_cleanly = False
    try:
        tasks, outcomes = lookup(spec, store, journal)
        by_key = {t.key: t for t in tasks}
        left = [t for t in tasks if outcomes[t.key].status != "done"]
        for task in left:  # what a lookup said of them no longer holds once they run
            outcomes[task.key] = Outcome(task.key, "missing")
        waiting = row_units(left, spec, row_members) if rows else [[t] for t in left]
        postponed: list[str] = []
        running: dict[Future, list[Task]] = {}
        attempts: dict[str, int] = {}
        trained_steps = 0
        total = len(tasks)

        def report() -> None:
            done = sum(o.status == "done" for o in outcomes.values())
            failed = sum(o.status == "failed" for o in outcomes.values())
            busy = sum(map(len, running.values()))
            elapsed = time.perf_counter() - start
            progress("sweep", done + failed, total, done=done, running=busy, failed=failed,
                     left=total - done - failed - busy, steps_per_s=trained_steps / max(elapsed, 1e-9))

        def finish(outcome: Outcome) -> None:
            nonlocal trained_steps
            outcomes[outcome.key] = outcome
            trained_steps += outcome.env_steps
            journal.record(outcome, backend.name)

        while waiting or running:
            for unit in list(waiting):
                parents = [outcomes.get(task.depends) if task.depends else None for task in unit]
                for task, parent in zip(list(unit), parents):  # a cell whose input failed is skipped
                    if parent is not None and parent.status == "failed":
                        unit.remove(task)
                        finish(Outcome(task.key, "failed", errors={"": f"skipped: {task.depends} failed"}))
                parents = [outcomes.get(task.depends) if task.depends else None for task in unit]
                if not unit:
                    waiting.remove(unit)
                elif hours is not None and time.perf_counter() - start + _seconds(unit, spec, rate) > hours * 3600:
                    waiting.remove(unit)
                    postponed += [task.key for task in unit]
                elif all(p is None or p.status == "done" for p in parents) and len(running) < backend.slots:
                    waiting.remove(unit)
                    key = unit[0].key
                    attempts[key] = attempts.get(key, 0) + 1
                    running[backend.submit(unit, spec, store.root, token, [p.ref if p else None for p in parents])] = unit
            report()
            if not running:
                continue
            done, _ = wait(list(running), timeout=2.0, return_when=FIRST_COMPLETED)
            for future in done:
                unit = running.pop(future)
                error = future.exception()
                if error is None:
                    for outcome in future.result():
                        finish(outcome)
                elif isinstance(error, StoreNotVisible):
                    raise InputError(str(error))
                elif worker_died(error) and not backend.retries and attempts[unit[0].key] < ATTEMPTS:
                    waiting.insert(0, unit)  # its process died: run it again
                else:
                    for task in unit:
                        finish(Outcome(task.key, "failed", errors={"": f"worker lost after {attempts[unit[0].key]} "
                                                                   f"start(s): {type(error).__name__}: {error}"}))
        report()
        finished_cleanly = True
        return SweepResult([by_key[t.key] for t in tasks], outcomes, journal.folder, time.perf_counter() - start,
                           postponed)
    finally:
        marker.unlink(missing_ok=True)
        holder.close()
        backend.close(abandon=not finished_cleanly)

