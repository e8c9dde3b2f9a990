"""Scenes: boundary-value problems on fibre networks that each reproduce one result.

Public surface
--------------
SCENES
    Scene name → module path. A scene module exposes ``NAME``, a frozen dataclass ``Params``
    (every parameter with a default, validated in ``__post_init__`` with `InputError`) and
    ``simulate(params) -> SceneResult``. Adding a scene (fixed boundary, ellipse, sphere, two
    cells, tension, shear) is one new module plus one line here.
get_scene(name)
    The scene module for `name` (InputError for an unknown one).
SceneResult
    What a scene returns: its parameters, scalar outputs, arrays, and (in memory only) the
    network and the solver's solution; ``save(stem)`` / ``SceneResult.load(stem)`` store it as
    ``stem.json`` + ``stem.npz`` (no pickle), written atomically, the JSON last, so an existing
    JSON marks a complete result.
"""

from __future__ import annotations

import importlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from dvcpipe.errors import InputError

__all__ = ["SCENES", "SceneResult", "get_scene"]

SCENES = {
    "circle": "dvcpipe.network.scenes.circle",
    "fixed_circle": "dvcpipe.network.scenes.fixed_circle",
    "ellipse": "dvcpipe.network.scenes.ellipse",
    "sphere": "dvcpipe.network.scenes.sphere",
    "two_cells": "dvcpipe.network.scenes.two_cells",
    "tension": "dvcpipe.network.scenes.tension",
    "shear": "dvcpipe.network.scenes.shear",
}


def get_scene(name: str) -> ModuleType:
    """Import and return the module of scene `name`."""
    if name not in SCENES:
        raise InputError(f"unknown scene {name!r}; available: {', '.join(SCENES)}")
    return importlib.import_module(SCENES[name])


@dataclass
class SceneResult:
    """Outputs of one scene run.

    Attributes
    ----------
    scene : str
        Scene name (a key of `SCENES`).
    params : dict
        The run's parameters as plain values.
    scalars : dict
        Named numbers, flags and short strings (exponents, convergence, timings).
    arrays : dict of ndarray
        Named arrays (profiles, strain histograms, optionally full fields).
    network, solution : optional
        The network and the solver's `NetworkSolution`, kept in memory only.
    """

    scene: str
    params: dict[str, Any]
    scalars: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    network: Any = None
    solution: Any = None

    def stripped(self) -> SceneResult:
        """A copy without the in-memory network and solution (small to send and store)."""
        return SceneResult(self.scene, self.params, self.scalars, self.arrays)

    def save(self, stem: str | Path) -> None:
        """Write ``stem.npz`` (arrays) then ``stem.json`` (everything else), atomically."""
        # Imported here so that the simulator itself does not depend on the I/O stage.
        from dvcpipe.io.atomic import atomic_path

        stem = Path(stem)
        npz = stem.with_name(stem.name + ".npz")
        with atomic_path(npz) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **self.arrays)
        doc = {"scene": self.scene, "params": self.params,
               "scalars": {k: _json_scalar(v) for k, v in self.scalars.items()}}
        with atomic_path(stem.with_name(stem.name + ".json")) as tmp:
            tmp.write_text(json.dumps(doc, indent=1, sort_keys=True))

    @classmethod
    def load(cls, stem: str | Path) -> SceneResult:
        """Read a result written by `save`."""
        stem = Path(stem)
        doc = json.loads(stem.with_name(stem.name + ".json").read_text())
        with np.load(stem.with_name(stem.name + ".npz"), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        scalars = {k: _from_json_scalar(v) for k, v in doc["scalars"].items()}
        return cls(doc["scene"], doc["params"], scalars, arrays)


def _json_scalar(v: Any) -> Any:
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


def _from_json_scalar(v: Any) -> Any:
    if v in ("nan", "inf", "-inf"):
        return float(v)
    return v
