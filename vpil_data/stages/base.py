"""What every stage shares: progress reporting, the result type, and find-or-create."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Generic, Protocol, TypeVar

from vpil_data.artifacts.hashing import plain
from vpil_data.artifacts.store import Artifact, Draft, Store
from vpil_data.envs.spec import environment_versions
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


class Diverged(RuntimeError):
    """A seed whose learner stopped being finite; the seeds trained beside it are unaffected."""

    def __init__(self, seed: int, reason: str) -> None:
        super().__init__(f"seed {seed} diverged: {reason}; nothing written for it")
        self.seed, self.reason = seed, reason


def config_dict(config: Any) -> dict[str, Any]:
    """A frozen config dataclass as plain JSON types (tuples become lists), for the manifest."""
    return plain(config)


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
    with store.writing(fingerprint):
        if not force:
            existing = store.find_fingerprint(kind.KIND, name, fingerprint)
            if existing is not None:
                return StageResult(kind.of(existing), reused=True)
        artifact = store.create(kind.KIND, name, config, inputs, write, environment_versions())
        return StageResult(kind.of(artifact), reused=False)
