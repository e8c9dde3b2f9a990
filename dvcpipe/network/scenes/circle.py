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
fit_profile(profile, fit_range, finite_fit_range, *, valid=True)
    The decay fits of a ring profile (shared with the other circle-type scenes).
make_law(name, rho, options)
    ``"bilinear"`` / ``"wlc"`` → the law object of `dvcpipe.network.laws`.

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
further out. Its displacement ω r grows with r and, far out, exceeds the decaying radial
part (at C = 5 by a factor of ~50 at r = 48a), which would turn the fitted n negative. An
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
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.network.analysis import (
    RingProfile,
    rigid_rotation,
    ring_average,
    ring_edges,
    rotate_frame,
    strain_summary,
)
from dvcpipe.network.lattice import (
    Network,
    dilute,
    jitter,
    remove_elements,
    select_nodes,
    square_lattice_2d,
)
from dvcpipe.network.scenes import SceneResult
from dvcpipe.network.scenes._common import check_continuation, solve_scene

__all__ = ["NAME", "CircleModel", "Params", "build", "fit_profile", "lame_annulus", "make_law",
           "simulate"]

NAME = "circle"

# Edges of the strain histogram stored with every run: symmetric, finest near zero.
_STRAIN_BINS = np.concatenate([-np.geomspace(1.0, 1e-6, 31), np.geomspace(1e-6, 1.0, 31)])


@dataclass(frozen=True)
class Params:
    """Parameters of one contracting-circle run.

    Attributes
    ----------
    connectivity : float
        Target mean connectivity C of strong elements, 0 < C <= 8.
    rho : float
        Compression/tension stiffness ratio of the law, 0 < ρ <= 1.
    law : {"bilinear", "wlc"}
        Constitutive law (`dvcpipe.network.laws`).
    law_options : dict
        Extra keyword arguments of the law (e.g. its stiffening parameter).
    resolution : float
        a / h, cell radius over lattice spacing, >= 1. The default 2 comes from the
        convergence study in docs/network.md (n converged at C = 8; below C ≈ 6 a/h is a
        physical parameter, the cell size in units of the network's heterogeneity).
    outer_ratio : float
        b / a, outer radius over cell radius, > 2 + fit ranges.
    contraction : float
        Inward displacement of the cell nodes over a, in (0, 1).
    jitter : float
        Node jitter as a fraction of h, in [0, 1).
    weak : float
        Rigidity of a weak (deleted) element relative to a strong one, in (0, 1).
    seed : int
        Seeds jitter and dilution (independent streams).
    fit_range : (float, float)
        r / a range of the ``A r^-n`` fit.
    finite_fit_range : (float, float)
        r / a range of the ``A r^-n + B r^n`` fit.
    geometric : bool
        Geometrically exact solve (False: the solver's small-displacement option).
    tol : float
        Solver tolerance: out-of-balance force over reaction force.
    max_iterations, load_steps : int or None
        Solver limits; None takes the solver's defaults.
    linear_solver : str
        Passed to the solver ("auto" picks the fastest available).
    frame : {"far-field", "cell"}
        Frame of the ring-averaged |u|: "far-field" (default) subtracts the rigid rotation of
        the outer half of the disc, as an experiment whose gel is held far away sees it;
        "cell" keeps the solved displacement, relative to the non-rotating cell.
    continuation : float
        Weak-element rigidity a continuation starts from, going down by decades to
        ``weak`` (see `solve_scene` in the scenes' shared module); 0 solves the problem
        directly. Default 1e-4.
    store_fields : bool
        Also store nodes, elements, u and element strains with the result (large).
    """

    connectivity: float = 8.0
    rho: float = 0.1
    law: Literal["bilinear", "wlc"] = "bilinear"
    law_options: dict[str, float] = field(default_factory=dict)
    resolution: float = 2.0
    outer_ratio: float = 50.0
    contraction: float = 0.1
    jitter: float = 0.2
    weak: float = 1e-6
    seed: int = 0
    fit_range: tuple[float, float] = (2.0, 10.0)
    finite_fit_range: tuple[float, float] = (2.0, 40.0)
    geometric: bool = True
    tol: float = 1e-8
    max_iterations: int | None = None
    load_steps: int | None = None
    linear_solver: str = "auto"
    continuation: float = 1e-4
    frame: Literal["far-field", "cell"] = "far-field"
    store_fields: bool = False

    def __post_init__(self) -> None:
        if not 0.0 < self.connectivity <= 8.0:
            raise InputError(
                f"connectivity must be in (0, 8] for the 2D lattice (its maximum is C = 8), "
                f"got {self.connectivity}"
            )
        if not 0.0 < self.rho <= 1.0:
            raise InputError(f"rho must be in (0, 1], got {self.rho}")
        if self.law not in ("bilinear", "wlc"):
            raise InputError(f"law must be 'bilinear' or 'wlc', got {self.law!r}")
        if not self.resolution >= 1.0:
            raise InputError(f"resolution a/h must be >= 1, got {self.resolution}")
        if not 0.0 < self.contraction < 1.0:
            raise InputError(f"contraction must be in (0, 1) (a fraction of a), "
                             f"got {self.contraction}")
        if not 0.0 <= self.jitter < 1.0:
            raise InputError(f"jitter must be in [0, 1) (a fraction of h), got {self.jitter}")
        if not 0.0 < self.weak < 1.0:
            raise InputError(f"weak must be in (0, 1), got {self.weak}")
        if not self.tol > 0:
            raise InputError(f"tol must be > 0, got {self.tol}")
        check_continuation(self.continuation, self.weak)
        if self.frame not in ("far-field", "cell"):
            raise InputError(f"frame must be 'far-field' or 'cell', got {self.frame!r}")
        for name in ("fit_range", "finite_fit_range"):
            lo, hi = getattr(self, name)
            if not 1.0 <= lo < hi <= self.outer_ratio:
                raise InputError(
                    f"{name} must satisfy 1 <= r_min < r_max <= outer_ratio "
                    f"({self.outer_ratio}) in units of a, got ({lo}, {hi})"
                )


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


def make_law(name: str, rho: float, options: dict[str, float] | None = None):
    """The law object of `dvcpipe.network.laws` for a scene's ``law`` name."""
    from dvcpipe.network import laws

    options = dict(options or {})
    try:
        if name == "bilinear":
            return laws.Bilinear(rho, **options)
        if name == "wlc":
            return laws.WormLikeChain(rho, **options)
    except TypeError as exc:
        raise InputError(f"law {name!r}: {exc}") from None
    raise InputError(f"unknown law {name!r}; use 'bilinear' or 'wlc'")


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
    jitter_seed, dilution_seed = np.random.SeedSequence(params.seed).spawn(2)
    net = jitter(net, params.jitter, seed=np.random.default_rng(jitter_seed))
    r = np.sqrt(np.einsum("ij,ij->i", net.nodes, net.nodes))
    keep = r >= a - h / 2
    net = select_nodes(net, keep)
    cell = r[keep] <= a + h / 2
    net = remove_elements(net, cell[net.elements[:, 0]] & cell[net.elements[:, 1]])
    net = dilute(net, params.connectivity, weak=params.weak,
                 seed=np.random.default_rng(dilution_seed))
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
        ``store_fields`` also ``nodes``, ``elements``, ``strong``, ``displacement`` (as
        solved, cell frame), ``strain``. ``network`` and ``solution`` are attached in memory.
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
    scalars = {
        "converged": bool(sol.converged),
        "iterations": int(sol.iterations),
        "residual": float(sol.residual),
        "solve_s": solve_s,
        "n_nodes": net.n_nodes,
        "n_elements": net.n_elements,
        "dof": int(np.count_nonzero(np.isnan(model.prescribed))),
        "connectivity_actual": net.connectivity,
        "cell_radius": float(np.mean(np.linalg.norm(net.nodes[model.cell], axis=1))),
        "rotation_outer": omega,
    }
    scalars.update(fit_profile(profile, params.fit_range, params.finite_fit_range,
                               valid=bool(sol.converged)))
    scalars.update({f"strain_{k}": v
                    for k, v in strain_summary(sol.strain, strong=net.strong).items()})
    counts, _ = np.histogram(np.clip(sol.strain[net.strong], -1.0, 1.0), bins=_STRAIN_BINS)
    arrays = {"r": profile.r, "u": profile.u, "u_sd": profile.u_sd,
              "u_radial": profile.u_radial, "count": profile.count,
              "strain_bins": _STRAIN_BINS, "strain_counts": counts}
    if params.store_fields:
        arrays.update(nodes=net.nodes, elements=net.elements, strong=net.strong,
                      displacement=np.asarray(sol.u), strain=np.asarray(sol.strain))
    return SceneResult(scene=NAME, params=_plain(params), scalars=scalars, arrays=arrays,
                       network=net, solution=sol)


def fit_profile(profile: RingProfile, fit_range: tuple[float, float],
                finite_fit_range: tuple[float, float], *, valid: bool = True) -> dict:
    """Fits of a ring profile (r in units of a): ``A r^-n`` and ``A r^-n + B r^n``.

    Returns NaN fits when `valid` is false (an unconverged solve is not fitted), and raises
    `InputError` when a range holds fewer than 4 rings.
    """
    from dvcpipe.fit import fit_finite_domain, fit_power_law

    keys = ("n_power", "n_power_stderr", "A_power", "rms_power",
            "n_finite", "n_finite_stderr", "A_finite", "B_finite", "rms_finite", "n_radial")
    if not valid:
        return dict.fromkeys(keys, float("nan"))
    sel_p = _in_range(profile, fit_range)
    sel_f = _in_range(profile, finite_fit_range)
    p = fit_power_law(profile.r[sel_p], profile.u[sel_p], method="log")
    f = fit_finite_domain(profile.r[sel_f], profile.u[sel_f], method="log")
    # The inward radial part alone, where it is positive over the whole range: it leaves out
    # the tangential motion (rotation of floppy regions) that |u| includes.
    radial = profile.u_radial[sel_p]
    n_radial = (fit_power_law(profile.r[sel_p], radial, method="log").n
                if np.all(radial > 0) else float("nan"))
    return {"n_power": p.n, "n_power_stderr": p.n_stderr, "A_power": p.A, "rms_power": p.rms,
            "n_finite": f.n, "n_finite_stderr": f.n_stderr, "A_finite": f.A, "B_finite": f.B,
            "rms_finite": f.rms, "n_radial": n_radial}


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


def _in_range(profile: RingProfile, rng: tuple[float, float]) -> np.ndarray:
    sel = (profile.r >= rng[0]) & (profile.r <= rng[1]) & (profile.u > 0)
    if np.count_nonzero(sel) < 4:
        raise InputError(f"fit range {rng} (units of a) holds fewer than 4 rings; "
                         "widen it or raise the resolution")
    return sel


def _plain(params: Params) -> dict:
    d = asdict(params)
    d["fit_range"] = list(params.fit_range)
    d["finite_fit_range"] = list(params.finite_fit_range)
    return d
