"""Building blocks shared by the scenes: parameters, mirror planes, cells cut out of a
lattice, the solve with a scene's options, the profile fits and the usual summary numbers.

Private to `dvcpipe.network.scenes`; the scenes' own modules are the public surface.

Mirror planes
-------------
A problem that is mirror-symmetric about a plane is modelled on one side only. The plane's
nodes keep the normal coordinate of the lattice (their jitter is tangential only), their
normal displacement is prescribed zero, and every element lying *in* the plane (both ends
on it) gets half its rigidity, because in the full network it is shared by the two mirror
halves. With these three rules the half model is exactly the half of a mirror-symmetric
full network (`reflect` builds that full network; the tests compare the two), and its
energy is half the full one. A plane saves the nodes on one side of it: a half, a quarter
with two planes.

Cells
-----
A cell is a region of the lattice (an ellipse, a ball). `cut_cell` keeps its outline — by
default the inside nodes with an element to an outside node, one to two nodes thick and
closed — and removes the other inside nodes and the elements joining two outline nodes; the
scene prescribes the outline's displacement.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.fit import fit_finite_domain, fit_power_law
from dvcpipe.network.analysis import RingProfile, strain_summary
from dvcpipe.network.lattice import Network, jitter, remove_elements, select_nodes
from dvcpipe.network.laws import make_law
from dvcpipe.network.solver import solve

# Edges of the strain histogram stored with every run: symmetric, finest near zero.
STRAIN_BINS = np.concatenate([-np.geomspace(1.0, 1e-6, 31), np.geomspace(1e-6, 1.0, 31)])


@dataclass(frozen=True)
class BaseParams:
    """Parameters every network scene shares.

    Attributes
    ----------
    connectivity : float
        Target mean connectivity C of strong elements, up to the lattice's maximum
        (8 in 2D, 14 in 3D).
    rho : float
        Compression/tension stiffness ratio of the law, 0 < ρ <= 1.
    law : {"bilinear", "wlc"}
    law_options : dict
        Extra keyword arguments of the law.
    jitter : float
        Node jitter as a fraction of the spacing h, in [0, 1).
    weak : float
        Rigidity of a weak (deleted) element relative to a strong one, in (0, 1).
    seed : int
        Seeds jitter and dilution (independent streams).
    geometric : bool
        Geometrically exact solve (False: linearised kinematics).
    tol : float
        Solver tolerance: out-of-balance force over reaction force.
    max_iterations, load_steps : int or None
        Solver limits; None takes the solver's defaults.
    linear_solver : str
        Passed to the solver.
    continuation : float
        Weak-element rigidity (relative, like ``weak``) a continuation starts from, going
        down by decades to ``weak`` (`solve_scene`); 0 solves the problem directly.
        Default 1e-4.
    store_fields : bool
        Also store nodes, elements, displacements and element strains with the result.
    """

    connectivity: float = 8.0
    rho: float = 0.1
    law: Literal["bilinear", "wlc"] = "bilinear"
    law_options: dict[str, float] = field(default_factory=dict)
    jitter: float = 0.2
    weak: float = 1e-6
    seed: int = 0
    geometric: bool = True
    tol: float = 1e-8
    max_iterations: int | None = None
    load_steps: int | None = None
    linear_solver: str = "auto"
    continuation: float = 1e-4
    store_fields: bool = False

    def check_common(self, c_max: float) -> None:
        """Validate the shared fields; `c_max` is the lattice's maximum connectivity."""
        if not 0.0 < self.connectivity <= c_max:
            raise InputError(f"connectivity must be in (0, {c_max:g}] for this lattice (its "
                             f"maximum is C = {c_max:g}), got {self.connectivity}")
        if not 0.0 < self.rho <= 1.0:
            raise InputError(f"rho must be in (0, 1], got {self.rho}")
        if self.law not in ("bilinear", "wlc"):
            raise InputError(f"law must be 'bilinear' or 'wlc', got {self.law!r}")
        if not 0.0 <= self.jitter < 1.0:
            raise InputError(f"jitter must be in [0, 1) (a fraction of h), got {self.jitter}")
        if not 0.0 < self.weak < 1.0:
            raise InputError(f"weak must be in (0, 1), got {self.weak}")
        if not self.tol > 0:
            raise InputError(f"tol must be > 0, got {self.tol}")
        check_continuation(self.continuation, self.weak)


def check_continuation(value: float, weak: float) -> None:
    """`continuation` must be 0 (off) or a rigidity in [weak, 1)."""
    if not (value == 0.0 or weak <= value < 1.0):
        raise InputError(f"continuation must be 0 (off) or a weak-element rigidity in "
                         f"[weak, 1) = [{weak:g}, 1), got {value!r}")


def check_fit_ranges(params: Any, upper: float, upper_name: str, *, lower: float = 1.0,
                     lower_name: str | None = None, open_below: bool = False) -> None:
    """Check ``params.fit_range`` and ``params.finite_fit_range`` of a decay scene.

    Each must be a pair (lo, hi) of radii in units of a with ``lower <= lo < hi <= upper``
    (``lower < lo`` with `open_below`); `upper_name` and `lower_name` (if the lower bound is
    not a plain number) name in the message what sets each bound, e.g. ``"outer_ratio"``.

    Raises
    ------
    InputError
        Naming the range that fails and the bounds it must satisfy.
    """
    low = f"{lower:g}" if lower_name is None else f"{lower_name} ({lower:g})"
    rule = f"{low} {'<' if open_below else '<='} lo < hi <= {upper_name} ({upper:g})"
    for name in ("fit_range", "finite_fit_range"):
        value = getattr(params, name)
        try:
            lo, hi = value
            ok = (lower < lo if open_below else lower <= lo) and lo < hi <= upper
        except (TypeError, ValueError):
            raise InputError(f"{name} must be a pair (lo, hi) of radii in units of a, "
                             f"got {value!r}") from None
        if not ok:
            raise InputError(f"{name} must satisfy {rule} in units of a, got ({lo}, {hi})")


def plain(params) -> dict:
    """Parameters as JSON-ready values (tuples as lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(params).items()}


def seeds(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators for jitter and dilution (as the circle scene draws them)."""
    jitter_seed, dilution_seed = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(jitter_seed), np.random.default_rng(dilution_seed)


@dataclass(frozen=True)
class Plane:
    """The mirror plane ``x[axis] = value``."""

    axis: int
    value: float = 0.0

    def on(self, positions: np.ndarray, h: float) -> np.ndarray:
        """Nodes on the plane (lattice positions within round-off of it), shape (N,)."""
        return np.abs(positions[:, self.axis] - self.value) <= 1e-9 * h


def mirror_jitter(net: Network, fraction: float, planes: list[Plane], *,
                  seed: np.random.Generator) -> Network:
    """`jitter` the nodes, keeping each plane's nodes on it (tangential jitter only)."""
    h = float(net.info["spacing"])
    on = [p.on(net.nodes, h) for p in planes]
    out = jitter(net, fraction, seed=seed)
    nodes = out.nodes.copy()
    for p, mask in zip(planes, on, strict=True):
        nodes[mask, p.axis] = p.value
    return replace(out, nodes=nodes)


def plane_weights(net: Network, planes: list[Plane]) -> np.ndarray:
    """Share of each element that belongs to the modelled part: 1/2 per mirror plane it lies
    in, else 1, shape (M,). Sums over elements weighted by it count each element of the full
    mirror-symmetric network once per image."""
    h = float(net.info["spacing"])
    w = np.ones(net.n_elements)
    for p in planes:
        on = p.on(net.nodes, h)
        w[on[net.elements[:, 0]] & on[net.elements[:, 1]]] *= 0.5
    return w


def halve_in_plane(net: Network, planes: list[Plane]) -> Network:
    """Halve the rigidity of elements lying in a mirror plane (once per plane)."""
    return replace(net, stiffness=net.stiffness * plane_weights(net, planes))


def mirror_conditions(prescribed: np.ndarray, nodes: np.ndarray, planes: list[Plane],
                      h: float) -> np.ndarray:
    """Zero normal displacement on each plane's nodes (components not already prescribed)."""
    out = prescribed.copy()
    for p in planes:
        on = p.on(nodes, h)
        col = out[:, p.axis]
        col[on & np.isnan(col)] = 0.0
    return out


def reflect(net: Network, plane: Plane) -> tuple[Network, np.ndarray]:
    """The full mirror-symmetric network of a half model.

    Off-plane nodes and the elements not lying in the plane are mirrored; in-plane elements
    get back their full rigidity. Returns the network (the half's nodes first, then the
    mirror images) and ``index``: for every node of the full network, the half-model node it
    is or mirrors (`reflect_field` maps a displacement field with it).
    """
    h = float(net.info["spacing"])
    on = plane.on(net.nodes, h)
    off = np.flatnonzero(~on)
    image = net.nodes[off].copy()
    image[:, plane.axis] = 2.0 * plane.value - image[:, plane.axis]
    new_id = np.arange(net.n_nodes)
    new_id[off] = net.n_nodes + np.arange(off.size)
    in_plane = on[net.elements[:, 0]] & on[net.elements[:, 1]]
    mirrored = new_id[net.elements[~in_plane]]
    k = net.stiffness.copy()
    k[in_plane] *= 2.0
    full = Network(
        nodes=np.vstack([net.nodes, image]),
        elements=np.vstack([net.elements, mirrored]),
        stiffness=np.concatenate([k, net.stiffness[~in_plane]]),
        strong=np.concatenate([net.strong, net.strong[~in_plane]]),
        info={**net.info},
    )
    index = np.concatenate([np.arange(net.n_nodes), off])
    return full, index


def reflect_field(u: np.ndarray, index: np.ndarray, n_half: int, axis: int) -> np.ndarray:
    """Displacements on a `reflect`-ed network: images copy their node, normal negated."""
    out = u[index].copy()
    out[n_half:, axis] *= -1.0
    return out


def cut_cell(net: Network, inside: np.ndarray,
             shell: np.ndarray | None = None) -> tuple[Network, np.ndarray]:
    """Remove a cell's interior: returns the network and the outline mask ``cell`` (N,).

    Parameters
    ----------
    net : Network
    inside : ndarray, shape (N,), bool
        Nodes inside (or on) the cell's surface.
    shell : ndarray, shape (N,), bool, optional
        The outline to keep (a subset of `inside`); default: the inside nodes with an
        element to an outside node. Elements from the matrix to removed nodes go with them.
    """
    el = net.elements
    if shell is None:
        touches_out = np.zeros(net.n_nodes, dtype=bool)
        cross = inside[el[:, 0]] != inside[el[:, 1]]
        touches_out[el[cross].ravel()] = True
        shell = inside & touches_out
    keep = ~inside | shell
    net = select_nodes(net, keep)
    cell = shell[keep]
    net = remove_elements(net, cell[net.elements[:, 0]] & cell[net.elements[:, 1]])
    if not cell.any():
        raise InputError("the cell holds no lattice node; raise the resolution")
    return net, cell


def solve_scene(net: Network, prescribed: np.ndarray, params: BaseParams):
    """Solve with the scene's law and solver options; returns ``(solution, seconds)``.

    A network with weak elements whose rigidity ``params.weak`` lies below
    ``params.continuation`` is solved with a continuation in that rigidity: first with the
    weak elements at ``continuation``, then a decade softer each time down to ``weak``, each
    solve starting from the last one's equilibrium (the solver's ``initial``); the last
    solve is the problem as posed, to the same tolerance. Below rigidity percolation the
    strong elements sit at strains of 1e-6 and the mechanisms are held by the weak elements
    alone; started from zero at ``weak = 1e-6``, Newton creeps along them, while the stiffer
    first problems converge in a few iterations each and hand over an equilibrium a few
    Newton steps from the final one (timings in docs/network.md). Because the stages are
    fixed decades, runs with
    different ``weak`` pass through the same intermediate problems. Where a floppy piece
    has several equilibria the path picks one (in the 2D tests, a lower-energy one than the
    solve from zero). The solution's ``iterations`` count every solve;
    ``info["continuation"]`` lists the stages.
    """
    options = {"tol": params.tol, "geometric": params.geometric,
               "linear_solver": params.linear_solver}
    if params.max_iterations is not None:
        options["max_iterations"] = params.max_iterations
    if params.load_steps is not None:
        options["load_steps"] = params.load_steps
    law = make_law(params.law, params.rho, params.law_options)
    t0 = time.perf_counter()
    weak = ~net.strong
    levels = []
    if params.continuation and weak.any():
        level = float(params.continuation)
        while level > params.weak * (1.0 + 1e-9):
            levels.append(level)
            level /= 10.0
    u, stages, iterations = None, [], 0
    for level in levels:
        stiffness = np.where(weak, net.stiffness * (level / params.weak), net.stiffness)
        with warnings.catch_warnings():
            # An unconverged stage only costs time: the next one starts from zero instead.
            warnings.simplefilter("ignore", RuntimeWarning)
            sol = solve(net.nodes, net.elements, stiffness=stiffness, law=law,
                        prescribed=prescribed, initial=u, **options)
        iterations += sol.iterations
        stages.append({"weak": float(f"{level:.6g}"), "iterations": sol.iterations,
                       "converged": bool(sol.converged)})
        u = sol.u if sol.converged else None
    sol = solve(net.nodes, net.elements, stiffness=net.stiffness, law=law,
                prescribed=prescribed, initial=u, **options)
    if stages:
        stages.append({"weak": params.weak, "iterations": sol.iterations,
                       "converged": bool(sol.converged)})
        sol = replace(sol, iterations=iterations + sol.iterations,
                      info={**sol.info, "continuation": stages})
    return sol, time.perf_counter() - t0


def base_scalars(net: Network, prescribed: np.ndarray, sol, solve_s: float) -> dict:
    """Convergence, size and strain-summary numbers every scene reports."""
    out = {
        "converged": bool(sol.converged),
        "iterations": int(sol.iterations),
        "residual": float(sol.residual),
        "solve_s": solve_s,
        "n_nodes": net.n_nodes,
        "n_elements": net.n_elements,
        "dof": int(np.count_nonzero(np.isnan(prescribed))),
        "connectivity_actual": net.connectivity,
    }
    out.update({f"strain_{k}": v
                for k, v in strain_summary(sol.strain, strong=net.strong).items()})
    return out


def strain_histogram(strain: np.ndarray, strong: np.ndarray) -> dict[str, np.ndarray]:
    """``strain_bins`` and ``strain_counts`` of the strong elements."""
    counts, _ = np.histogram(np.clip(strain[strong], -1.0, 1.0), bins=STRAIN_BINS)
    return {"strain_bins": STRAIN_BINS, "strain_counts": counts}


def field_arrays(net: Network, sol) -> dict[str, np.ndarray]:
    """The full fields stored with ``store_fields``."""
    return {"nodes": net.nodes, "elements": net.elements, "strong": net.strong,
            "stiffness": net.stiffness, "displacement": np.asarray(sol.u),
            "strain": np.asarray(sol.strain)}


def fit_profile(profile: RingProfile, fit_range: tuple[float, float],
                finite_fit_range: tuple[float, float], *, valid: bool = True) -> dict:
    """Fits of a ring profile (r in units of a): ``A r^-n`` and ``A r^-n + B r^n``.

    Both by least squares on ln u (`dvcpipe.fit`, method "log"); ``n_radial`` is the power
    of the inward radial component alone over `fit_range`, NaN where that component is not
    positive throughout. Returns NaN fits when `valid` is false (an unconverged solve is not
    fitted), and raises `InputError` when a range holds fewer than 4 rings.
    """
    keys = ("n_power", "n_power_stderr", "A_power", "rms_power",
            "n_finite", "n_finite_stderr", "A_finite", "B_finite", "rms_finite", "n_radial")
    if not valid:
        return dict.fromkeys(keys, float("nan"))
    sel_p = _in_range(profile, fit_range)
    sel_f = _in_range(profile, finite_fit_range)
    p = fit_power_law(profile.r[sel_p], profile.u[sel_p], method="log")
    f = fit_finite_domain(profile.r[sel_f], profile.u[sel_f], method="log")
    # The inward radial part alone leaves out the tangential motion (rotation of floppy
    # regions) that |u| includes.
    radial = profile.u_radial[sel_p]
    n_radial = (fit_power_law(profile.r[sel_p], radial, method="log").n
                if np.all(radial > 0) else float("nan"))
    return {"n_power": p.n, "n_power_stderr": p.n_stderr, "A_power": p.A, "rms_power": p.rms,
            "n_finite": f.n, "n_finite_stderr": f.n_stderr, "A_finite": f.A, "B_finite": f.B,
            "rms_finite": f.rms, "n_radial": n_radial}


def _in_range(profile: RingProfile, rng: tuple[float, float]) -> np.ndarray:
    sel = (profile.r >= rng[0]) & (profile.r <= rng[1]) & (profile.u > 0)
    if np.count_nonzero(sel) < 4:
        raise InputError(f"fit range {rng} (units of a) holds fewer than 4 rings; "
                         "widen it or raise the resolution")
    return sel


def profile_arrays(profile: RingProfile) -> dict[str, np.ndarray]:
    """The ring profile's arrays as every decay scene stores them."""
    return {"r": profile.r, "u": profile.u, "u_sd": profile.u_sd,
            "u_radial": profile.u_radial, "count": profile.count}


def displacement_gradient(positions: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Apparent displacement gradient: least-squares fit ``u = G X + c`` over the nodes.

    Parameters
    ----------
    positions : ndarray, shape (N, d)
        Reference positions.
    u : ndarray, shape (N, d)
        Displacements.

    Returns
    -------
    ndarray, shape (d, d)
        ``G[i, j] = ∂u_i/∂X_j``; its diagonal holds the apparent engineering strains.
    """
    X = np.asarray(positions, dtype=np.float64)
    if X.shape[0] <= X.shape[1]:
        raise InputError(f"a gradient fit needs more than {X.shape[1]} nodes")
    design = np.hstack([X - X.mean(axis=0), np.ones((X.shape[0], 1))])
    coef, *_ = np.linalg.lstsq(design, np.asarray(u, dtype=np.float64), rcond=None)
    return coef[:-1].T
