"""One person labelling a list of pairs: the answers file, resume and undo, no web.

Every answer is one line of the human-labels format (``schemas/human-labels.schema.json``:
``left``, ``right``, ``verdict``, ``annotator``, ``time``) appended to the person's file and
fsynced before the answer is acknowledged, so a crash, a closed tab or a killed server loses
nothing that was confirmed; the file is what ``vpil annotate --labels`` reads. Pairs are
answered in order: the file's lines are the first pairs of the list, which is how a restarted
server finds where the person stopped (and how it refuses a file made for other pairs).
Undo removes the last line by truncating the file to where it began (fsynced too).

What the page may learn is limited to what a labeller needs: an opaque key per pair and the
rendered frames. Tiers and returns, the ground truth, never leave the pool, and neither do
episode ids, which a pool hands out tier by tier.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import secrets
import threading
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Collection

from vpil_data.errors import InputError
from vpil_data.formats.labels import ANNOTATOR_JOIN, VERDICTS, read_labels

ANNOTATOR_MAX = 100  # the schema's maxLength


@dataclass(frozen=True)
class LabelPair:
    """Pair ``index`` of a session: two pool episode ids shown left and right."""

    index: int
    left: int
    right: int


class AnswerRejected(ValueError):
    """An answer or undo the session refuses; nothing written.

    ``conflict`` marks one that is well formed but does not fit the session's state (another
    pair, a stale page, a file changed on disk), as opposed to a malformed one.
    """

    def __init__(self, message: str, conflict: bool = True) -> None:
        super().__init__(message)
        self.conflict = conflict


class LabelSession:
    """The pairs one annotator is asked about and the answers file they go to.

    The file stays open and locked (``flock``) while the session lives, so a second server on
    the same file is refused, and before every append and undo the path is checked to name the
    same file (its inode) at the size the session left it, so an edit or a replacement behind
    the session's back is refused rather than truncated over or written where no one reads it. Call :meth:`close`
    (or use the session as a context manager) to release it.

    :param pairs: ``(left, right)`` episode ids, in the order they are shown.
    :param out: the answers file (JSONL); created when missing, resumed when present.
    :param annotator: the person's name, written on every line.
    :param episode_ids: the pool's episode ids, against which ``out`` is checked.
    :raises InputError: for a bad annotator name, an ``out`` that is not ``.jsonl``, is locked
        by another session, or is not a prefix of these pairs' answers by this annotator.
    """

    def __init__(self, pairs: list[tuple[int, int]], out: Path, annotator: str, episode_ids: Collection[int]) -> None:
        annotator = annotator.strip()
        if not annotator or len(annotator) > ANNOTATOR_MAX or ANNOTATOR_JOIN in annotator:
            raise InputError(f"--annotator must be a name of 1 to {ANNOTATOR_MAX} characters without "
                             f"{ANNOTATOR_JOIN!r} (it joins names when annotate combines files)")
        self.pairs = [LabelPair(i, int(left), int(right)) for i, (left, right) in enumerate(pairs)]
        self.out, self.annotator = Path(out), annotator
        if self.out.suffix.lower() != ".jsonl":
            raise InputError(f"--out {self.out}: the answers file is JSONL; name it *.jsonl")
        self._secret = secrets.token_bytes(16)
        self._lock = threading.Lock()
        self._line_starts: list[int] = []
        if self.out.exists() and self.out.stat().st_size > 0:
            self._resume(episode_ids)
        try:
            self._descriptor = os.open(self.out, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
        except OSError as error:
            raise InputError(f"cannot write the answers file {self.out}: {error.strerror}") from None
        try:
            fcntl.flock(self._descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self._descriptor)
            raise InputError(f"{self.out} is being written by another vpil label serve; use another --out") from None
        self._end = os.fstat(self._descriptor).st_size

    def _resume(self, episode_ids: Collection[int]) -> None:
        labels = read_labels(self.out, episode_ids)
        for label, pair in zip(labels, self.pairs):
            if (label.left, label.right) != (pair.left, pair.right) or label.annotator != self.annotator:
                raise InputError(f"{self.out} line {label.line} answers ({label.left}, {label.right}) by "
                                 f"{label.annotator or 'nobody'}, not pair {pair.index + 1} ({pair.left}, {pair.right}) "
                                 f"by {self.annotator}: it was made for other pairs or another person; use another --out")
        if len(labels) > len(self.pairs):
            raise InputError(f"{self.out} has {len(labels)} answers for {len(self.pairs)} pairs; use another --out")
        data = self.out.read_bytes()
        if not data.endswith(b"\n"):
            raise InputError(f"{self.out} does not end with a newline: its last line is cut; mend it or use another --out")
        starts = [0] + [i + 1 for i, byte in enumerate(data) if byte == 0x0A][:-1]
        # blank lines are not answers (read_labels skips them too)
        self._line_starts = [s for s in starts if data[s:data.index(b"\n", s)].strip()]
        assert len(self._line_starts) == len(labels)

    # -- state ----------------------------------------------------------------------------
    @property
    def done(self) -> int:
        return len(self._line_starts)

    @property
    def current(self) -> LabelPair | None:
        """The pair to answer next, None when every pair is answered."""
        return self.pairs[self.done] if self.done < len(self.pairs) else None

    def key(self, pair: LabelPair) -> str:
        """What the page calls ``pair``: opaque, so the page never learns episode ids (a pool
        numbers its episodes tier by tier, so an id would tell the tier)."""
        digest = hashlib.sha256(self._secret + f"{pair.index}:{pair.left}:{pair.right}".encode())
        return digest.hexdigest()[:16]

    def state(self) -> dict:
        current = self.current
        return {"annotator": self.annotator, "total": len(self.pairs), "done": self.done,
                "pair": None if current is None else {"index": current.index, "key": self.key(current)}}

    # -- answers --------------------------------------------------------------------------
    def answer(self, index: int, key: str, verdict: str) -> dict:
        """Record ``verdict`` on pair ``index`` (the current one, named by its :meth:`key`); durable on return.

        :raises AnswerRejected: for a verdict not in ``left``, ``right``, ``tie``, another pair
            than the current one, a key that is not that pair's (a stale page), or an answers
            file changed on disk.
        """
        if verdict not in VERDICTS:
            raise AnswerRejected(f"verdict must be one of {', '.join(VERDICTS)}, got {verdict!r}", conflict=False)
        with self._lock:
            current = self.current
            if current is None:
                raise AnswerRejected(f"all {len(self.pairs)} pairs are answered")
            if index != current.index:
                raise AnswerRejected(f"pair {index} is not the one being asked (pair {current.index}); reload the page")
            if key != self.key(current):
                raise AnswerRejected(f"pair {index} is not the pair this page shows; reload the page")
            row = {"left": current.left, "right": current.right, "verdict": verdict, "annotator": self.annotator,
                   "time": datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")}
            self._append((json.dumps(row) + "\n").encode())
            return self.state()

    def undo(self, done: int) -> dict:
        """Remove the last answer (its line, truncated away and fsynced).

        :param done: how many answers the page believes there are, so that a stale page
            cannot undo an answer it never showed.
        :raises AnswerRejected: when there is nothing to undo, ``done`` is not the count, or the
            answers file changed on disk.
        """
        with self._lock:
            if done != self.done:
                raise AnswerRejected(f"the page shows {done} answers, the file has {self.done}; reload the page")
            if not self._line_starts:
                raise AnswerRejected("nothing to undo")
            self._check_unchanged()
            start = self._line_starts[-1]
            os.ftruncate(self._descriptor, start)
            os.fsync(self._descriptor)
            self._line_starts.pop()
            self._end = start
            return self.state()

    def _check_unchanged(self) -> None:
        """Refuse unless the path still names the file this session holds, at the size it left it:
        an editor or a sync tool that replaces the file by rename leaves the session writing to
        a file no one can see."""
        held = os.fstat(self._descriptor)
        try:
            named = os.stat(self.out)
        except OSError:
            named = None
        if named is None or (named.st_dev, named.st_ino) != (held.st_dev, held.st_ino) or held.st_size != self._end:
            raise AnswerRejected(f"{self.out} changed on disk while this session wrote it; restart vpil label serve")

    def _append(self, line: bytes) -> None:
        self._check_unchanged()
        start = self._end
        try:
            written = os.write(self._descriptor, line)
            if written != len(line):
                raise OSError(f"wrote {written} of {len(line)} bytes")
            os.fsync(self._descriptor)
        except OSError as error:  # a full disk: leave the file as it was, say so
            os.ftruncate(self._descriptor, start)
            raise AnswersFileError(f"cannot write to {self.out}: {getattr(error, 'strerror', None) or error}") from None
        if start == 0:  # the new name must survive a crash too
            folder = os.open(self.out.parent, os.O_RDONLY)
            try:
                os.fsync(folder)
            finally:
                os.close(folder)
        self._line_starts.append(start)
        self._end = start + len(line)

    # -- lifetime --------------------------------------------------------------------------
    def close(self) -> None:
        """Release the answers file (its lock and descriptor); idempotent."""
        if self._descriptor >= 0:
            os.close(self._descriptor)
            self._descriptor = -1

    def __enter__(self) -> "LabelSession":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AnswersFileError(RuntimeError):
    """The answers file could not be written (the disk, not the answer); nothing was kept."""
