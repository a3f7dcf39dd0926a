"""What every stage shares: progress reporting, the result type, and find-or-create."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any, Callable, Generic, Iterator, Protocol, Sequence, TypeVar

from vpil_data.artifacts.hashing import plain
from vpil_data.artifacts.store import Artifact, Draft, NotInStore, Store
from vpil_data.configs import describe
from vpil_data.envs.spec import environment_versions
from vpil_data.errors import InputError
from vpil_data.kinds import Kind

K = TypeVar("K", bound=Kind)


class Progress(Protocol):
    """Stages report progress here; they never print. The CLI draws it with rich."""

    def __call__(self, task: str, completed: float, total: float | None, **fields: Any) -> None: ...


def no_progress(task: str, completed: float, total: float | None, **fields: Any) -> None:
    return None


@dataclass(frozen=True)
class StageResult(Generic[K]):
    artifact: K  # the typed artifact (a Pool, an Annotation, ...)
    reused: bool  # True when an artifact with the same config and inputs already existed


MAX_SEEDS = 64
"""Seeds one batch trains together at most: each holds its own networks, optimiser and envs in
one process (about 0.1 GB each on Hopper), and a sweep's cell has 3 to 10."""


def check_seeds(seeds: Sequence[int]) -> None:
    """A one-line error for a batch of seeds that is empty, too large, repeats one or holds a negative one."""
    if not seeds:
        raise InputError("give at least one seed")
    if len(seeds) > MAX_SEEDS:
        raise InputError(f"{len(seeds)} seeds: one batch trains at most {MAX_SEEDS} (run several batches)")
    repeated = sorted({s for s in seeds if list(seeds).count(s) > 1})
    if repeated:
        raise InputError(f"seed {repeated[0]} is given twice")
    if min(seeds) < 0:
        raise InputError(f"seeds must be non-negative, got {min(seeds)}")


class Diverged(RuntimeError):
    """A seed whose learner stopped being finite; the seeds trained beside it are unaffected."""

    def __init__(self, seed: int, reason: str) -> None:
        super().__init__(f"seed {seed} diverged: {reason}; nothing written for it")
        self.seed, self.reason = seed, reason


def config_dict(config: Any, left_out_when_default: tuple[str, ...] = ()) -> dict[str, Any]:
    """
    A frozen config dataclass as plain JSON types (tuples become lists), for the manifest.

    :param config: the config.
    :param left_out_when_default: fields (or field paths, ``"airl.log_probability"``) that
        stay out of the dict while they hold their default (a nested config: only its settings
        that differ from its default are kept, and none leaves the field out), so that a field
        added later keeps the config, and therefore the fingerprint, of every artifact made
        without it.
    :return: the config as a dict of plain JSON types.
    """
    document = plain(config)
    for name in left_out_when_default:
        *parents, leaf = name.split(".")
        holder = document
        for parent in parents:
            holder = holder[parent]
        value, default = holder[leaf], plain(describe(type(config), name).default)
        if isinstance(value, dict) and isinstance(default, dict):
            value = {key: setting for key, setting in value.items() if default.get(key) != setting}
        if value == default or value == {}:
            del holder[leaf]
        else:
            holder[leaf] = value
    return document


@contextlib.contextmanager
def holding(store: Store, kind: type[K], planned: list[tuple[str, str]], force: bool = False
            ) -> Iterator[dict[int, StageResult[K]]]:
    """Hold the lock of every ``(name, fingerprint)`` in ``planned`` and yield the results of
    those whose artifact exists (by position; none with ``force``); the caller makes the rest
    inside the block. Locks are taken in fingerprint order, so two batches never deadlock.
    """
    with contextlib.ExitStack() as locks:
        for fingerprint in sorted({fingerprint for _, fingerprint in planned}):
            locks.enter_context(store.writing(fingerprint))
        found = {} if force else {i: store.find_fingerprint(kind.KIND, name, fingerprint)
                                  for i, (name, fingerprint) in enumerate(planned)}
        missing = [name for i, (name, _) in enumerate(planned) if found.get(i) is None]
        if store.looking_only and missing:  # before the caller does any work
            raise NotInStore(f"{kind.KIND} {missing[0]}: not in the store")
        yield {i: StageResult(kind.of(artifact), reused=True) for i, artifact in found.items() if artifact is not None}


def find_or_create(
    store: Store,
    kind: type[K],
    name: str,
    config: dict[str, Any],
    inputs: list[Artifact],
    write: Callable[[Draft], None],
    force: bool = False,
) -> StageResult[K]:
    """Return the artifact of ``kind`` this config and these inputs made before, or make it now.

    Runs under the fingerprint's lock: a second identical stage started meanwhile waits,
    then returns this one's artifact.
    """
    fingerprint = Store.fingerprint(kind.KIND, config, inputs)
    with holding(store, kind, [(name, fingerprint)], force) as existing:
        if existing:
            return existing[0]
        artifact = store.create(kind.KIND, name, config, inputs, write, environment_versions())
        return StageResult(kind.of(artifact), reused=False)
