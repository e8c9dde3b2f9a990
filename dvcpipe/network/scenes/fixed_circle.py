"""Scene: the contracting circle with its outer boundary fixed (SPEC section 3).

Public surface
--------------
NAME = "fixed_circle"
Params
    The circle scene's parameters (`dvcpipe.network.scenes.circle.Params`), same defaults.
build(params) -> CircleModel
    `circle.build` plus zero displacement prescribed on the outer ring.
simulate(params) -> SceneResult
    Solve, ring-average |u|, fit ``A r^-n`` and ``A r^-n + B r^n``.
figures() -> dict[str, FigureSpec]
    The scene's own figures (drawn by `dvcpipe.plots.scenes`).

The network, the cell and its inward motion are those of the free circle with the same
parameters and seed (`circle.build`); only the outer ring changes, from traction-free to
held in place: every node whose (jittered) distance from the centre is at least ``b - h``
gets both components prescribed zero. A fixed edge turns the image term ``B r^n`` of the
finite-domain form negative (u must reach zero at r = b), which is why this scene's headline
number is ``n_finite``, fitted over ``finite_fit_range``.

Outputs are those of `circle.simulate` (the same scalar and array names) plus ``n_fixed``,
the number of held nodes.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from dvcpipe.network.analysis import ring_average, ring_edges
from dvcpipe.network.scenes import FigureSpec, SceneResult
from dvcpipe.network.scenes._common import (
    base_scalars,
    field_arrays,
    fit_profile,
    plain,
    profile_arrays,
    solve_scene,
    strain_histogram,
)
from dvcpipe.network.scenes.circle import CircleModel, Params
from dvcpipe.network.scenes.circle import build as build_free

__all__ = ["NAME", "Params", "build", "figures", "simulate"]

NAME = "fixed_circle"


def build(params: Params) -> CircleModel:
    """The free circle's model with the outer ring ``r >= b - h`` held fixed."""
    model = build_free(params)
    r = np.linalg.norm(model.network.nodes, axis=1)
    prescribed = model.prescribed.copy()
    prescribed[r >= model.b - model.h] = 0.0
    return replace(model, prescribed=prescribed)


def simulate(params: Params) -> SceneResult:
    """Run one fixed-boundary circle; outputs as `dvcpipe.network.scenes.circle.simulate`."""
    model = build(params)
    net = model.network
    sol, solve_s = solve_scene(net, model.prescribed, params)
    # Rings stop one spacing short of b: the held ring itself is not part of the profile.
    profile = ring_average(net.nodes, sol.u, centre=(0.0, 0.0),
                           edges=ring_edges(model.a, model.b - model.h, model.h))
    scalars = base_scalars(net, model.prescribed, sol, solve_s)
    scalars["cell_radius"] = float(np.mean(np.linalg.norm(net.nodes[model.cell], axis=1)))
    scalars["n_fixed"] = int(np.count_nonzero(
        np.all(model.prescribed == 0.0, axis=1) & ~model.cell))
    scalars.update(fit_profile(profile, params.fit_range, params.finite_fit_range,
                               valid=bool(sol.converged)))
    arrays = {**profile_arrays(profile), **strain_histogram(sol.strain, net.strong)}
    if params.store_fields:
        arrays.update(field_arrays(net, sol))
    return SceneResult(scene=NAME, params=plain(params), scalars=scalars, arrays=arrays,
                       network=net, solution=sol)


def figures() -> dict[str, FigureSpec]:
    """The seed-averaged u(r) profiles."""
    return {"profiles": FigureSpec("profiles")}
