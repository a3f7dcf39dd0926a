"""JSON Schemas of every on-disk format: the single source of truth.

Installed as the package ``vpil_schemas`` so that the schemas travel with vpil.

Two are not vpil's: ``foxglove.FrameTransform.schema.json`` and
``foxglove.CompressedImage.schema.json`` are Foxglove's published JSON Schemas, byte for byte
(``schemas/jsonschema/FrameTransform.json`` and ``CompressedImage.json`` of
https://github.com/foxglove/foxglove-sdk at tag ``sdk/v0.26.0``, commit 86ab07b03a10, MIT
licence), kept unedited because Foxglove recognises the MCAP channels that carry them by
their schema name. Replace them only by a later published version, whole.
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
