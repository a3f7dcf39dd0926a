"""What every stage shares: progress reporting, the result type, and find-or-create."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

from vpil_data.artifacts.hashing import plain
from vpil_data.artifacts.store import Artifact, Draft, Store
from vpil_data.envs.spec import environment_versions


class Progress(Protocol):
    """Stages report progress here; they never print. The CLI draws it with rich."""

    def __call__(self, task: str, completed: float, total: float | None, **fields: Any) -> None: ...


def no_progress(task: str, completed: float, total: float | None, **fields: Any) -> None:
    return None


@dataclass(frozen=True)
class StageResult:
    artifact: Artifact
    reused: bool  # True when an artifact with the same config and inputs already existed


def config_dict(config: Any) -> dict[str, Any]:
    """A frozen config dataclass as plain JSON types (tuples become lists), for the manifest."""
    return plain(config)


def find_or_create(
    store: Store,
    kind: str,
    name: str,
    config: dict[str, Any],
    inputs: list[Artifact],
    write: Callable[[Draft], None],
    force: bool = False,
) -> StageResult:
    """Return the artifact this config and these inputs made before, or make it now."""
    if not force:
        existing = store.find_fingerprint(kind, name, Store.fingerprint(kind, config, inputs))
        if existing is not None:
            return StageResult(existing, reused=True)
    artifact = store.create(kind, name, config, inputs, write, environment_versions())
    return StageResult(artifact, reused=False)
