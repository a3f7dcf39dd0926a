"""Human label files: JSONL or CSV rows ``{left, right, verdict[, annotator][, time]}``.

The row format is ``schemas/human-labels.schema.json``. :func:`read_labels` checks every
row before anything is used and reports all offending lines at once, so a user fixes a
file in one pass.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Collection

import jsonschema

import vpil_schemas
from vpil_data.errors import InputError


MAX_FILE_BYTES = 16 << 20
"""A label file larger than this is refused (100,000 pairs take about 6 MB)."""
VERDICTS = ("left", "right", "tie")
"""What a label may say: which episode of the pair is clearly better, or that they cannot be told apart."""
MAX_PROBLEMS_LISTED = 20
"""Bad lines named in the error; the rest are counted."""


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
    line: int
    left: int
    right: int
    verdict: str  # "left", "right" or "tie"
    annotator: str = ""


def _parse_lines(path: Path) -> list[tuple[int, object]]:
    """(line number, raw row) pairs; a raw row that cannot be parsed is an error string."""
    try:
        text = read_label_bytes(path).decode("utf-8-sig")  # spreadsheets start UTF-8 files with a BOM
    except UnicodeDecodeError as error:
        raise InputError(f"cannot read label file {path}: not UTF-8 text (byte {error.start})") from None
    if path.suffix.lower() == ".csv":
        reader = csv.DictReader(text.splitlines())
        if reader.fieldnames is None or not {"left", "right", "verdict"} <= set(reader.fieldnames):
            raise InputError(f"{path}: a CSV label file needs the header left,right,verdict[,annotator]")
        rows: list[tuple[int, object]] = []
        for record in reader:
            row: dict[str, object] = {k: v for k, v in record.items() if k is not None and v not in (None, "")}
            if None in record:
                rows.append((reader.line_num, "more fields than the header"))
                continue
            for key in ("left", "right"):
                if key in row:
                    try:
                        row[key] = int(str(row[key]))
                    except ValueError:
                        pass  # the schema reports it
            rows.append((reader.line_num, row))
        return rows
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rows.append((number, json.loads(line)))
        except json.JSONDecodeError as error:
            rows.append((number, f"not JSON ({error.msg})"))
    return rows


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
        label = Label(number, row["left"], row["right"], row["verdict"], row.get("annotator", ""))
        bad = [f"unknown episode id {i}" for i in (label.left, label.right) if i not in known]
        if label.left == label.right:
            bad.append(f"episode {label.left} paired with itself")
        for episode in {label.left, label.right}:
            if episode in first_use:
                bad.append(f"episode {episode} already used on line {first_use[episode]}")
        if bad:
            problems.append(f"line {number}: " + "; ".join(bad))
            continue
        first_use.update({label.left: number, label.right: number})
        labels.append(label)
    if problems:
        shown = " | ".join(problems[:MAX_PROBLEMS_LISTED])
        more = len(problems) - MAX_PROBLEMS_LISTED
        raise InputError(f"{path}: {len(problems):,} bad line(s): {shown}" + (f" | and {more:,} more" if more > 0 else ""))
    if not labels:
        raise InputError(f"{path}: no labels")
    return labels


def _describe(error: jsonschema.ValidationError) -> str:
    where = ".".join(str(p) for p in error.path)
    if error.validator == "enum":
        return f"{where} must be one of left, right, tie (got {error.instance!r})"
    if error.validator == "required":
        return error.message
    if error.validator == "additionalProperties":
        return error.message
    return f"{where or 'row'}: {error.message}"
