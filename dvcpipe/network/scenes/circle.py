"""Scene: a contracting circular cell in a 2D fibre network (SPEC section 3).

Public surface
--------------
NAME = "circle"
Params
    Scene parameters (connectivity, ρ, law, resolution a/h, b/a, contraction, jitter, weak
    stiffness, seed, fit ranges, solver options).
build(params) -> CircleModel
    The network, the prescribed displacements and the cell's nodes.
simulate(params) -> SceneResult
    Build, solve, ring-average |u|, fit ``A r^-n`` and ``A r^-n + B r^n``, summarise strains.
lame_annulus(r, *, a, b, u_a, lam, mu)
    The plane-elastic reference: radial displacement of an isotropic annulus a < r < b with
    u_r(a) = u_a and a traction-free outer edge.
figures() -> dict[str, FigureSpec]
    The u(r) profiles (the sweep's n-versus-parameter figure is drawn for every decay scene).

Geometry
--------
Lengths are in units of the cell radius a (a = 1); the lattice spacing is h = 1 / resolution
and every element has rigidity k = 1, so displacements come out in units of a and forces in
units of k. The domain is the disc r <= b = outer_ratio · a, cut from a square lattice centred
on a node by the *lattice* positions (so the outer edge does not depend on the seed); the
nodes are then jittered. The cell outline is the ring of nodes with (jittered)
``|r - a| <= h/2``, so its mean radius is a to within a small fraction of h; these nodes are
displaced by ``contraction · a`` radially inward, both components prescribed, which also
removes the rigid rotation. The ring is one to two nodes thick and closed, so no matrix node
is joined to a node further inside; those nodes and the elements joining two cell nodes
carry nothing and are removed. The outer boundary is free.
Dilution to the target connectivity (see `dvcpipe.network.lattice`) then acts on the
remaining elements, matrix-to-cell elements included.

Rotation
--------
The cell nodes are held in both components, so the problem has no rigid-body mode. Still,
the free matrix can turn rigidly relative to the cell: a jittered, diluted network is
chiral, its response to the radial pull near the cell includes a small twist, and with a
traction-free outer edge nothing resists the resulting rigid rotation ω of everything
further out. Its displacement ω r grows with r and, far out, can exceed the decaying radial
part many times (docs/network.md), which would turn the fitted n negative. An
experiment sees the gel held far away and the cell turning instead, so by default
(``frame = "far-field"``) the least-squares rigid rotation of the outer half of the disc,
``rotation_outer``, is subtracted before ring averaging. The radial part, and with it
``n_radial``, does not depend on the frame.

Outputs
-------
|u| averaged over rings of width h from r = a to the last full ring inside b
(`dvcpipe.network.analysis.ring_average`); ``A r^-n`` fitted over
``fit_range`` = [2a, 10a] by default, the span of r/a of the measured curves (12–80 µm from
cells ≈ 10 µm in radius), and ``A r^-n + B r^n`` over ``finite_fit_range`` = [2a, 40a], which
includes the outer part where the free edge bends the curve; both by least squares on ln u
(`dvcpipe.fit`, method "log"). Rings closer than 2a are left out of both: there the cell's
jagged discrete outline dominates. Element strains are summarised over the strong elements
(`dvcpipe.network.analysis.strain_summary`) and binned into a histogram.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.network.analysis import rigid_rotation, ring_average, ring_edges, rotate_frame
from dvcpipe.network.lattice import (
    Network,
    dilute,
    jitter,
    remove_elements,
    select_nodes,
    square_lattice_2d,
)
from dvcpipe.network.scenes import FigureSpec, SceneResult
from dvcpipe.network.scenes._common import (
    BaseParams,
    base_scalars,
    check_fit_ranges,
    field_arrays,
    fit_profile,
    plain,
    profile_arrays,
    seeds,
    solve_scene,
    strain_histogram,
)

__all__ = ["NAME", "CircleModel", "Params", "build", "figures", "lame_annulus", "simulate"]

NAME = "circle"


@dataclass(frozen=True)
class Params(BaseParams):
    """Parameters of one contracting-circle run (shared fields: `BaseParams`).

    Attributes
    ----------
    connectivity : float
        Target mean connectivity C of strong elements, 0 < C <= 8.
    resolution : float
        a / h, cell radius over lattice spacing, >= 1. The default 2 comes from the
        convergence study in docs/network.md (n converged at C = 8; below C ≈ 6 a/h is a
        physical parameter, the cell size in units of the network's heterogeneity).
    outer_ratio : float
        b / a, outer radius over cell radius, > 2 + fit ranges.
    contraction : float
        Inward displacement of the cell nodes over a, in (0, 1).
    fit_range : (float, float)
        r / a range of the ``A r^-n`` fit.
    finite_fit_range : (float, float)
        r / a range of the ``A r^-n + B r^n`` fit.
    frame : {"far-field", "cell"}
        Frame of the ring-averaged |u|: "far-field" (default) subtracts the rigid rotation of
        the outer half of the disc, as an experiment whose gel is held far away sees it;
        "cell" keeps the solved displacement, relative to the non-rotating cell.
    """

    resolution: float = 2.0
    outer_ratio: float = 50.0
    contraction: float = 0.1
    fit_range: tuple[float, float] = (2.0, 10.0)
    finite_fit_range: tuple[float, float] = (2.0, 40.0)
    frame: Literal["far-field", "cell"] = "far-field"

    def __post_init__(self) -> None:
        self.check_common(8.0)
        if not self.resolution >= 1.0:
            raise InputError(f"resolution a/h must be >= 1, got {self.resolution}")
        if not 0.0 < self.contraction < 1.0:
            raise InputError(f"contraction must be in (0, 1) (a fraction of a), "
                             f"got {self.contraction}")
        if self.frame not in ("far-field", "cell"):
            raise InputError(f"frame must be 'far-field' or 'cell', got {self.frame!r}")
        check_fit_ranges(self, self.outer_ratio, "outer_ratio")


@dataclass(frozen=True)
class CircleModel:
    """The assembled problem of one run.

    Attributes
    ----------
    network : Network
        Matrix and cell nodes with their elements (a = 1, k = 1).
    prescribed : ndarray, shape (N, 2)
        Prescribed displacement components (NaN = free): the cell nodes' inward motion.
    cell : ndarray, shape (N,), bool
        The cell's nodes.
    a, b, h : float
        Cell radius, outer radius, lattice spacing.
    """

    network: Network
    prescribed: np.ndarray
    cell: np.ndarray
    a: float
    b: float
    h: float


def build(params: Params) -> CircleModel:
    """Lattice disc, jitter, cell, dilution and prescribed displacements (see module doc)."""
    a = 1.0
    h = a / params.resolution
    b = params.outer_ratio * a
    m = math.ceil(b / h)
    lattice = square_lattice_2d(2 * m + 1, h)
    grid = lattice.nodes - m * h
    lattice = Network(nodes=grid, elements=lattice.elements, stiffness=lattice.stiffness,
                      strong=lattice.strong, info=lattice.info)
    disc = np.einsum("ij,ij->i", grid, grid) <= b * b * (1.0 + 1e-12)
    net = select_nodes(lattice, disc)
    jitter_rng, dilution_rng = seeds(params.seed)
    net = jitter(net, params.jitter, seed=jitter_rng)
    r = np.sqrt(np.einsum("ij,ij->i", net.nodes, net.nodes))
    keep = r >= a - h / 2
    net = select_nodes(net, keep)
    cell = r[keep] <= a + h / 2
    net = remove_elements(net, cell[net.elements[:, 0]] & cell[net.elements[:, 1]])
    net = dilute(net, params.connectivity, weak=params.weak, seed=dilution_rng)
    net.info.update(seed=params.seed, a=a, b=b)
    prescribed = np.full(net.nodes.shape, np.nan)
    xc = net.nodes[cell]
    prescribed[cell] = -params.contraction * a * xc / np.linalg.norm(xc, axis=1)[:, None]
    return CircleModel(network=net, prescribed=prescribed, cell=cell, a=a, b=b, h=h)


def simulate(params: Params) -> SceneResult:
    """Run one contracting-circle model.

    Returns
    -------
    SceneResult
        ``scalars``: ``converged``, ``iterations``, ``residual``, ``solve_s``, ``n_nodes``,
        ``n_elements``, ``dof``, ``connectivity_actual``, ``cell_radius`` (mean radius of the
        cell nodes), ``rotation_outer`` (rigid rotation of r > b/2, rad), the fits
        ``n_power``, ``n_power_stderr``, ``A_power``, ``rms_power``,
        ``n_finite``, ``n_finite_stderr``, ``A_finite``, ``B_finite``, ``rms_finite`` (NaN when
        the solve did not converge), ``n_radial`` (power fitted to the inward radial
        component over ``fit_range``; NaN where it is not positive throughout) and the strain
        summary prefixed ``strain_``.
        ``arrays``: the ring profile ``r``, ``u``, ``u_sd``, ``u_radial``, ``count`` (units
        of a), ``strain_bins`` and ``strain_counts`` (strong elements), and with
        ``store_fields`` also ``nodes``, ``elements``, ``strong``, ``stiffness``,
        ``displacement`` (as solved, cell frame), ``strain``. ``network`` and ``solution``
        are attached in memory.
    """
    model = build(params)
    net = model.network
    sol, solve_s = solve_scene(net, model.prescribed, params)

    # The free matrix may turn rigidly relative to the cell (see the module docstring).
    omega = rigid_rotation(net.nodes, sol.u, centre=(0.0, 0.0), r_min=model.b / 2,
                           r_max=model.b)
    u = sol.u
    if params.frame == "far-field":
        u = rotate_frame(net.nodes, sol.u, omega, centre=(0.0, 0.0))
    edges = ring_edges(model.a, model.b, model.h)
    profile = ring_average(net.nodes, u, centre=(0.0, 0.0), edges=edges)
    scalars = base_scalars(net, model.prescribed, sol, solve_s)
    scalars["cell_radius"] = float(np.mean(np.linalg.norm(net.nodes[model.cell], axis=1)))
    scalars["rotation_outer"] = omega
    scalars.update(fit_profile(profile, params.fit_range, params.finite_fit_range,
                               valid=bool(sol.converged)))
    arrays = {**profile_arrays(profile), **strain_histogram(sol.strain, net.strong)}
    if params.store_fields:
        arrays.update(field_arrays(net, sol))
    return SceneResult(scene=NAME, params=plain(params), scalars=scalars, arrays=arrays,
                       network=net, solution=sol)


def figures() -> dict[str, FigureSpec]:
    """The scene's own figure: the seed-averaged u(r) profiles."""
    return {"profiles": FigureSpec("profiles")}


def lame_annulus(r: np.ndarray, *, a: float, b: float, u_a: float, lam: float,
                 mu: float) -> np.ndarray:
    """Radial displacement of a plane-elastic isotropic annulus, traction-free at r = b.

    ``u_r = A r + B / r`` with ``σ_rr = 2(λ+μ) A - 2μ B / r²``; ``σ_rr(b) = 0`` gives
    ``A = μ B / ((λ+μ) b²)`` and ``u_r(a) = u_a`` fixes B. λ, μ are the 2D Lamé constants.

    Parameters
    ----------
    r : array_like
        Radii, a <= r <= b.
    a, b : float
        Inner and outer radius.
    u_a : float
        Radial displacement at r = a (negative for contraction).
    lam, mu : float
        2D Lamé constants.
    """
    r = np.asarray(r, dtype=np.float64)
    c = mu / ((lam + mu) * b * b)
    big_b = u_a / (c * a + 1.0 / a)
    return big_b * (c * r + 1.0 / r)
