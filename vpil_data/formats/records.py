"""Torch-saved records (dicts of tensors and plain values): read as data, checked for their format."""

from __future__ import annotations

from pathlib import Path

import torch

from vpil_data.errors import InputError

AIRL_REWARD_FORMAT = "vpil-airl-reward/1"
"""An ``airl`` policy's learned f (``reward.pt``): its g and h networks and what rebuilds them."""


def read_record(path: Path, format_name: str, what: str) -> dict:
    """The dict saved at ``path`` whose ``format`` is ``format_name``, or a one-line error.

    Loaded with ``weights_only``: reading a file must never run code from it.

    Args:
        what: what the file should be, for the message ("training checkpoint").
    """
    try:
        record = torch.load(path, weights_only=True)
    except Exception as error:  # noqa: BLE001 - any unreadable file is bad input here
        raise InputError(f"{path}: not a readable {what} ({error.__class__.__name__})") from None
    if not isinstance(record, dict) or record.get("format") != format_name:
        raise InputError(f"{path}: not a {format_name} {what}")
    return record
