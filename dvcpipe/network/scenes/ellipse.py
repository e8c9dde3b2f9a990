"""Scene: a contracting elliptical cell in a 2D fibre network (SPEC section 3).

Public surface
--------------
NAME = "ellipse"
Params
    Shared network parameters plus the aspect ratio a1/a2, resolution a/h, b/a, contraction
    and the fit ranges.
build(params) -> EllipseModel
simulate(params) -> SceneResult
    Solve, take u1 along the major axis against x1, fit ``A x1^-n`` (and the finite-domain
    form).
figures() -> dict[str, FigureSpec]
    The scene's own figures (drawn by `dvcpipe.plots.scenes`).

Geometry
--------
Lengths in units of a = √(a1 a2) = 1, so a1 = √aspect and a2 = 1/√aspect; h = 1/resolution.
The matrix is the disc r <= b = outer_ratio · a (cut by lattice positions). The problem is
mirror-symmetric about both axes (ellipse, boundary condition and disc alike), so only the
quadrant x1, x2 >= 0 is modelled, with mirror planes on both axes
(`dvcpipe.network.scenes._common`): a quarter of the nodes and degrees of freedom, and a
sparse factorisation about a quarter as large, of the full disc. The mirror planes also remove
the rigid translation along x2 that the boundary condition (u1 only) leaves free.

The cell is the outline of the nodes with ``(x1/a1)² + (x2/a2)² <= 1`` (inner nodes and the
elements among outline nodes removed); every outline node gets ``u1 = -contraction · a ·
x1/a1`` — a uniform contraction along the long axis only — and u2 free.

Outputs
-------
The profile ``r`` (x1 / a), ``u`` (|u1|) of the nodes on the major axis beyond the tip, in
bins of width h; ``n_power`` from ``A x1^-n`` over ``fit_range`` (x1/a from 5, the range the
study fitted, to 20), ``n_finite`` from ``A x1^-n + B x1^n`` over ``finite_fit_range``; both
by least squares on ln u (`dvcpipe.fit`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.network.analysis import ring_average, ring_edges
from dvcpipe.network.lattice import Network, dilute, select_nodes, square_lattice_2d
from dvcpipe.network.scenes import FigureSpec, SceneResult
from dvcpipe.network.scenes._common import (
    BaseParams,
    Plane,
    base_scalars,
    check_fit_ranges,
    cut_cell,
    field_arrays,
    fit_profile,
    halve_in_plane,
    mirror_conditions,
    mirror_jitter,
    plain,
    seeds,
    solve_scene,
    strain_histogram,
)

__all__ = ["EllipseModel", "NAME", "Params", "build", "figures", "simulate"]

NAME = "ellipse"

PLANES = [Plane(0), Plane(1)]


@dataclass(frozen=True)
class Params(BaseParams):
    """Parameters of one contracting-ellipse run (shared fields: `BaseParams`).

    Attributes
    ----------
    aspect : float
        a1 / a2, >= 1.
    resolution : float
        a / h with a = √(a1 a2); a2 / h = resolution / √aspect must be >= 1.
    outer_ratio : float
        b / a.
    contraction : float
        Inward displacement of the tips over a, in (0, 1).
    fit_range, finite_fit_range : (float, float)
        x1 / a ranges of the ``A x1^-n`` and ``A x1^-n + B x1^n`` fits.
    """

    aspect: float = 4.0
    resolution: float = 4.0
    outer_ratio: float = 50.0
    contraction: float = 0.1
    fit_range: tuple[float, float] = (5.0, 20.0)
    finite_fit_range: tuple[float, float] = (5.0, 40.0)

    def __post_init__(self) -> None:
        self.check_common(8.0)
        if not self.aspect >= 1.0:
            raise InputError(f"aspect a1/a2 must be >= 1, got {self.aspect}")
        if not self.resolution / math.sqrt(self.aspect) >= 1.0:
            raise InputError(
                f"resolution {self.resolution} leaves the minor semi-axis a2 below one "
                f"lattice spacing; use resolution >= {math.sqrt(self.aspect):g}"
            )
        if not 0.0 < self.contraction < 1.0:
            raise InputError(f"contraction must be in (0, 1), got {self.contraction}")
        check_fit_ranges(self, self.outer_ratio, "outer_ratio", lower=math.sqrt(self.aspect),
                         lower_name="a1/a", open_below=True)


@dataclass(frozen=True)
class EllipseModel:
    """The assembled quarter problem.

    Attributes
    ----------
    network : Network
        Quadrant x1, x2 >= 0 of the disc, mirror-plane elements at half rigidity.
    prescribed : ndarray, shape (N, 2)
        Cell motion and mirror conditions (NaN = free).
    cell : ndarray, shape (N,), bool
    axis : ndarray, shape (N,), bool
        Matrix nodes on the major axis (x2 = 0) beyond the tip.
    a1, a2, b, h : float
    """

    network: Network
    prescribed: np.ndarray
    cell: np.ndarray
    axis: np.ndarray
    a1: float
    a2: float
    b: float
    h: float


def build(params: Params) -> EllipseModel:
    """Quarter disc, mirror jitter, cell outline, dilution, halving, conditions."""
    h = 1.0 / params.resolution
    a1, a2 = math.sqrt(params.aspect), 1.0 / math.sqrt(params.aspect)
    b = params.outer_ratio
    m = math.ceil(b / h)
    lattice = square_lattice_2d(m + 1, h)
    net = select_nodes(lattice, np.einsum("ij,ij->i", lattice.nodes, lattice.nodes)
                       <= b * b * (1.0 + 1e-12))
    jitter_rng, dilution_rng = seeds(params.seed)
    net = mirror_jitter(net, params.jitter, PLANES, seed=jitter_rng)
    x = net.nodes
    net, cell = cut_cell(net, (x[:, 0] / a1) ** 2 + (x[:, 1] / a2) ** 2 <= 1.0)
    net = dilute(net, params.connectivity, weak=params.weak, seed=dilution_rng)
    net = halve_in_plane(net, PLANES)
    net.info.update(seed=params.seed, a1=a1, a2=a2, b=b)
    prescribed = np.full(net.nodes.shape, np.nan)
    prescribed[cell, 0] = -params.contraction * net.nodes[cell, 0] / a1
    prescribed = mirror_conditions(prescribed, net.nodes, PLANES, h)
    axis = PLANES[1].on(net.nodes, h) & ~cell
    return EllipseModel(network=net, prescribed=prescribed, cell=cell, axis=axis,
                        a1=a1, a2=a2, b=b, h=h)


def simulate(params: Params) -> SceneResult:
    """Run one contracting ellipse.

    Returns
    -------
    SceneResult
        ``scalars``: convergence and size (``converged``, ``iterations``, ``residual``,
        ``solve_s``, ``n_nodes``, ``n_elements``, ``dof``, ``connectivity_actual``), the fits
        ``n_power``, ``n_power_stderr``, ``A_power``, ``rms_power``, ``n_finite``, ... (NaN
        when unconverged) and the strain summary ``strain_*``.
        ``arrays``: the major-axis profile ``r`` (x1/a), ``u`` (|u1|/a), ``u_radial`` (−u1),
        ``count``; ``strain_bins``, ``strain_counts``; with ``store_fields`` the fields.
    """
    model = build(params)
    net = model.network
    sol, solve_s = solve_scene(net, model.prescribed, params)
    x = net.nodes[model.axis]
    edges = ring_edges(model.a1 + model.h / 2, model.b - model.h / 2, model.h)
    profile = ring_average(x, sol.u[model.axis], centre=(0.0, 0.0), edges=edges)
    scalars = base_scalars(net, model.prescribed, sol, solve_s)
    scalars.update(fit_profile(profile, params.fit_range, params.finite_fit_range,
                               valid=bool(sol.converged)))
    arrays = {"r": profile.r, "u": profile.u, "u_radial": profile.u_radial,
              "count": profile.count, **strain_histogram(sol.strain, net.strong)}
    if params.store_fields:
        arrays.update(field_arrays(net, sol))
    return SceneResult(scene=NAME, params=plain(params), scalars=scalars, arrays=arrays,
                       network=net, solution=sol)


def figures() -> dict[str, FigureSpec]:
    """The seed-averaged u(r) profiles along the axes."""
    return {"profiles": FigureSpec("profiles")}
