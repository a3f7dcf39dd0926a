"""Human label files: JSONL or CSV rows ``{left, right, verdict[, annotator][, time]}``.

The row format is ``schemas/human-labels.schema.json``. :func:`read_labels` checks every
row before anything is used and reports all offending lines at once, so a user fixes a
file in one pass. Several annotators' files of one pool are read with
:func:`read_label_files` and merged into one set of pairs by :func:`combine_labels`.
"""

from __future__ import annotations

import csv
import json
import re
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Collection, Sequence

import jsonschema

import vpil_schemas
from vpil_data.errors import InputError


MAX_FILE_BYTES = 16 << 20
"""A label file larger than this is refused (100,000 pairs take about 6 MB)."""
MAX_PROBLEMS_LISTED = 20
"""Bad lines named in the error; the rest are counted."""
VERDICTS = ("left", "right", "tie")
"""The verdicts a row may give (the schema's enum: which episode of the pair is clearly better, or that
they cannot be told apart), in the order agreement counts them."""
ANNOTATOR_JOIN = "+"
"""Joins the sorted annotators of a pair labelled in several files (``alice+bob``)."""
_MIRRORED = {"left": "right", "right": "left", "tie": "tie"}


def read_label_bytes(path: Path) -> bytes:
    """The bytes of a label file: a regular file of at most :data:`MAX_FILE_BYTES`, or a one-line error."""
    path = Path(path)
    try:
        if not path.is_file():
            raise InputError(f"cannot read label file {path}: " + ("not a regular file" if path.exists()
                                                                  else "no such file"))
        with open(path, "rb") as handle:
            data = handle.read(MAX_FILE_BYTES + 1)
    except OSError as error:
        raise InputError(f"cannot read label file {path}: {error.strerror}") from None
    if len(data) > MAX_FILE_BYTES:
        raise InputError(f"label file {path} is larger than {MAX_FILE_BYTES >> 20} MB; split it")
    return data


@dataclass(frozen=True)
class Label:
    """One verdict on a pair: its line in the file, the two episode ids, what was said, by whom."""

    line: int
    left: int
    right: int
    verdict: str  # "left", "right" or "tie"
    annotator: str = ""

    @property
    def pair(self) -> tuple[int, int]:
        """The pair without its orientation: (smaller id, larger id)."""
        return (min(self.left, self.right), max(self.left, self.right))

    def verdict_with_left(self, left: int) -> str:
        """The verdict as it reads with episode ``left`` on the left ("left" for (a, b) is "right" for (b, a))."""
        return self.verdict if left == self.left else _MIRRORED[self.verdict]


def _parse_lines(path: Path) -> list[tuple[int, object]]:
    """(line number, raw row) pairs; a raw row that cannot be parsed is an error string."""
    try:
        text = read_label_bytes(path).decode("utf-8-sig")  # spreadsheets start UTF-8 files with a BOM
    except UnicodeDecodeError as error:
        raise InputError(f"cannot read label file {path}: not UTF-8 text (byte {error.start})") from None
    if path.suffix.lower() == ".csv":
        reader = csv.DictReader(text.splitlines())
        if reader.fieldnames is None or not {"left", "right", "verdict"} <= set(reader.fieldnames):
            raise InputError(f"{path}: a CSV label file needs the header left,right,verdict[,annotator][,time]")
        rows: list[tuple[int, object]] = []
        for record in reader:
            row: dict[str, object] = {k: v for k, v in record.items() if k is not None and v not in (None, "")}
            if None in record:
                rows.append((reader.line_num, "more fields than the header"))
                continue
            for key in ("left", "right"):
                if key in row and _DECIMAL.fullmatch(str(row[key])):  # ASCII digits only: not "1_2", not "٣"
                    row[key] = int(str(row[key]))
            rows.append((reader.line_num, row))
        return rows
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append((number, json.loads(line, object_pairs_hook=_unique_keys)))
        except json.JSONDecodeError as error:
            rows.append((number, f"not JSON ({error.msg})"))
        except _RepeatedKey as error:
            rows.append((number, f"the key {error.args[0]!r} is given twice"))
    return rows


_DECIMAL = re.compile(r"[0-9]{1,18}")


class _RepeatedKey(ValueError):
    pass


def _unique_keys(pairs: list[tuple[str, object]]) -> dict:
    """A JSON object whose keys are all different (json.loads keeps the last of two silently)."""
    found: dict[str, object] = {}
    for key, value in pairs:
        if key in found:
            raise _RepeatedKey(key)
        found[key] = value
    return found


def _row_problems(row: dict) -> list[str]:
    """What the schema lets pass and a label must not be: an id written as a float (``16.0``,
    ``1e1``: JSON Schema counts an integral float as an integer), a time that is not one."""
    problems = [f"{key} must be a whole number, got {row[key]!r}" for key in ("left", "right")
                if type(row.get(key)) is not int]
    if "time" in row:
        try:
            stamp = datetime.fromisoformat(str(row["time"]).replace("Z", "+00:00"))
            if stamp.tzinfo is None:
                problems.append(f"time {row['time']!r} names no time zone (write it in UTC, ending in Z)")
        except ValueError:
            problems.append(f"time {row['time']!r} is not an ISO 8601 date and time")
    return problems


def read_labels(path: Path, episode_ids: Collection[int]) -> list[Label]:
    """Parse and check a label file against the pool's episode ids.

    Raises :class:`InputError` listing every bad line: malformed lines, rows that break the
    schema, unknown episode ids, an episode paired with itself, an episode used twice.
    """
    path = Path(path)
    known = set(int(i) for i in episode_ids)
    validator = jsonschema.Draft202012Validator(vpil_schemas.load("human-labels"))
    problems: list[str] = []
    labels: list[Label] = []
    first_use: dict[int, int] = {}
    for number, row in _parse_lines(path):
        if isinstance(row, str):
            problems.append(f"line {number}: {row}")
            continue
        errors = sorted(validator.iter_errors(row), key=lambda e: list(e.path))
        if errors:
            problems.append(f"line {number}: " + "; ".join(_describe(e) for e in errors))
            continue
        stricter = _row_problems(row)
        if stricter:
            problems.append(f"line {number}: " + "; ".join(stricter))
            continue
        label = Label(number, row["left"], row["right"], row["verdict"], row.get("annotator", ""))
        bad = [f"unknown episode id {i}" for i in (label.left, label.right) if i not in known]
        if label.left == label.right:
            bad.append(f"episode {label.left} paired with itself")
        for episode in {label.left, label.right}:
            if episode in first_use and label.left != label.right:
                bad.append(f"episode {episode} already used on line {first_use[episode]}")
        if bad:
            problems.append(f"line {number}: " + "; ".join(bad))
            continue
        first_use.update({label.left: number, label.right: number})
        labels.append(label)
    if problems:
        raise InputError(f"{path}: {len(problems):,} bad line(s): {_listed(problems)}")
    if not labels:
        raise InputError(f"{path}: no labels")
    return labels


def read_pairs(path: Path, episode_ids: Collection[int]) -> list[tuple[int, int]]:
    """The pairs of a ``vpil annotate export-pairs`` file (``{"left", "right"}`` rows, no verdict), checked.

    Read as label files are (:func:`_parse_lines`: the size limit, JSONL or CSV), each row's
    ids checked against the pool and for an episode used twice.

    :raises InputError: naming the line of a malformed row, an unknown id or an episode used twice.
    """
    known, seen, pairs = set(int(i) for i in episode_ids), {}, []
    for number, row in _parse_lines(Path(path)):
        if isinstance(row, str):
            raise InputError(f"{path} line {number}: {row}")
        if not (isinstance(row, dict) and all(type(row.get(k)) is int for k in ("left", "right"))):
            raise InputError(f"{path} line {number}: a pair is {{\"left\": id, \"right\": id}}, got {str(row)[:80]}")
        if row["left"] == row["right"]:
            raise InputError(f"{path} line {number}: episode {row['left']} is paired with itself")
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


def _listed(problems: list[str]) -> str:
    """The first :data:`MAX_PROBLEMS_LISTED` problems joined, the rest counted."""
    more = len(problems) - MAX_PROBLEMS_LISTED
    return " | ".join(problems[:MAX_PROBLEMS_LISTED]) + (f" | and {more:,} more" if more > 0 else "")


# -- several annotators' files -------------------------------------------------------------------


@dataclass(frozen=True)
class LabelFile:
    """One annotator's label file, read and checked.

    Attributes:
        path: the file.
        annotator: who labelled it: the rows' ``annotator`` field, or the file name's stem
            when no row has one.
        labels: its rows, in file order.
    """

    path: Path
    annotator: str
    labels: list[Label]


def file_annotator(path: Path, labels: Sequence[Label]) -> str:
    """The one annotator of a label file that is combined with others.

    Agreement is measured between files, so a file must be one person's work: every row
    names the same ``annotator``, or none does and the file name's stem (``alice`` for
    ``alice.jsonl``) names them. Raises :class:`InputError` for a file whose rows name
    several annotators (or some rows one and others none), and for a name holding
    :data:`ANNOTATOR_JOIN`, which joins the names of a shared pair.
    """
    first_line: dict[str, int] = {}
    for label in labels:
        first_line.setdefault(label.annotator, label.line)
    if len(first_line) > 1:
        named = ", ".join(f"{name!r} (line {line})" if name else f"none (line {line})"
                          for name, line in first_line.items())
        raise InputError(f"{path}: a label file combined with others must hold one annotator's labels, but its rows "
                         f"name {named}; split it per annotator or make the annotator field agree")
    annotator = next(iter(first_line)) or Path(path).stem
    if ANNOTATOR_JOIN in annotator:
        raise InputError(f"{path}: annotator name {annotator!r} holds {ANNOTATOR_JOIN!r}, which joins the names of "
                         "a pair labelled in several files; rename it")
    return annotator


def read_label_files(paths: Sequence[Path], episode_ids: Collection[int]) -> list[LabelFile]:
    """Read several annotators' label files of one pool, each checked fully as :func:`read_labels` does.

    Across the files, the rule that each episode appears in one pair only must still hold:
    a pair (in either orientation) labelled in several files is one pair, but an episode
    in two *different* pairs is an error naming both files and lines. Each file is one
    annotator (:func:`file_annotator`); two files naming the same annotator are an error.

    :param paths: the label files, in the order their pairs are listed.
    :param episode_ids: the pool's episode ids.
    :return: one :class:`LabelFile` per path.
    :raises InputError: a file given twice, a bad file (every bad file's message, joined),
        an annotator named by two files, an episode paired differently by two files.
    """
    paths = [Path(p) for p in paths]
    seen: set[Path] = set()
    for path in paths:
        if path.resolve() in seen:
            raise InputError(f"label file {path} given twice")
        seen.add(path.resolve())
    files: list[LabelFile] = []
    problems: list[str] = []
    for path in paths:
        try:
            labels = read_labels(path, episode_ids)
            files.append(LabelFile(path, file_annotator(path, labels), labels))
        except InputError as error:
            problems.append(str(error))
    if problems:
        raise InputError(" || ".join(problems))
    named: dict[str, Path] = {}
    for file in files:
        if file.annotator in named:
            raise InputError(f"{named[file.annotator]} and {file.path} both name annotator {file.annotator!r}; "
                             "give each annotator one file (or distinct annotator fields)")
        named[file.annotator] = file.path
    _check_one_pair_per_episode(files)
    return files


def _check_one_pair_per_episode(files: Sequence[LabelFile]) -> None:
    """An episode in two different pairs of two files is an error, all such episodes listed at once."""
    first_use: dict[int, tuple[Label, Path]] = {}
    problems: list[str] = []
    for file in files:
        for label in file.labels:
            for episode in (label.left, label.right):
                used, used_in = first_use.setdefault(episode, (label, file.path))
                if used.pair != label.pair:
                    problems.append(f"episode {episode} is in pair ({used.left}, {used.right}) on {used_in} line "
                                    f"{used.line} but in pair ({label.left}, {label.right}) on {file.path} line "
                                    f"{label.line}")
    if problems:
        raise InputError(f"the label files pair episodes differently ({len(problems):,} conflict(s); each episode "
                         f"may appear in one pair only): {_listed(problems)}")


def combine_labels(files: Sequence[LabelFile]) -> list[Label]:
    """Several annotators' labels of one pool as one label per pair.

    The rule: a pair is unordered, so (a, b) and (b, a) in two files are one pair, listed
    once, in the orientation and at the place of its first appearance (files in the given
    order, then lines). Its verdict is the one more than half of the annotators who
    labelled it gave, each verdict read in that orientation ("left" for (b, a) is "right"
    for (a, b)); a pair labelled in one file keeps that file's verdict. Without such a
    majority (two annotators who disagree, or left/right/tie from three) the pair becomes
    a tie: the annotators could not tell the two apart between them, which is what a tie
    says in vague feedback, so it is split at random like any tie rather than decided by
    a minority. Its ``annotator`` is the names of all who labelled it, sorted and joined
    by :data:`ANNOTATOR_JOIN`.

    :param files: files read by :func:`read_label_files` (so no episode is in two pairs).
    :return: one :class:`Label` per distinct pair; ``line`` is its first appearance's.
    """
    votes: dict[tuple[int, int], list[tuple[Label, str]]] = {}
    for file in files:
        for label in file.labels:
            votes.setdefault(label.pair, []).append((label, file.annotator))
    combined = []
    for given in votes.values():
        first = given[0][0]
        verdicts = [label.verdict_with_left(first.left) for label, _ in given]
        counts = {verdict: verdicts.count(verdict) for verdict in VERDICTS}
        winner = max(VERDICTS, key=counts.__getitem__)
        verdict = winner if 2 * counts[winner] > len(verdicts) else "tie"
        annotator = ANNOTATOR_JOIN.join(sorted(name for _, name in given))
        combined.append(Label(first.line, first.left, first.right, verdict, annotator))
    return combined


def _describe(error: jsonschema.ValidationError) -> str:
    where = ".".join(str(p) for p in error.path)
    if error.validator == "enum":
        return f"{where} must be one of left, right, tie (got {error.instance!r})"
    if error.validator == "required":
        return error.message
    if error.validator == "additionalProperties":
        return error.message
    return f"{where or 'row'}: {error.message}"
