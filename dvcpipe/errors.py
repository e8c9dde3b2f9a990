"""Exceptions shared by every stage.

`InputError` marks bad user input (a missing file, a malformed table, an impossible option).
The command line prints its message on one line and exits with status 2; the Python API lets
it propagate. It subclasses `ValueError` so callers that catch the built-in keep working.
"""

from __future__ import annotations

__all__ = ["InputError"]


class InputError(ValueError):
    """Bad input from the user: the message says what and where, in one line."""
