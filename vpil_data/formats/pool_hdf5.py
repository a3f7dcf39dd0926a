"""A pool's ``trajectories.h5``: episodes in Minari's HDF5 episode layout, byte-reproducible.

Layout (what ``minari`` 0.5's ``HDF5Storage`` writes and reads, plus two vpil attributes):

* no file-level attributes (Minari keeps its metadata in ``metadata.json``, not in the
  file); the root group tracks link creation order, as Minari's does;
* one group ``episode_{id}`` per episode, with int64 attributes ``id``, ``seed`` and
  ``total_steps`` (``T``), and the vpil attributes ``tier`` and ``demonstrator``
  (fixed-length UTF-8 strings);
* in each group the datasets ``observations`` (T + 1, obs_dim) float64, ``actions``
  (T, act_dim) float32, ``rewards`` (T,) float64, ``terminations`` and ``truncations``
  (T,) bool (HDF5's enum of int8, as h5py stores numpy bools), all chunked and resizable
  along the first axis (``maxshape=(None, ...)``) like Minari's; and an empty ``infos``
  group.

So ``data/main_data.hdf5`` of a Minari dataset can be a copy of this file (see
:mod:`vpil_data.formats.minari_export`) and :func:`read_episode` reads a Minari file that
carries the vpil attributes.

Byte reproducibility. The same episodes added in the same order give a byte-identical
file, across runs and processes: no object stores a timestamp (``track_times=False`` on
datasets; groups are created with ``obj_track_times`` off), chunk shapes are a fixed
function of each dataset's shape and dtype, no filter is applied, and attributes are
written in a fixed order. Without a compression filter the bytes depend only on the
HDF5 library's layout, not on the zlib build that gzip would go through (stock zlib and
zlib-ng, which some HDF5 builds link, emit different deflate streams for the same input).

No compression, rather than gzip or lzf: float64 MuJoCo states are close to
incompressible (their low mantissa bits are noise). Measured on Hopper-v5 (h5py 3.16,
HDF5 2.0, 100 episodes x 1000 steps, one chunk per dataset, with byte shuffle):
uncompressed 11.7 MB, read 0.115 s; gzip-4 10.4 MB (-12 %), read 0.164 s (+43 %);
lzf 11.0 MB (-7 %), read 0.147 s (+28 %), and lzf is an h5py-only filter that other
HDF5 readers of the Minari export could not decode. On short random-policy episodes
gzip saved 2 %. Every option was byte-stable; none paid for its read cost.

Writing is atomic: :class:`PoolWriter` streams into a temporary file next to the target
and renames it into place on :meth:`PoolWriter.close`, so ``trajectories.h5`` is either
absent or complete. Readers raise :class:`InputError` naming the file for a missing,
truncated, non-HDF5 or malformed file.
"""

from __future__ import annotations

import os
import re
import secrets
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import Any

import h5py
import numpy as np

from vpil_data.errors import InputError
from vpil_data.formats.episode import Episode

#: Datasets of every episode group: the dtype stored, the rows they hold, their rank.
DATASETS: dict[str, tuple[np.dtype, str, int]] = {
    "observations": (np.dtype(np.float64), "T+1", 2),
    "actions": (np.dtype(np.float32), "T", 2),
    "rewards": (np.dtype(np.float64), "T", 1),
    "terminations": (np.dtype(np.bool_), "T", 1),
    "truncations": (np.dtype(np.bool_), "T", 1),
}

# Chunks hold whole episodes up to this many bytes (a 1000-step Hopper episode's
# observations are 88 KB: one chunk), which is also HDF5's default chunk cache size.
_CHUNK_BYTES = 1 << 20
_GROUP_NAME = re.compile(r"episode_(0|[1-9][0-9]*)")
_INT64_MAX = np.iinfo(np.int64).max
_INT64_MIN = np.iinfo(np.int64).min
# what h5py raises for a damaged file or a missing object (ValueError, TypeError: a garbled type or
# message, a tier that is not UTF-8; InputError, a ValueError, is re-raised before),
# turned into InputError
_CORRUPT = (OSError, KeyError, RuntimeError, ValueError, TypeError)


# -- writing ------------------------------------------------------------------------------


class PoolWriter:
    """Write a new pool file one episode at a time (a context manager).

    ``with PoolWriter(path) as writer: writer.add(episode)`` adds each episode to the file
    being built in memory (about the pool's size on disk: 0.1 GB for 300 Hopper episodes);
    leaving the block normally writes it and renames it to ``path``, leaving it by an exception
    removes it. A full disk is an ``OSError`` of the write, never a half-written file.

    :param path: the file to create; it must not exist and its folder must.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if self.path.exists():
            raise InputError(f"{self.path}: already exists; refusing to overwrite it")
        if not self.path.parent.is_dir():
            raise InputError(f"{self.path}: folder {self.path.parent} does not exist")
        self._tmp = self.path.with_name(f".{self.path.name}.{secrets.token_hex(4)}.tmp")
        # libver "earliest": the oldest object formats that hold this content, so any
        # HDF5 >= 1.8 reads the file; track_order on the root as Minari opens its file.
        # Built in memory (HDF5's core driver) and written
        # in one go at close: HDF5 that meets a full disk mid-file can crash the process when
        # the file is closed, where a plain write fails with an error that says so.
        try:
            fd = os.open(self._tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            os.close(fd)
            self._file: h5py.File | None = h5py.File("pool.h5", "w", driver="core", backing_store=False,
                                                     libver="earliest", track_order=True)
        except OSError as exc:
            self._tmp.unlink(missing_ok=True)
            raise InputError(f"{self.path}: cannot create it ({_reason(exc)})") from None
        self._ids: set[int] = set()
        self._dims: tuple[int, int] | None = None
        #: episodes and steps written so far
        self.episodes = 0
        self.total_steps = 0

    def add(self, episode: Episode) -> None:
        """Write one episode as group ``episode_{episode.episode_id}``.

        Arrays are stored in the dtypes of :data:`DATASETS` (observations as float64,
        actions as float32). Raises ``ValueError`` for an episode that breaks the
        :class:`Episode` contract: a repeated or negative id, inconsistent lengths, an
        obs/act dimension other than the first episode's, a termination or truncation
        before the last step.
        """
        if self._file is None:
            raise ValueError(f"{self.path}: writer is closed")
        arrays = _checked_arrays(episode, self._dims)
        eid = int(episode.episode_id)
        if eid < 0 or eid in self._ids:
            raise ValueError(f"episode id {eid} is negative or already in the pool")
        if not _INT64_MIN <= int(episode.seed) <= _INT64_MAX:
            raise ValueError(f"episode {eid}: seed {episode.seed} does not fit in int64")
        steps = arrays["actions"].shape[0]
        group = _new_group(self._file, f"episode_{eid}")
        # Minari's attributes first, in Minari's order, then vpil's
        group.attrs["id"] = np.int64(eid)
        group.attrs["seed"] = np.int64(episode.seed)
        group.attrs["total_steps"] = np.int64(steps)
        _put_text(group, "tier", episode.tier)
        _put_text(group, "demonstrator", episode.demonstrator)
        for name, data in arrays.items():
            _put(group, name, data)
        _new_group(group, "infos")
        self._ids.add(eid)
        self._dims = (arrays["observations"].shape[1], arrays["actions"].shape[1])
        self.episodes += 1
        self.total_steps += steps

    def close(self) -> None:
        """Finish the file and rename it to ``path``; a second call does nothing."""
        if self._file is None:
            return
        self._file.flush()
        image = self._file.id.get_file_image()
        self._file.close()
        self._file = None
        try:
            fd = os.open(self._tmp, os.O_WRONLY | os.O_TRUNC)
            try:
                view = memoryview(image)
                while view:
                    view = view[os.write(fd, view):]
                os.fsync(fd)
            finally:
                os.close(fd)
            if self.path.exists():
                raise InputError(f"{self.path}: created by someone else while writing; not replaced")
            os.replace(self._tmp, self.path)
        except BaseException:
            self._tmp.unlink(missing_ok=True)
            raise

    def abort(self) -> None:
        """Drop the file being written; ``path`` is not created."""
        if self._file is not None:
            self._file.close()
            self._file = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> PoolWriter:
        return self

    def __exit__(self, kind: type[BaseException] | None, value: BaseException | None,
                 traceback: TracebackType | None) -> None:
        if kind is None:
            self.close()
        else:
            self.abort()


def write_pool(path: Path, episodes: Iterable[Episode]) -> int:
    """Write ``episodes`` (consumed lazily) to a new pool file; return how many."""
    with PoolWriter(path) as writer:
        for episode in episodes:
            writer.add(episode)
    return writer.episodes


def _checked_arrays(episode: Episode, dims: tuple[int, int] | None) -> dict[str, np.ndarray]:
    eid = episode.episode_id
    arrays = {name: np.ascontiguousarray(getattr(episode, name), dtype=dtype)
              for name, (dtype, _, _) in DATASETS.items()}
    obs, actions = arrays["observations"], arrays["actions"]
    if obs.ndim != 2 or actions.ndim != 2:
        raise ValueError(f"episode {eid}: observations and actions must be 2-D, got shapes "
                         f"{obs.shape} and {actions.shape}")
    steps = actions.shape[0]
    if obs.shape[0] != steps + 1:
        raise ValueError(f"episode {eid}: {obs.shape[0]} observations for {steps} actions (need T + 1)")
    for name in ("rewards", "terminations", "truncations"):
        if arrays[name].shape != (steps,):
            raise ValueError(f"episode {eid}: {name} has shape {arrays[name].shape}, expected ({steps},)")
        if name != "rewards" and arrays[name][:-1].any():
            raise ValueError(f"episode {eid}: {name} is true before the last step")
    if dims is not None and (obs.shape[1], actions.shape[1]) != dims:
        raise ValueError(f"episode {eid}: obs/act dims {(obs.shape[1], actions.shape[1])} differ from "
                         f"the pool's {dims}")
    return arrays


def _new_group(parent: h5py.Group, name: str) -> h5py.Group:
    """A group whose object header stores no timestamps."""
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    return h5py.Group(h5py.h5g.create(parent.id, name.encode("ascii"), gcpl=gcpl))


def _put_text(group: h5py.Group, name: str, value: str) -> None:
    """A fixed-length UTF-8 string attribute.

    Fixed length, not h5py's default variable length: a variable-length string lives in
    the file's global heap behind an address, and reading one from a damaged file can
    crash the HDF5 library (seen with flipped bytes); a fixed-length one sits inside the
    attribute's own message.
    """
    data = str(value).encode("utf-8")
    group.attrs.create(name, np.array(data, dtype=h5py.string_dtype("utf-8", max(1, len(data)))))


def _put(group: h5py.Group, name: str, data: np.ndarray) -> None:
    row_bytes = data.dtype.itemsize * int(np.prod(data.shape[1:], dtype=np.int64))
    rows = max(1, min(data.shape[0], _CHUNK_BYTES // max(1, row_bytes)))
    group.create_dataset(name, data=data, chunks=(rows, *data.shape[1:]),
                         maxshape=(None, *data.shape[1:]), track_times=False)


# -- reading ------------------------------------------------------------------------------


@contextmanager
def _open(path: Path) -> Iterator[h5py.File]:
    """Open a pool file read-only; errors reading it inside the block become InputError."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    try:
        # locking off: pool files are renamed into place whole, never written in place
        file = h5py.File(path, "r", locking=False)
    except OSError as exc:
        raise InputError(f"{path}: not a readable HDF5 file ({_reason(exc)})") from None
    with file:
        try:
            yield file
        except InputError:
            raise
        except _CORRUPT as exc:
            raise InputError(f"{path}: corrupt pool file ({type(exc).__name__}: {_reason(exc)})") from None


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _ids(file: h5py.File) -> list[int]:
    ids = []
    for name in file.keys():
        match = _GROUP_NAME.fullmatch(name)
        if match is None:
            raise InputError(f"{file.filename}: not a pool file (unexpected object {name!r} at its root)")
        ids.append(int(match.group(1)))
    return sorted(ids)


def _inside(parent: h5py.h5g.GroupID, name: bytes, where: str) -> None:
    """Refuse a link that can lead out of the file: vpil follows hard links only.

    An external link (or a soft link, which vpil never writes) can name an object in any
    file on the machine; following it would read, print or export bytes from outside the
    store as if they were the pool's.
    """
    link_type = parent.links.get_info(name).type
    if link_type != h5py.h5l.TYPE_HARD:
        kind = "an external link" if link_type == h5py.h5l.TYPE_EXTERNAL else "a soft link"
        raise InputError(f"{where}: {name.decode(errors='replace')!r} is {kind}; a pool file holds its data itself")


def _stored_inside(dataset: h5py.h5d.DatasetID, where: str) -> None:
    """Refuse a dataset whose bytes live in other files (external storage, a virtual dataset)."""
    plist = dataset.get_create_plist()
    if plist.get_layout() == h5py.h5d.VIRTUAL:
        raise InputError(f"{where} is a virtual dataset (its data lives in other files); a pool file holds its data itself")
    if plist.get_external_count():
        raise InputError(f"{where} keeps its data in an external file; a pool file holds its data itself")


MAX_EPISODE_STEPS = 10_000_000
"""The longest episode a pool file may declare (vpil's envs end theirs at 1,000 steps): a
damaged or hostile count is refused before anything is allocated for it."""


def _group(file: h5py.File, episode_id: int) -> tuple[h5py.Group, int]:
    """The group of one episode and its T, after checking its links, storage and datasets' shapes."""
    name = f"episode_{int(episode_id)}".encode()
    where = f"{file.filename}: episode {episode_id}"
    if not file.id.links.exists(name):
        raise InputError(f"{file.filename}: no episode {episode_id}")
    _inside(file.id, name, file.filename)
    group = file.get(name.decode())
    if not isinstance(group, h5py.Group):
        raise InputError(f"{file.filename}: no episode {episode_id}")
    for member in group.keys():  # every object in the group: the Minari export copies them all
        _inside(group.id, member.encode(), where)
        if isinstance(group[member], h5py.Dataset):
            _stored_inside(group[member].id, f"{where}: {member}")
    for name in ("id", "total_steps"):
        if name not in group.attrs:
            raise InputError(f"{where} has no {name!r} attribute")
    steps = int(group.attrs["total_steps"])
    if not 0 <= steps <= MAX_EPISODE_STEPS:
        raise InputError(f"{where}: total_steps {steps:,} is outside 0 to {MAX_EPISODE_STEPS:,}")
    if int(group.attrs["id"]) != int(episode_id):
        raise InputError(f"{where} has id attribute {int(group.attrs['id'])}")
    for name, (_, rows, ndim) in DATASETS.items():
        dataset = group.get(name)
        if not isinstance(dataset, h5py.Dataset):
            raise InputError(f"{where} has no {name!r} dataset")
        want = steps + 1 if rows == "T+1" else steps
        if dataset.ndim != ndim or dataset.shape[0] != want:
            raise InputError(f"{where}: {name} has shape {dataset.shape}, expected {want} rows "
                             f"({rows}, T = {steps}) and {ndim} dimension(s)")
        stored = dataset.id.get_storage_size()
        if dataset.nbytes > max(_CHUNK_BYTES, 64 * stored):  # declared far beyond what is there: sparse chunks
            raise InputError(f"{where}: {name} declares {dataset.nbytes:,} bytes but stores {stored:,}; "
                             "a pool file holds every step it declares")
    return group, steps


def _episode(file: h5py.File, episode_id: int) -> Episode:
    group, _ = _group(file, episode_id)
    for name in ("seed", "tier", "demonstrator"):
        if name not in group.attrs:
            raise InputError(f"{file.filename}: episode {episode_id} has no {name!r} attribute; not a vpil pool")
    return Episode(
        episode_id=int(episode_id),
        seed=int(group.attrs["seed"]),
        tier=_text(group.attrs["tier"]),
        demonstrator=_text(group.attrs["demonstrator"]),
        **{name: group[name][()] for name in DATASETS},
    )


def _text(value: Any) -> str:
    return value.decode("utf-8") if isinstance(value, bytes) else str(value)


def episode_ids(path: Path) -> list[int]:
    """The ids of the episodes in a pool file, ascending."""
    with _open(path) as file:
        return _ids(file)


def read_episode(path: Path, episode_id: int) -> Episode:
    """One episode of a pool file; InputError when there is no such episode."""
    with _open(path) as file:
        return _episode(file, episode_id)


def iter_episodes(path: Path) -> Iterator[Episode]:
    """Every episode of a pool file in ascending id order, one in memory at a time."""
    with _open(path) as file:
        for eid in _ids(file):
            yield _episode(file, eid)


def read_transitions(path: Path, episode_ids: Iterable[int] | None = None) -> dict[str, np.ndarray]:
    """The aligned state-action pairs ``(observations[t], actions[t])``, ``t < T``, of episodes.

    Each episode's two datasets are read once, whole, straight into the output arrays
    (no per-step work); the last observation of every episode (row ``T``) is left out.
    This goes through h5py's low-level API: its high-level objects cost ~0.2 ms each to
    open, more than reading a 1000-step episode.

    :param path: the pool file.
    :param episode_ids: the episodes, in the order their rows are concatenated (default:
        all, ascending); an id may repeat.
    :return: ``observations`` (N, obs_dim) float64, ``actions`` (N, act_dim) float32,
        ``episode_ids`` (N,) int64, ``steps`` (N,) int64 (the ``t`` of each row) and
        ``trajectories`` (N,) int64 (the position of the row's episode in ``episode_ids``,
        so the copies of a repeated id are told apart), where N is the sum of the episodes' T.
    """
    with _open(path) as file:
        ids = _ids(file) if episode_ids is None else [int(i) for i in episode_ids]
        episodes = []  # every shape is checked before anything is allocated
        for eid in ids:
            group, steps = _open_group(file, eid)
            episodes.append((steps, _dataset(file, eid, group, steps, "observations"),
                             _dataset(file, eid, group, steps, "actions")))
        lengths = np.array([steps for steps, _, _ in episodes], dtype=np.int64)
        total = int(lengths.sum())
        obs_dim, act_dim = (episodes[0][1].shape[1], episodes[0][2].shape[1]) if episodes else (0, 0)
        for eid, (_, obs, act) in zip(ids, episodes):
            if (obs.shape[1], act.shape[1]) != (obs_dim, act_dim):
                raise InputError(f"{file.filename}: episode {eid} has obs/act dims different from "
                                 f"episode {ids[0]}'s ({obs_dim}, {act_dim})")
        # one spare row: each episode's T + 1 observations are read whole (a partial
        # hyperslab read is ~3x slower) and its last one is overwritten by the next episode
        observations = np.empty((total + 1, obs_dim), dtype=np.float64)
        actions = np.empty((total, act_dim), dtype=np.float32)
        start = 0
        for steps, obs, act in episodes:
            obs.read(h5py.h5s.ALL, h5py.h5s.ALL, observations[start:start + steps + 1])
            if steps:
                act.read(h5py.h5s.ALL, h5py.h5s.ALL, actions[start:start + steps])
            start += steps
    offsets = np.cumsum(lengths) - lengths
    return {
        "observations": observations[:total],
        "actions": actions,
        "episode_ids": np.repeat(np.asarray(ids, dtype=np.int64), lengths),
        "steps": np.arange(total, dtype=np.int64) - np.repeat(offsets, lengths),
        "trajectories": np.repeat(np.arange(len(ids), dtype=np.int64), lengths),
    }


def _open_group(file: h5py.File, episode_id: int) -> tuple[h5py.h5g.GroupID, int]:
    """The low-level group of one episode and its T (``total_steps``)."""
    name = f"episode_{int(episode_id)}".encode()
    if not file.id.links.exists(name):
        raise InputError(f"{file.filename}: no episode {episode_id}")
    _inside(file.id, name, file.filename)
    group = h5py.h5g.open(file.id, name)
    if not h5py.h5a.exists(group, b"total_steps"):
        raise InputError(f"{file.filename}: episode {episode_id} has no 'total_steps' attribute")
    attr = h5py.h5a.open(group, b"total_steps")
    value = np.zeros(attr.shape, dtype=np.int64)
    attr.read(value)
    if value.size != 1 or value.reshape(-1)[0] < 0:
        raise InputError(f"{file.filename}: episode {episode_id} has total_steps {value.tolist()}")
    return group, int(value.reshape(-1)[0])


def _dataset(file: h5py.File, episode_id: int, group: h5py.h5g.GroupID, steps: int,
             name: str) -> h5py.h5d.DatasetID:
    """A low-level dataset of an episode, checked to have its rank and rows."""
    _, rows, ndim = DATASETS[name]
    want = steps + 1 if rows == "T+1" else steps
    where = f"{file.filename}: episode {episode_id}"
    if not group.links.exists(name.encode()):
        raise InputError(f"{where} has no {name!r} dataset")
    _inside(group, name.encode(), where)
    dataset = h5py.h5d.open(group, name.encode())
    _stored_inside(dataset, f"{where}: {name}")
    if len(dataset.shape) != ndim or dataset.shape[0] != want:
        raise InputError(f"{file.filename}: episode {episode_id}: {name} has shape {dataset.shape}, "
                         f"expected {want} rows ({rows}, T = {steps}) and {ndim} dimension(s)")
    return dataset


def _text_attr(file: h5py.File, episode_id: int, group: h5py.h5g.GroupID, name: str) -> str:
    if not h5py.h5a.exists(group, name.encode()):
        raise InputError(f"{file.filename}: episode {episode_id} has no {name!r} attribute; not a vpil pool")
    attr = h5py.h5a.open(group, name.encode())
    if attr.dtype.kind != "S" or attr.shape != ():  # not as PoolWriter writes it: the slow path
        return _text(h5py.Group(group).attrs[name])
    value = np.empty((), dtype=attr.dtype)
    attr.read(value)
    return _text(value.item())


def summarise(path: Path) -> dict[str, Any]:
    """What is in a pool file, as a JSON-ready dict, computed from the file.

    :return: ``file``, ``size_bytes``, ``episodes``, ``total_steps``; ``datasets``:
        ``{name: {"dtype", "shape"}}`` with the first axis written generically (``"T+1"``
        or ``"T"``), e.g. ``observations: {"dtype": "float64", "shape": ["T+1", 11]}``;
        ``returns`` and ``lengths``: ``{tier: {"count", "mean", "std", "min", "max"}}``
        (population std, ddof 0), tiers sorted by name.
    """
    path = Path(path)
    with _open(path) as file:
        ids = _ids(file)
        datasets: dict[str, dict[str, Any]] = {}
        per_tier: dict[str, tuple[list[float], list[int]]] = {}
        for eid in ids:  # low-level calls, as in read_transitions: ~4x faster than h5py's objects
            group, steps = _open_group(file, eid)
            for name, (_, rows, _) in DATASETS.items():
                dataset = _dataset(file, eid, group, steps, name)
                entry = {"dtype": str(dataset.dtype), "shape": [rows, *dataset.shape[1:]]}
                if datasets.setdefault(name, entry) != entry:
                    raise InputError(f"{path}: episode {eid}: {name} is {entry}, episode {ids[0]}'s "
                                     f"is {datasets[name]}")
                if name == "rewards":
                    rewards = np.empty(steps, dtype=np.float64)
                    if steps:
                        dataset.read(h5py.h5s.ALL, h5py.h5s.ALL, rewards)
            returns, lengths = per_tier.setdefault(_text_attr(file, eid, group, "tier"), ([], []))
            returns.append(float(rewards.sum()))
            lengths.append(steps)
    return {
        "file": str(path),
        "size_bytes": path.stat().st_size,
        "episodes": len(ids),
        "total_steps": int(sum(sum(lengths) for _, lengths in per_tier.values())),
        "datasets": datasets,
        "returns": {tier: _stats(per_tier[tier][0]) for tier in sorted(per_tier)},
        "lengths": {tier: _stats(per_tier[tier][1]) for tier in sorted(per_tier)},
    }


def _stats(values: list[float] | list[int]) -> dict[str, float | int]:
    array = np.asarray(values, dtype=np.float64)
    kind = int if all(isinstance(v, int) for v in values) else float
    return {"count": int(array.size), "mean": float(array.mean()), "std": float(array.std()),
            "min": kind(min(values)), "max": kind(max(values))}
