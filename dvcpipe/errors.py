"""Exceptions shared by every stage.

`InputError` marks bad user input (a missing file, a malformed table, an impossible option).
The command line prints its message on one line and exits with status 2; the Python API lets
it propagate. It subclasses `ValueError` so callers that catch the built-in keep working.
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["InputError", "list_labels"]


class InputError(ValueError):
    """Bad input from the user: the message says what and where, in one line."""


def list_labels(labels: Iterable[object], most: int = 10) -> str:
    """Comma-separated labels for an error message, cut after `most` with a count of the rest."""
    labels = [str(x) for x in labels]
    more = f" and {len(labels) - most} more" if len(labels) > most else ""
    return ", ".join(labels[:most]) + more
