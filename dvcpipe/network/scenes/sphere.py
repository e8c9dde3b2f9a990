"""Scene: a contracting spherical cell in a 3D fibre network (SPEC section 3).

Public surface
--------------
NAME = "sphere"
Params
    Shared network parameters plus the lattice size, cube size, contraction, fit ranges and
    the symmetry used.
build(params) -> SphereModel
simulate(params) -> SceneResult
    Solve, average |u| over circles in the x–y plane through the cell, fit ``A r^-n``.
figures() -> dict[str, FigureSpec]
    The scene's own figures (drawn by `dvcpipe.plots.scenes`).

Geometry
--------
Lengths in units of the cell radius a = 1. A cubic lattice (edges plus the four body
diagonals, C = 14) of ``nodes`` nodes per side fills the cube ``|x|, |y| <= L/2``,
``-L/2 <= z <= L/2`` with L = ``box_ratio`` · a (49 nodes in 20a: h = 20a/48 ≈ 0.42a); the
cell is centred in it. The bottom face z = -L/2 is a symmetry plane (uz = 0 there, the
network continued by its mirror image: the image is a second cell below), the other faces
are free. As in the circle scene, the cell is the shell of nodes with (jittered)
``|r - a| <= h/2`` (mean radius a to a fraction of h): the nodes further inside, the elements
to them and the elements among shell nodes are removed, and the shell nodes move 0.1a
radially inward, all components prescribed.

Model only what is needed
-------------------------
``symmetry = "quarter"`` (default): the problem is also mirror-symmetric about the planes
x = 0 and y = 0 (cell, cube and boundary conditions alike), so only x, y >= 0 is modelled,
with mirror planes there (`dvcpipe.network.scenes._common`). For 49³ this is 25·25·49 =
30 625 nodes instead of 117 649 (3.8× fewer unknowns; the sparse Cholesky factor, which
grows faster than linearly in 3D, shrinks more). There is no mirror plane in z — the bottom
is a symmetry plane but the top is free — so an eighth model would change the physics.
The network of a quarter model is the quarter of a mirror-symmetric random network, which
has the statistics of an unconstrained one. ``symmetry = "full"`` models the whole cube
(for checks and the benchmark's size scan). Only the ring profile and the strain summary
are kept unless ``store_fields``.

Outputs
-------
Nodes of the lattice layer z = 0 (the plane through the cell centre), binned by their
in-plane distance from the axis in rings of width h from a to L/2: ``r``, ``u`` (mean |u|,
all three components), ``u_sd``, ``u_radial``, ``count``; ``n_power`` from ``A r^-n`` over
``fit_range`` (default 2a–8a: clear of the cell's discrete outline and of the free faces at
10a) and ``n_finite`` from ``A r^-n + B r^n`` over ``finite_fit_range``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.network.analysis import ring_average, ring_edges
from dvcpipe.network.lattice import Network, cubic_lattice_3d, dilute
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

__all__ = ["NAME", "Params", "SphereModel", "build", "figures", "simulate"]

NAME = "sphere"


@dataclass(frozen=True)
class Params(BaseParams):
    """Parameters of one contracting-sphere run (shared fields: `BaseParams`).

    Attributes
    ----------
    connectivity : float
        Up to 14 (the undiluted cubic lattice); default 14.
    nodes : int
        Nodes per cube side, odd (a node at the centre), >= 5.
    box_ratio : float
        Cube side over a.
    contraction : float
        Inward displacement of the cell nodes over a, in (0, 1).
    fit_range, finite_fit_range : (float, float)
        In-plane r / a ranges of the fits, within [1, box_ratio / 2].
    symmetry : {"quarter", "full"}
        Model x, y >= 0 with mirror planes, or the whole cube.
    """

    connectivity: float = 14.0
    nodes: int = 49
    box_ratio: float = 20.0
    contraction: float = 0.1
    fit_range: tuple[float, float] = (2.0, 8.0)
    finite_fit_range: tuple[float, float] = (2.0, 9.0)
    symmetry: Literal["quarter", "full"] = "quarter"

    def __post_init__(self) -> None:
        self.check_common(14.0)
        if self.nodes < 5 or self.nodes % 2 != 1:
            raise InputError(f"nodes must be odd and >= 5 (a node at the centre), "
                             f"got {self.nodes}")
        if not 0.0 < self.contraction < 1.0:
            raise InputError(f"contraction must be in (0, 1), got {self.contraction}")
        if self.symmetry not in ("quarter", "full"):
            raise InputError(f"symmetry must be 'quarter' or 'full', got {self.symmetry!r}")
        h = self.box_ratio / (self.nodes - 1)
        if not h < 1.0:
            raise InputError(f"spacing box_ratio/(nodes-1) = {h:g} a must be below the cell "
                             "radius; add nodes")
        check_fit_ranges(self, self.box_ratio / 2, "box_ratio/2")


@dataclass(frozen=True)
class SphereModel:
    """The assembled problem.

    Attributes
    ----------
    network : Network
    prescribed : ndarray, shape (N, 3)
    cell : ndarray, shape (N,), bool
    layer : ndarray, shape (N,), bool
        Nodes of the lattice layer z = 0.
    h, half : float
        Spacing and half the cube side.
    planes : list of Plane
        The mirror planes used.
    """

    network: Network
    prescribed: np.ndarray
    cell: np.ndarray
    layer: np.ndarray
    h: float
    half: float
    planes: list


def build(params: Params) -> SphereModel:
    """Cube (or its quarter), mirror jitter, cell outline, dilution, conditions."""
    n = params.nodes
    c = (n - 1) // 2
    h = params.box_ratio / (n - 1)
    half = c * h
    bottom = Plane(2, -half)
    if params.symmetry == "quarter":
        planes = [Plane(0), Plane(1), bottom]
        lattice = cubic_lattice_3d((c + 1, c + 1, n), h)
        shift = np.array([0.0, 0.0, half])
    else:
        planes = [bottom]
        lattice = cubic_lattice_3d(n, h)
        shift = np.full(3, half)
    net = replace(lattice, nodes=lattice.nodes - shift)
    layer = Plane(2, 0.0).on(net.nodes, h)
    jitter_rng, dilution_rng = seeds(params.seed)
    net = mirror_jitter(net, params.jitter, planes, seed=jitter_rng)
    r = np.sqrt(np.einsum("ij,ij->i", net.nodes, net.nodes))
    net, cell = cut_cell(net, r <= 1.0 + h / 2, shell=np.abs(r - 1.0) <= h / 2)
    layer = layer[net.info["node_index"]]
    net = dilute(net, params.connectivity, weak=params.weak, seed=dilution_rng)
    net = halve_in_plane(net, planes)
    net.info.update(seed=params.seed, symmetry=params.symmetry)
    prescribed = np.full(net.nodes.shape, np.nan)
    xc = net.nodes[cell]
    prescribed[cell] = -params.contraction * xc / np.linalg.norm(xc, axis=1)[:, None]
    prescribed = mirror_conditions(prescribed, net.nodes, planes, h)
    return SphereModel(network=net, prescribed=prescribed, cell=cell, layer=layer & ~cell,
                       h=h, half=half, planes=planes)


def simulate(params: Params) -> SceneResult:
    """Run one contracting sphere.

    Returns
    -------
    SceneResult
        ``scalars``: convergence, size and timing (``converged``, ``iterations``,
        ``residual``, ``solve_s``, ``n_nodes``, ``n_elements``, ``dof``,
        ``connectivity_actual``, ``cell_nodes``), the fits ``n_power``, ``n_power_stderr``,
        ``A_power``, ``rms_power``, ``n_finite``, ... (NaN when unconverged) and
        ``strain_*``. ``arrays``: the in-plane ring profile ``r``, ``u``, ``u_sd``,
        ``u_radial``, ``count``; ``strain_bins``, ``strain_counts``; with ``store_fields``
        the fields.
    """
    model = build(params)
    net = model.network
    sol, solve_s = solve_scene(net, model.prescribed, params)
    flat = net.nodes[model.layer].copy()
    flat[:, 2] = 0.0
    profile = ring_average(flat, sol.u[model.layer], centre=(0.0, 0.0, 0.0),
                           edges=ring_edges(1.0, model.half, model.h))
    scalars = base_scalars(net, model.prescribed, sol, solve_s)
    scalars["cell_nodes"] = int(np.count_nonzero(model.cell))
    scalars.update(fit_profile(profile, params.fit_range, params.finite_fit_range,
                               valid=bool(sol.converged)))
    arrays = {"r": profile.r, "u": profile.u, "u_sd": profile.u_sd,
              "u_radial": profile.u_radial, "count": profile.count,
              **strain_histogram(sol.strain, net.strong)}
    if params.store_fields:
        arrays.update(field_arrays(net, sol))
    return SceneResult(scene=NAME, params=plain(params), scalars=scalars, arrays=arrays,
                       network=net, solution=sol)


def figures() -> dict[str, FigureSpec]:
    """The seed-averaged in-plane u(r) profiles."""
    return {"profiles": FigureSpec("profiles")}
