"""dvcpipe: displacement fields around cells in fibrous gels.

Stages: `dvcpipe.io` (stacks, tables, results), `dvcpipe.dvc` (digital volume correlation),
`dvcpipe.fit` (decay power laws), `dvcpipe.network` (fibre-network simulator),
`dvcpipe.plots` (figures), `dvcpipe.pipelines` (declarative TOML runs), `dvcpipe.cli`.
Public names below load their stage on first use, so ``import dvcpipe`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_PUBLIC = {
    "FitOptions": "dvcpipe.fit",
    "fit_decay": "dvcpipe.fit",
    "fit_cells": "dvcpipe.fit",
    "DisplacementField": "dvcpipe.dvc",
    "correlate": "dvcpipe.dvc",
    "correlate_series": "dvcpipe.dvc",
    "InputError": "dvcpipe.errors",
    "solve": "dvcpipe.network",
    "read_stack": "dvcpipe.io",
    "read_stacks": "dvcpipe.io",
    "read_displacements": "dvcpipe.io",
    "write_displacements": "dvcpipe.io",
    "write_vtk": "dvcpipe.io",
    "radial_profile": "dvcpipe.paths",
    "centre_from_channel": "dvcpipe.paths",
    "centre_from_mask": "dvcpipe.paths",
    "centre_from_coordinates": "dvcpipe.paths",
    "run_pipeline": "dvcpipe.pipelines",
}

__all__ = ["__version__", *_PUBLIC]


def __getattr__(name: str) -> Any:
    if name in _PUBLIC:
        return getattr(importlib.import_module(_PUBLIC[name]), name)
    raise AttributeError(f"module 'dvcpipe' has no attribute {name!r}")
