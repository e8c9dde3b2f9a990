"""Exceptions shared by every stage.

`InputError` marks bad user input (a missing file, a malformed table, an impossible option).
The command line prints its message on one line and exits with status 2; the Python API lets
it propagate. It subclasses `ValueError` so callers that catch the built-in keep working.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

__all__ = ["InputError", "check_voxel_size", "list_labels"]


class InputError(ValueError):
    """Bad input from the user: the message says what and where, in one line."""


def list_labels(labels: Iterable[object], most: int = 10) -> str:
    """Comma-separated labels for an error message, cut after `most` with a count of the rest."""
    labels = [str(x) for x in labels]
    more = f" and {len(labels) - most} more" if len(labels) > most else ""
    return ", ".join(labels[:most]) + more


def check_voxel_size(voxel_size: Any) -> tuple[float, float, float]:
    """The voxel size as three positive, finite floats (dz, dy, dx) in µm.

    Raises
    ------
    InputError
        `voxel_size` is not three positive finite numbers.
    """
    try:
        vs = tuple(float(v) for v in voxel_size)
    except (TypeError, ValueError):
        vs = ()
    if len(vs) != 3 or not all(math.isfinite(v) and v > 0 for v in vs):
        raise InputError(f"voxel size must be three positive numbers (dz, dy, dx) µm, "
                         f"got {voxel_size!r}")
    return vs
