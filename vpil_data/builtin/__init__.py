"""Artifacts that ship with vpil: the demonstrators of the paper's four envs.

This folder is laid out as a store (``demonstrators/builtin-<env>/<version>/``) and every
:class:`~vpil_data.artifacts.store.Store` reads it beneath its own folder: a name that
starts with ``builtin-`` and is not in the store itself is looked up here, so
``builtin/hopper`` (short for ``builtin-hopper``) works as a demonstrators ref in any
store, offline, and the pools made from it record it as their input like any other.
How they were trained: ``benchmarks/builtin_demonstrators.sh`` and ``docs/benchmarks.md``.
"""

from pathlib import Path

ROOT = Path(__file__).parent
"""The shipped artifacts' store folder."""
PREFIX = "builtin-"
"""Names of shipped artifacts start with this; ``builtin/NAME`` is the ref ``builtin-NAME``."""


def typed_ref(name: str, version: int) -> str:
    """How a shipped artifact is named where people read it (``builtin-hopper``, 1 -> ``builtin/hopper@1``)."""
    return f"builtin/{name.removeprefix(PREFIX)}@{version}"


def ref_for(env_id: str) -> str | None:
    """The ref of the shipped demonstrators of ``env_id`` (``Hopper-v5`` -> ``builtin/hopper``), or None."""
    short = env_id.rsplit("-v", 1)[0].lower()
    return f"builtin/{short}" if (ROOT / "demonstrators" / f"{PREFIX}{short}").is_dir() else None
