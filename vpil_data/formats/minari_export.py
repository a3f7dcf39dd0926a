"""Export a pool (or one tier of it) as a local Minari dataset.

What Minari 0.5 reads (``minari.load_dataset(dataset_id)`` with
``MINARI_DATASETS_PATH=<root>``), and so what this writes::

    <root>/<dataset_id>/data/metadata.json      the dataset's metadata (JSON)
    <root>/<dataset_id>/data/main_data.hdf5     the episodes: groups episode_0 .. episode_{N-1}

Minari keeps ``metadata.json`` inside ``data/``, next to the HDF5 file, not in the
dataset folder. It reads episode ``i`` from group ``episode_{i}`` for ``i`` in
``range(total_episodes)``, so the exported episodes are numbered ``0 .. N-1`` in pool-id
order; each group keeps the pool's id as the extra attribute ``pool_episode_id`` (with
``tier`` and ``demonstrator``). Groups are copied from the pool file with HDF5's object
copy: the datasets' bytes, chunking and dtypes are the pool's (see
:mod:`vpil_data.formats.pool_hdf5`, which already writes Minari's episode layout).
Every namespace level above the dataset gets a ``namespace_metadata.json`` (``{}``) when
it has none, as ``minari.create_dataset_from_buffers`` does.

Dataset ids. Minari's rule is ``(namespace/)name(-vN)`` where namespace and name use
letters, digits, ``_`` and ``-``, and the namespace (``/``-separated) is at least two
characters. vpil exports pool ``<name>`` version ``<v>`` as
``vpil/<name>/<tier>-v<v>`` for one tier and ``vpil/<name>/all-v<v>`` for all of them
(:func:`minari_dataset_id`), a ``.`` in the pool name becoming ``_``: one Minari namespace per
pool, one dataset per tier, and the Minari version is the pool artifact's version, so a
re-collected pool exports to a new id instead of colliding with the old export.

Metadata. The keys Minari's own writer sets: ``dataset_id``, ``total_episodes``,
``total_steps``, ``data_format`` (``"hdf5"``), ``jpeg_encoding`` (false: nothing is
JPEG-encoded), ``observation_space`` and ``action_space`` (each a JSON string in Minari's
space serialisation, written here without importing minari: ``{"type": "Box", "dtype",
"shape", "low", "high"}``, infinities as JSON ``Infinity`` as Python's ``json`` writes and
reads them), ``env_spec`` (gymnasium's ``EnvSpec.to_json()`` of the env id and kwargs;
absent without an env id, which Minari accepts since the spaces are stored),
``minari_version``, ``dataset_size`` (MB, one decimal) and, when given, ``author`` and
``author_email`` (lists), ``algorithm_name``, ``code_permalink``, ``description``,
``ref_min_score``, ``ref_max_score``. ``minari_version`` is ``"0.5.0"``: the layout and
metadata written here are what Minari 0.5.0 already reads (later 0.5 releases only added
optional keys), and every Minari from 0.5.0 on lists ``"0.5.0"`` as supported, whereas
``"0.5.4"`` would be refused by 0.5.0 to 0.5.3.

The export is atomic: everything is written to a hidden temporary folder beside the
target and renamed into place; an existing target is never overwritten.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import secrets
import shutil
from pathlib import Path
from typing import Any

import gymnasium as gym
import h5py
import numpy as np

from vpil_data.errors import InputError
from vpil_data.formats import pool_hdf5

MINARI_VERSION = "0.5.0"
NAMESPACE = "vpil"
ALL_TIERS = "all"

_WORD = r"[-\w]+"
_DATASET_ID = re.compile(rf"(?P<namespace>{_WORD}(?:/{_WORD})*/)?(?P<name>{_WORD}?)-v(?P<version>\d+)")
_NAMESPACE_FILE = "namespace_metadata.json"


def minari_dataset_id(pool_name: str, pool_version: int, tier: str | None = None) -> str:
    """The Minari id vpil gives the export of a pool, or of one tier of it.

    ``vpil/<pool name>/<tier or "all">-v<pool version>``, a ``.`` in the pool name
    becoming ``_`` (Minari ids allow no dots).
    """
    part = tier if tier is not None else ALL_TIERS
    result = f"{NAMESPACE}/{pool_name.replace('.', '_')}/{part}-v{int(pool_version)}"
    check_dataset_id(result)
    return result


def check_dataset_id(value: str) -> None:
    """Raise InputError unless ``value`` is a Minari dataset id with a version."""
    match = _DATASET_ID.fullmatch(value)
    namespace = (match.group("namespace") or "").rstrip("/") if match else ""
    if match is None or not match.group("name") or (namespace and len(namespace) < 2):
        raise InputError(
            f"bad Minari dataset id {value!r}: use (namespace/)name-vN with letters, digits, "
            "'_' and '-' (a namespace of at least 2 characters)"
        )


def serialise_box(space: gym.spaces.Box) -> str:
    """A Box space as the JSON string Minari stores in ``metadata.json``."""
    return json.dumps({
        "type": "Box",
        "dtype": str(space.dtype),
        "shape": [int(n) for n in space.shape],
        "low": space.low.tolist(),
        "high": space.high.tolist(),
    })


def export_minari(
    pool_h5: Path,
    out_root: Path,
    dataset_id: str,
    *,
    observation_space: gym.spaces.Box,
    action_space: gym.spaces.Box,
    env_id: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    tier: str | None = None,
    author: str | None = None,
    author_email: str | None = None,
    algorithm_name: str | None = None,
    code_permalink: str | None = None,
    description: str | None = None,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
) -> Path:
    """Write the episodes of a pool file as Minari dataset ``dataset_id`` under ``out_root``.

    :param pool_h5: the pool's ``trajectories.h5``.
    :param out_root: the Minari datasets root (what ``MINARI_DATASETS_PATH`` will name).
    :param dataset_id: the Minari id, e.g. from :func:`minari_dataset_id`; its folder must not exist.
    :param observation_space, action_space: the env's spaces: flat Boxes whose shapes
        match the pool's observation and action dimensions.
    :param env_id, env_kwargs: the gymnasium id and ``gym.make`` kwargs, recorded as
        ``env_spec`` so ``MinariDataset.recover_environment()`` works; None leaves it out.
    :param tier: export only this tier's episodes (default: all).
    :param author, author_email, algorithm_name, code_permalink, description,
        ref_min_score, ref_max_score: optional Minari metadata, stored when not None.
    :return: the dataset folder ``out_root / dataset_id``.
    """
    pool_h5, out_root = Path(pool_h5), Path(out_root)
    check_dataset_id(dataset_id)
    target = out_root / dataset_id
    if target.exists():
        raise InputError(f"{target}: already exists; refusing to overwrite it")
    for role, space in (("observation", observation_space), ("action", action_space)):
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise InputError(f"the {role} space must be a flat gymnasium Box, got {space}")
    metadata: dict[str, Any] = {
        "dataset_id": dataset_id,
        "total_episodes": 0,
        "total_steps": 0,
        "data_format": "hdf5",
        "jpeg_encoding": False,
        "observation_space": serialise_box(observation_space),
        "action_space": serialise_box(action_space),
    }
    if env_id is not None:
        metadata["env_spec"] = _env_spec_json(env_id, env_kwargs or {})
    elif env_kwargs:
        raise InputError("env_kwargs given without env_id")
    optional = {"code_permalink": code_permalink, "author": [author] if author is not None else None,
                "author_email": [author_email] if author_email is not None else None,
                "algorithm_name": algorithm_name, "description": description}
    metadata.update({key: value for key, value in optional.items() if value is not None})
    metadata["minari_version"] = MINARI_VERSION

    try:
        target.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"{target.parent}: cannot create it ({exc.strerror})") from None
    tmp = target.parent / f".{target.name}.{secrets.token_hex(4)}.tmp"
    try:
        (tmp / "data").mkdir(parents=True)
        main = tmp / "data" / "main_data.hdf5"
        episodes, steps = _copy_episodes(pool_h5, main, tier, observation_space.shape[0], action_space.shape[0])
        metadata["total_episodes"], metadata["total_steps"] = episodes, steps
        metadata["dataset_size"] = float(np.round(main.stat().st_size / 1e6, 1))
        for key, value in (("ref_min_score", ref_min_score), ("ref_max_score", ref_max_score)):
            if value is not None:
                metadata[key] = float(value)
        with (tmp / "data" / "metadata.json").open("x") as stream:
            json.dump(metadata, stream)
        if target.exists():
            raise InputError(f"{target}: created by someone else while exporting; not replaced")
        try:
            os.rename(tmp, target)
        except OSError as exc:
            raise InputError(f"{target}: cannot move the export into place ({exc.strerror})") from None
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError):  # a full disk, a read-only folder: bad input, and nothing is left behind
            raise InputError(f"{target}: cannot write the export ({exc.strerror or exc})") from None
        raise
    _add_namespace_files(out_root, dataset_id)
    return target


def _env_spec_json(env_id: str, env_kwargs: dict[str, Any]) -> str:
    try:
        spec = gym.spec(env_id)
    except gym.error.Error as error:
        raise InputError(f"unknown env id {env_id!r}: {str(error).splitlines()[0]}") from None
    spec = dataclasses.replace(spec, kwargs={**spec.kwargs, **env_kwargs})
    try:
        return spec.to_json()
    except (TypeError, ValueError) as error:
        raise InputError(f"env {env_id!r}: kwargs are not JSON-serialisable ({error})") from None


def _copy_episodes(pool_h5: Path, main: Path, tier: str | None, obs_dim: int, act_dim: int) -> tuple[int, int]:
    """Copy the selected episodes of the pool into ``main`` as episode_0 ..; return (episodes, steps)."""
    with pool_hdf5._open(pool_h5) as source:
        selected = []
        for eid in pool_hdf5._ids(source):
            group, steps = pool_hdf5._group(source, eid)
            if tier is None or pool_hdf5._text(group.attrs.get("tier", "")) == tier:
                dims = (group["observations"].shape[1], group["actions"].shape[1])
                if dims != (obs_dim, act_dim):
                    raise InputError(f"{pool_h5}: episode {eid} has obs/act dims {dims}; the spaces "
                                     f"given have ({obs_dim}, {act_dim})")
                selected.append((eid, group, steps))
        if not selected:
            which = f"of tier {tier!r}" if tier is not None else "at all"
            raise InputError(f"{pool_h5}: no episodes {which}; nothing to export")
        # as Minari creates its file: creation order tracked on the root
        with h5py.File(main, "x", libver="earliest", track_order=True) as out:
            for new_id, (eid, group, _) in enumerate(selected):
                name = f"episode_{new_id}"
                source.copy(group, out, name=name)
                out[name].attrs["id"] = np.int64(new_id)
                out[name].attrs["pool_episode_id"] = np.int64(eid)
    return len(selected), int(sum(steps for _, _, steps in selected))


def _add_namespace_files(out_root: Path, value: str) -> None:
    parts = value.split("/")[:-1]
    for depth in range(1, len(parts) + 1):
        marker = out_root.joinpath(*parts[:depth], _NAMESPACE_FILE)
        if not marker.exists():
            try:
                with marker.open("x") as stream:
                    json.dump({}, stream)
            except FileExistsError:
                pass
