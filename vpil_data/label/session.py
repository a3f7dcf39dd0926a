"""One person labelling a list of pairs: the answers file, resume and undo, no web.

Every answer is one line of the human-labels format (``schemas/human-labels.schema.json``:
``left``, ``right``, ``verdict``, ``annotator``, ``time``) appended to the person's file and
fsynced before the answer is acknowledged, so a crash, a closed tab or a killed server loses
nothing that was confirmed; the file is what ``vpil annotate --labels`` reads. Pairs are
answered in order: the file's lines are the first pairs of the list, which is how a restarted
server finds where the person stopped (and how it refuses a file made for other pairs).
Undo removes the last line by truncating the file to where it began (fsynced too).

What the page may learn is limited to what a labeller needs: the pair's two episode ids and
their rendered frames. Tiers and returns, the ground truth, never leave the pool.
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Collection

from vpil_data.errors import InputError
from vpil_data.formats.labels import VERDICTS, read_labels

ANNOTATOR_MAX = 100  # the schema's maxLength


@dataclass(frozen=True)
class LabelPair:
    """Pair ``index`` of a session: two pool episode ids shown left and right."""

    index: int
    left: int
    right: int


class AnswerRejected(ValueError):
    """An answer the session refuses (not the current pair, a verdict not offered); nothing written."""


class LabelSession:
    """The pairs one annotator is asked about and the answers file they go to.

    :param pairs: ``(left, right)`` episode ids, in the order they are shown.
    :param out: the answers file (JSONL); created when missing, resumed when present.
    :param annotator: the person's name, written on every line.
    :param episode_ids: the pool's episode ids, against which ``out`` is checked.
    :raises InputError: for an empty annotator name, pairs that reuse an episode, or an
        existing ``out`` that is not a prefix of these pairs' answers by this annotator.
    """

    def __init__(self, pairs: list[tuple[int, int]], out: Path, annotator: str, episode_ids: Collection[int]) -> None:
        annotator = annotator.strip()
        if not annotator or len(annotator) > ANNOTATOR_MAX:
            raise InputError(f"--annotator must be a name of 1 to {ANNOTATOR_MAX} characters")
        self.pairs = [LabelPair(i, int(left), int(right)) for i, (left, right) in enumerate(pairs)]
        self.out, self.annotator = Path(out), annotator
        self._lock = threading.Lock()
        self._line_starts: list[int] = []
        if self.out.exists() and self.out.stat().st_size > 0:
            self._resume(episode_ids)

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
        self._line_starts = [s for s in starts if data[s:s + 1].strip()]  # blank lines are not answers

    # -- state ----------------------------------------------------------------------------
    @property
    def done(self) -> int:
        return len(self._line_starts)

    @property
    def current(self) -> LabelPair | None:
        """The pair to answer next, None when every pair is answered."""
        return self.pairs[self.done] if self.done < len(self.pairs) else None

    def state(self) -> dict:
        current = self.current
        return {"annotator": self.annotator, "total": len(self.pairs), "done": self.done,
                "pair": None if current is None else {"index": current.index, "left": current.left, "right": current.right}}

    # -- answers --------------------------------------------------------------------------
    def answer(self, index: int, verdict: str) -> dict:
        """Record ``verdict`` on pair ``index`` (which must be the current one); durable on return.

        :raises AnswerRejected: for another pair than the current one or a verdict not in
            ``left``, ``right``, ``tie``.
        """
        if verdict not in VERDICTS:
            raise AnswerRejected(f"verdict must be one of {', '.join(VERDICTS)}, got {verdict!r}")
        with self._lock:
            current = self.current
            if current is None:
                raise AnswerRejected(f"all {len(self.pairs)} pairs are answered")
            if index != current.index:
                raise AnswerRejected(f"pair {index} is not the one being asked (pair {current.index})")
            row = {"left": current.left, "right": current.right, "verdict": verdict, "annotator": self.annotator,
                   "time": datetime.now(timezone.utc).isoformat(timespec="seconds").replace("+00:00", "Z")}
            start = self._append((json.dumps(row) + "\n").encode())
            self._line_starts.append(start)
            return self.state()

    def undo(self) -> dict:
        """Remove the last answer (its line, truncated away and fsynced).

        :raises AnswerRejected: when there is nothing to undo.
        """
        with self._lock:
            if not self._line_starts:
                raise AnswerRejected("nothing to undo")
            start = self._line_starts[-1]
            with open(self.out, "r+b") as stream:
                stream.truncate(start)
                os.fsync(stream.fileno())
            self._line_starts.pop()
            return self.state()

    def _append(self, line: bytes) -> int:
        created = not self.out.exists()
        descriptor = os.open(self.out, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            start = os.lseek(descriptor, 0, os.SEEK_END)
            os.write(descriptor, line)
            os.fsync(descriptor)
        finally:
            os.close(descriptor)
        if created:  # the new name must survive a crash too
            folder = os.open(self.out.parent, os.O_RDONLY)
            try:
                os.fsync(folder)
            finally:
                os.close(folder)
        return start


def read_pairs(path: Path, episode_ids: Collection[int]) -> list[tuple[int, int]]:
    """The pairs of a ``vpil annotate export-pairs`` file (JSONL ``{"left", "right"}``), checked.

    :raises InputError: naming the line of a malformed row, an unknown id or an episode used twice.
    """
    known, seen, pairs = set(int(i) for i in episode_ids), {}, []
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise InputError(f"cannot read pairs file {path}: {getattr(error, 'strerror', None) or error}") from None
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            raise InputError(f"{path} line {number}: not JSON ({error.msg})") from None
        if not (isinstance(row, dict) and all(type(row.get(k)) is int for k in ("left", "right"))):
            raise InputError(f"{path} line {number}: a pair is {{\"left\": id, \"right\": id}}, got {line.strip()[:80]}")
        for episode in (row["left"], row["right"]):
            if episode not in known:
                raise InputError(f"{path} line {number}: unknown episode id {episode}")
            if episode in seen:
                raise InputError(f"{path} line {number}: episode {episode} already used on line {seen[episode]}")
            seen[episode] = number
        pairs.append((row["left"], row["right"]))
    if not pairs:
        raise InputError(f"{path}: no pairs")
    return pairs
