"""Parquet tables whose columns are defined once, by the JSON Schemas in ``schemas/``.

Each table schema (``table-<name>.schema.json``) describes one row; the ``x-arrow``
annotation of a property gives its Arrow type. Writing validates the columns against it,
so a table on disk always matches its documented schema. A column that a later version
added and left out of ``required`` may be missing from a table written before it: reading
accepts its absence (the rows then lack that key), so older artifacts stay readable.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import pyarrow as pa
import pyarrow.parquet as pq

import vpil_schemas
from vpil_data.errors import InputError

_ARROW = {"int64": pa.int64(), "float64": pa.float64(), "string": pa.string(), "bool": pa.bool_()}


def arrow_schema(table: str) -> pa.Schema:
    document = vpil_schemas.load(f"table-{table}")
    return pa.schema([(name, _ARROW[spec["x-arrow"]]) for name, spec in document["properties"].items()])


def write_table(path: Path, table: str, columns: Mapping[str, Sequence[Any]]) -> None:
    """Write ``columns`` as the Parquet table ``table`` (columns in schema order)."""
    schema = arrow_schema(table)
    missing = set(schema.names) - set(columns)
    extra = set(columns) - set(schema.names)
    if missing or extra:
        raise ValueError(f"table {table}: missing columns {sorted(missing)}, unknown columns {sorted(extra)}")
    data = pa.table({name: pa.array(list(columns[name]), type=schema.field(name).type) for name in schema.names})
    tmp = path.with_name(f".{path.name}.tmp")
    # no statistics timestamps or writer-specific metadata vary between runs: same rows, same bytes
    pq.write_table(data, tmp, compression="zstd")
    os.replace(tmp, path)


def read_table(path: Path, table: str) -> pa.Table:
    """Read a table and check it has the columns and types of its schema."""
    try:
        data = pq.read_table(path)
    except (OSError, pa.ArrowException) as error:
        raise InputError(f"cannot read table {path}: {str(error).splitlines()[0]}") from None
    expected = arrow_schema(table)
    required = set(vpil_schemas.load(f"table-{table}").get("required", expected.names))
    present = pa.schema([field for field in expected if field.name in data.schema.names or field.name in required])
    if not data.schema.equals(present, check_metadata=False):
        raise InputError(f"table {path} does not match schema table-{table}")
    return data


def rows(data: pa.Table) -> list[dict[str, Any]]:
    return data.to_pylist()
