"""JSON Schemas of every on-disk format: the single source of truth.

Installed as the package ``vpil_schemas`` so that the schemas travel with vpil.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib.resources import files
from typing import Any

import jsonschema


@lru_cache(maxsize=None)
def load(name: str) -> dict[str, Any]:
    """Return the schema ``<name>.schema.json`` as a dict."""
    return json.loads(files(__name__).joinpath(f"{name}.schema.json").read_text())


def validate(name: str, document: Any) -> None:
    """Raise ``jsonschema.ValidationError`` unless ``document`` matches schema ``name``."""
    jsonschema.Draft202012Validator(load(name)).validate(document)
