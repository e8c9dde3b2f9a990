"""Module-level task functions for the batch tests (worker processes import them by name)."""

import os


def square(x):
    return x * x


def fail_on(x, bad):
    if x == bad:
        raise ValueError(f"bad {x}")
    return x


def pid(_):
    return os.getpid()


def scaled(x, *, workers=1, priority=0):
    """Keywords named like dask's own submit options: they must reach the task."""
    return x * workers + priority
