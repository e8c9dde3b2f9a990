"""Scenes: boundary-value problems on fibre networks that each reproduce one result.

Public surface
--------------
SCENES
    Scene name → module path. Adding a scene (fixed boundary, ellipse, sphere, two cells,
    tension, shear) is one new module that follows `Scene` plus one line here.
Scene
    The protocol a scene module follows: ``NAME``; a frozen dataclass ``Params`` (every
    parameter with a default, validated in ``__post_init__`` with `InputError`);
    ``build(params, ...)``, the assembled problem; ``simulate(params) -> SceneResult``; and
    ``figures() -> dict[str, FigureSpec]``, the figures its stored runs make.
FigureSpec(kind, options)
    One figure a scene asks for, by plot kind (``"profiles"``, ``"curves"``,
    ``"strain_maps"``) and keyword options; `dvcpipe.plots.scenes` draws it, so that the
    simulator needs no plotting library.
get_scene(name) -> Scene
    The scene module for `name` (InputError for an unknown one).
SceneResult
    What a scene returns (`dvcpipe.network.scenes.result`); `dvcpipe.io.scenes` stores it.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

from dvcpipe.errors import InputError
from dvcpipe.network.scenes.result import SceneResult

__all__ = ["SCENES", "FigureSpec", "Scene", "SceneResult", "get_scene"]

SCENES = {
    "circle": "dvcpipe.network.scenes.circle",
    "fixed_circle": "dvcpipe.network.scenes.fixed_circle",
    "ellipse": "dvcpipe.network.scenes.ellipse",
    "sphere": "dvcpipe.network.scenes.sphere",
    "two_cells": "dvcpipe.network.scenes.two_cells",
    "tension": "dvcpipe.network.scenes.tension",
    "shear": "dvcpipe.network.scenes.shear",
}


@dataclass(frozen=True)
class FigureSpec:
    """A figure of a scene's runs, drawn by `dvcpipe.plots.scenes.scene_figures`.

    Attributes
    ----------
    kind : {"profiles", "curves", "strain_maps"}
        ``profiles``: seed-averaged u(r) on log–log axes; ``curves``: one stored array
        against another (``options``: ``x``, ``y``, ``xlabel``, ``ylabel``, ``reference``);
        ``strain_maps``: tensile and compressive element strains (runs with fields).
    options : dict
        Keyword arguments of the plotting function.
    """

    kind: Literal["profiles", "curves", "strain_maps"]
    options: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Scene(Protocol):
    """What a scene module provides (modules are checked with ``isinstance``)."""

    NAME: str
    Params: type

    def build(self, params: Any, /, *args: Any) -> Any:
        """Build the scene's network and boundary conditions from its parameters."""

    def simulate(self, params: Any, /) -> SceneResult:
        """Build and solve one run."""

    def figures(self) -> dict[str, FigureSpec]:
        """The scene's figures, by file stem."""


def get_scene(name: str) -> Scene:
    """Import and return the module of scene `name`."""
    if name not in SCENES:
        raise InputError(f"unknown scene {name!r}; available: {', '.join(SCENES)}")
    module = importlib.import_module(SCENES[name])
    if not isinstance(module, Scene):
        raise TypeError(f"{SCENES[name]} does not follow the Scene protocol")
    return module
