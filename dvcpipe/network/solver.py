"""Geometrically exact quasi-static solver for pin-jointed networks of axial (truss) elements.

Public surface: `solve` and its result `NetworkSolution`.

Model
-----
Element m joins nodes i and j. With reference positions X and current positions x = X + u,
L = |X_j - X_i|, l = |x_j - x_i|, the log strain is ε = ln(l/L) and the axial force
N = k σ̂(ε) (k: axial rigidity E·A in force units; σ̂: a `~dvcpipe.network.laws.Law`). The
element pulls node j with -N e and node i with +N e, e = (x_j - x_i)/l; the internal force
vector f(u) collects N e on j and -N e on i (external loads are zero: the network is driven by
prescribed displacements), and equilibrium is f = 0 at every free degree of freedom. f is the
gradient of the stored energy Σ_m ∫_L^l N dl, and its Jacobian, the tangent, is assembled from
per-element d×d blocks

    K_e = (dN/dl) e eᵀ + (N/l) (I - e eᵀ),   dN/dl = k σ̂'(ε) / l,

(material + geometric stiffness) placed as [[K_e, -K_e], [-K_e, K_e]] on (i, j).
With ``geometric=False`` the kinematics are linearised instead (small strain and rotation):
ε = e₀·(u_j - u_i)/L with the reference direction e₀, N = k σ̂(ε), K_e = k σ̂'(ε)/L e₀e₀ᵀ.

Algorithm
---------
Load stepping: the prescribed displacements are applied as λ·ū with λ going 0 → 1 in
``load_steps`` equal steps to start with. A step whose Newton iteration fails (iteration
cap, or neither its best residual nor its smallest step has halved in 30 iterations) is
halved, at most ``max_step_cuts`` times in a row; the step doubles again after a step that
converged in at most 12 iterations. The whole solve stops, unconverged, once it has spent
``max_total_iterations`` Newton iterations (default ten times the per-step cap). Each step
begins with a tangent predictor (the free DOFs follow the prescribed increment through the
tangent at the last equilibrium), then Newton corrections; the predictor and every
correction are followed by a line search on the stored energy along the step: the
directional derivative g(α) = f(u + α du)·du is driven to |g(α)| ≤ 0.5 |g(0)| by safeguarded
regula falsi (Illinois), with halving of α while the trial state is outside the law's domain
(an inverted element, a worm-like chain past its contour length) and doubling (up to α = 64)
while the energy still falls steeply at the end of the step. The energy line search is what
makes the kink of the bilinear law at ε = 0 harmless: where Newton would cycle between the
two tangents of an element near zero strain, the step is shortened to the energy minimum
along the line instead of overshooting, and the law is solved exactly (no smoothing).

The tangent is positive definite at stable states but may be indefinite where compressed
elements' geometric stiffness N/l < 0 outweighs the rest. Then (a Cholesky-type backend
reports it, or the Newton direction is not a descent direction of the energy) that
iteration uses the tangent with the geometric term of compressed elements dropped,
(N⁺/l)(I - e eᵀ), which is positive semi-definite element by element, so the direction
descends and the line search converges; iterations at positive-definite states stay exact
Newton.

Convergence: ``‖f_free‖∞ ≤ tol · ‖f_prescribed‖∞ + atol`` — the largest out-of-balance force
component at a free DOF against the largest reaction component. ``atol`` defaults to the
round-off level of the force sums, ``16·ε_mach·k_max·(1 + max|ū|/L_min)`` (so that unloaded
and rigidly moved networks, whose reactions are round-off themselves, converge; in floppy
networks, whose reactions are ~1e-7 k, it can be the binding term). A solve that
does not converge is returned with ``converged=False`` and a `RuntimeWarning`, or raises
`RuntimeError` when ``strict=True``.

Cost: a rigid network (the C = 8 lattice) converges in a few tangent solves. Floppy
networks (C below rigidity percolation, 4 in 2D), whose mechanisms are held only by weak
elements, need many more: a straight Newton step stretches rotating strong elements to
second order, so mechanism motions converge only as the steps shrink. Started
(``initial``) from the equilibrium of the same network with stiffer weak elements, they
need a few again; the scenes use that continuation (`dvcpipe.network.scenes`). The
measured counts are in docs/network.md, section 5.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from numba import njit
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import connected_components

from dvcpipe.errors import InputError
from dvcpipe.network.laws import Law
from dvcpipe.network.linalg import (
    LinearSolverError,
    NotPositiveDefiniteError,
    SparseSolver,
    make_solver,
)

__all__ = ["NetworkSolution", "solve"]

_LINE_SEARCH_ETA = 0.5
_LINE_SEARCH_MAX = 12
_LINE_SEARCH_EXPAND = 6
_MIN_STRETCH = 1e-6
# A load step fails when neither its best residual nor its smallest Newton step (the
# mechanism motion still under way) has halved within this many iterations.
_STALL_WINDOW = 30


@dataclass(frozen=True)
class NetworkSolution:
    """Equilibrium state of a network under prescribed displacements.

    Attributes
    ----------
    u : ndarray, shape (N, d)
        Nodal displacements (current minus reference position), same units as ``nodes``.
    strain : ndarray, shape (M,)
        Element log strains ε = ln(l/L) (linearised strain if ``geometric=False``).
    force : ndarray, shape (M,)
        Element axial forces N = k σ̂(ε), positive in tension, units of ``stiffness``.
    converged : bool
        True if the full load was reached and the convergence test passed.
    iterations : int
        Newton iterations (tangent solves, predictors included) over all load steps,
        failed attempts included.
    residual : float
        Final ‖f_free‖∞ / ‖f_prescribed‖∞ (relative out-of-balance force; ``inf`` when the
        reactions vanish but the residual does not). A converged solve can exceed ``tol``
        here where the round-off term ``atol`` of the test was the larger one (floppy
        networks with reactions near round-off); ``info["atol"]`` says how large it was.
    info : dict
        ``load_steps`` (accepted), ``step_cuts``, ``load_factor`` (λ reached),
        ``linear_solver``, ``fallbacks`` (iterations that used the descent-safe tangent or
        SuperLU), ``residual_abs``, ``reference_force``, ``atol``, ``tol``, ``n_dof``,
        ``n_free``, ``history`` (absolute residual after each iteration), ``timings``
        (seconds: ``assembly``, ``linear``, ``total``), ``message``.
    reaction : ndarray, shape (N, d)
        Force the supports exert on the network at prescribed components (the internal force
        there); zero at free components.
    """

    u: NDArray[np.float64]
    strain: NDArray[np.float64]
    force: NDArray[np.float64]
    converged: bool
    iterations: int
    residual: float
    info: dict[str, Any] = field(default_factory=dict)
    reaction: NDArray[np.float64] | None = None


# --------------------------------------------------------------------------- input checks


def _as_nodes(nodes: ArrayLike) -> NDArray[np.float64]:
    X = np.asarray(nodes, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] not in (1, 2, 3) or X.shape[0] < 2:
        raise InputError(f"nodes must have shape (N, d) with N >= 2 and d in 1..3, got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise InputError("nodes contain non-finite coordinates")
    return X


def _as_elements(elements: ArrayLike, n_nodes: int) -> NDArray[np.int64]:
    E = np.asarray(elements)
    if E.ndim != 2 or E.shape[1] != 2 or E.shape[0] < 1:
        raise InputError(f"elements must have shape (M, 2) with M >= 1, got {E.shape}")
    if not np.issubdtype(E.dtype, np.integer):
        if not (np.issubdtype(E.dtype, np.floating) and np.all(E == np.round(E))):
            raise InputError(f"elements must hold integer node indices, got dtype {E.dtype}")
    E = E.astype(np.int64)
    bad = np.flatnonzero((E < 0).any(axis=1) | (E >= n_nodes).any(axis=1))
    if bad.size:
        m = int(bad[0])
        raise InputError(
            f"{bad.size} element(s) reference missing nodes (valid 0..{n_nodes - 1}); "
            f"first: element {m} = {E[m].tolist()}"
        )
    return E


def _as_stiffness(stiffness: ArrayLike, n_elements: int) -> NDArray[np.float64]:
    k = np.asarray(stiffness, dtype=np.float64)
    if k.ndim == 0:
        k = np.full(n_elements, float(k))
    if k.shape != (n_elements,):
        raise InputError(f"stiffness must be a scalar or shape ({n_elements},), got {k.shape}")
    if not np.all(np.isfinite(k)) or np.any(k <= 0.0):
        m = int(np.flatnonzero(~(np.isfinite(k) & (k > 0.0)))[0])
        raise InputError(f"stiffness must be positive and finite; element {m} has {k[m]!r}")
    return k


def _as_prescribed(prescribed: ArrayLike, shape: tuple[int, int]) -> NDArray[np.float64]:
    P = np.asarray(prescribed, dtype=np.float64)
    if P.shape != shape:
        raise InputError(f"prescribed must have shape {shape} (NaN = free), got {P.shape}")
    if np.any(np.isinf(P)):
        raise InputError("prescribed contains infinite displacements (use NaN for free)")
    if np.all(np.isnan(P)):
        raise InputError(
            "no prescribed displacement: the network would be free to move as a rigid body"
        )
    return P


def _check_law(law: Any) -> Law:
    if not (callable(getattr(law, "stress", None)) and callable(getattr(law, "tangent", None))):
        raise InputError(f"law must provide stress(eps) and tangent(eps), got {law!r}")
    return law


def _check_supported(E: NDArray[np.int64], fixed: NDArray[np.bool_], n_nodes: int) -> None:
    """Every connected part of the network needs at least one prescribed component."""
    graph = sp.coo_matrix(
        (np.ones(E.shape[0]), (E[:, 0], E[:, 1])), shape=(n_nodes, n_nodes)
    ).tocsr()
    n_parts, labels = connected_components(graph, directed=False)
    supported = np.zeros(n_parts, dtype=bool)
    supported[labels[fixed.any(axis=1)]] = True
    if not supported.all():
        loose = np.flatnonzero(~supported[labels])
        raise InputError(
            f"{loose.size} node(s) in {int((~supported).sum())} part(s) of the network have no "
            f"element path to a prescribed node (a rigid body or unconnected node); "
            f"first: node {int(loose[0])}"
        )


# --------------------------------------------------------------------------- the problem


class _Truss:
    """Geometry, free/prescribed bookkeeping and the fixed tangent sparsity pattern."""

    def __init__(
        self,
        X: NDArray[np.float64],
        E: NDArray[np.int64],
        k: NDArray[np.float64],
        law: Law,
        free: NDArray[np.bool_],
        geometric: bool,
    ) -> None:
        self.X, self.E, self.k, self.law, self.geometric = X, E, k, law, geometric
        n, d = X.shape
        self.n, self.d = n, d
        self.i, self.j = E[:, 0], E[:, 1]
        dX = X[self.j] - X[self.i]
        self.L = np.sqrt(np.einsum("md,md->m", dX, dX))
        zero = np.flatnonzero(self.L <= 1e-12 * max(float(np.abs(X).max()), 1.0))
        if zero.size:
            m = int(zero[0])
            raise InputError(
                f"{zero.size} element(s) have zero length; first: element {m} joins nodes "
                f"{int(self.i[m])} and {int(self.j[m])}"
            )
        self.e0 = dX / self.L[:, None]
        self.free = free.reshape(-1)
        self.free_dofs = np.flatnonzero(self.free)
        self.fixed_dofs = np.flatnonzero(~self.free)
        self._build_pattern()

    def _build_pattern(self) -> None:
        d = self.d
        n_free = self.free_dofs.size
        free_index = np.full(self.n * d, -1, dtype=np.int64)
        free_index[self.free_dofs] = np.arange(n_free)
        n = self.n
        loops = np.arange(n)
        adjacency = sp.csr_matrix(
            (
                np.ones(2 * self.i.size + n),
                (np.concatenate([self.i, self.j, loops]), np.concatenate([self.j, self.i, loops])),
            ),
            shape=(n, n),
        )
        adjacency.sort_indices()
        self._indptr, self._indices, self._position = _pattern_kernel(
            adjacency.indptr.astype(np.int64),
            adjacency.indices.astype(np.int64),
            d,
            free_index,
            n_free,
            self.i,
            self.j,
        )
        self._nnz = int(self._indptr[-1])
        self.n_free = n_free

    # ------------------------------------------------------------------ kinematics

    def state(self, u: NDArray[np.float64]) -> dict[str, NDArray[np.float64]] | None:
        """Element strains, forces and directions at displacement u (flat, N·d).

        Returns None if the state is outside the law's domain (non-finite force) or an
        element has collapsed.
        """
        U = u.reshape(self.n, self.d)
        du = U[self.j] - U[self.i]
        if self.geometric:
            dx = self.X[self.j] - self.X[self.i] + du
            length = np.sqrt(np.einsum("md,md->m", dx, dx))
            stretch = length / self.L
            if not np.all(stretch > _MIN_STRETCH):
                return None
            eps = np.log(stretch)
            e = dx / length[:, None]
        else:
            eps = np.einsum("md,md->m", self.e0, du) / self.L
            length = self.L
            e = self.e0
        with np.errstate(invalid="ignore", over="ignore"):
            N = self.k * self.law.stress(eps)
        if not np.all(np.isfinite(N)):
            return None
        return {"eps": eps, "N": N, "e": e, "l": length}

    def internal_force(self, st: dict[str, NDArray[np.float64]]) -> NDArray[np.float64]:
        """Global internal force vector (flat, N·d)."""
        return self._scatter(st["N"][:, None] * st["e"])

    def _scatter(self, fe: NDArray[np.float64]) -> NDArray[np.float64]:
        """Flat nodal vector with +fe on each element's node j and -fe on its node i."""
        out = np.zeros((self.n, self.d))
        for c in range(self.d):
            col = fe[:, c]
            out[:, c] = np.bincount(self.j, col, self.n) - np.bincount(self.i, col, self.n)
        return out.reshape(-1)

    def _coefficients(
        self, st: dict[str, NDArray[np.float64]], clip_geometric: bool
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(c1, c2) with K_e = c1 e eᵀ + c2 I: c1 = dN/dl - N/l, c2 = N/l (geometric term)."""
        with np.errstate(invalid="ignore", over="ignore"):
            a = self.k * self.law.tangent(st["eps"]) / st["l"]
        if not self.geometric:
            return a, np.zeros_like(a)
        b = st["N"] / st["l"]
        if clip_geometric:
            b = np.maximum(b, 0.0)
        return a - b, b

    def tangent(self, st: dict[str, NDArray[np.float64]], clip_geometric: bool) -> sp.csr_matrix:
        """Free-free block of the tangent, CSR on the precomputed pattern."""
        c1, c2 = self._coefficients(st, clip_geometric)
        data = _assemble_kernel(self._position, c1, c2, np.ascontiguousarray(st["e"]), self._nnz)
        return sp.csr_matrix(
            (data, self._indices, self._indptr), shape=(self.n_free, self.n_free)
        )

    def tangent_apply(
        self, st: dict[str, NDArray[np.float64]], v: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Full tangent times a full displacement vector v (flat), without assembling."""
        V = v.reshape(self.n, self.d)
        dv = V[self.j] - V[self.i]
        c1, c2 = self._coefficients(st, clip_geometric=False)
        e = st["e"]
        fe = (c1 * np.einsum("md,md->m", e, dv))[:, None] * e + c2[:, None] * dv
        return self._scatter(fe)


# --------------------------------------------------------------------------- kernels
# Each numba kernel below has a pure-numpy reference (`*_reference`) that the tests compare
# it with; the references are also the readable statement of what the kernels compute.


def _element_dofs(i: NDArray[np.int64], j: NDArray[np.int64], d: int) -> NDArray[np.int64]:
    """Global DOFs of each element, order (i_0..i_{d-1}, j_0..j_{d-1}), shape (M, 2d)."""
    return np.concatenate([i[:, None] * d + np.arange(d), j[:, None] * d + np.arange(d)], axis=1)


def pattern_reference(
    i: NDArray[np.int64],
    j: NDArray[np.int64],
    d: int,
    free_index: NDArray[np.int64],
    n_free: int,
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
    """CSR pattern of the free-free tangent and each element entry's slot in its data.

    Returns ``(indptr, indices, position)``; ``position`` has shape (M, 2d, 2d) and holds the
    index into the CSR data of element entry (α, β), or -1 where row or column is prescribed.
    Every diagonal entry of a free DOF is in the pattern (the node's own block).
    """
    local = free_index[_element_dofs(i, j, d)]
    rows = np.repeat(local[:, :, None], 2 * d, axis=2)
    cols = np.repeat(local[:, None, :], 2 * d, axis=1)
    keep = (rows >= 0) & (cols >= 0)
    key = rows[keep] * n_free + cols[keep]
    unique, inverse = np.unique(key, return_inverse=True)
    position = np.full(rows.shape, -1, dtype=np.int64)
    position[keep] = inverse
    counts = np.bincount(unique // n_free, minlength=n_free)
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return indptr, (unique % n_free).astype(np.int64), position


@njit(cache=True)
def _pattern_kernel(node_indptr, node_indices, d, free_index, n_free, i, j):
    # node_indptr/node_indices: node adjacency (with self loops), sorted column indices.
    n = node_indptr.size - 1
    free_per_node = np.zeros(n, dtype=np.int64)
    for p in range(n):
        for a in range(d):
            if free_index[p * d + a] >= 0:
                free_per_node[p] += 1
    indptr = np.zeros(n_free + 1, dtype=np.int64)
    for p in range(n):
        width = 0
        for t in range(node_indptr[p], node_indptr[p + 1]):
            width += free_per_node[node_indices[t]]
        for a in range(d):
            r = free_index[p * d + a]
            if r >= 0:
                indptr[r + 1] = width
    for r in range(n_free):
        indptr[r + 1] += indptr[r]
    indices = np.empty(indptr[n_free], dtype=np.int64)
    for p in range(n):
        for a in range(d):
            r = free_index[p * d + a]
            if r < 0:
                continue
            slot = indptr[r]
            for t in range(node_indptr[p], node_indptr[p + 1]):
                q = node_indices[t]
                for b in range(d):
                    c = free_index[q * d + b]
                    if c >= 0:
                        indices[slot] = c
                        slot += 1
    m_count = i.size
    position = np.full((m_count, 2 * d, 2 * d), -1, dtype=np.int64)
    dofs = np.empty(2 * d, dtype=np.int64)
    for m in range(m_count):
        for a in range(d):
            dofs[a] = free_index[i[m] * d + a]
            dofs[d + a] = free_index[j[m] * d + a]
        for al in range(2 * d):
            r = dofs[al]
            if r < 0:
                continue
            lo = indptr[r]
            hi = indptr[r + 1]
            for be in range(2 * d):
                c = dofs[be]
                if c < 0:
                    continue
                # binary search in the sorted row
                left = lo
                right = hi
                while left < right:
                    mid = (left + right) // 2
                    if indices[mid] < c:
                        left = mid + 1
                    else:
                        right = mid
                position[m, al, be] = left
    return indptr, indices, position


def assemble_reference(
    position: NDArray[np.int64],
    c1: NDArray[np.float64],
    c2: NDArray[np.float64],
    e: NDArray[np.float64],
    nnz: int,
) -> NDArray[np.float64]:
    """CSR data of Σ_m [[K_e, -K_e], [-K_e, K_e]] with K_e = c1 e eᵀ + c2 I, on `position`."""
    d = e.shape[1]
    Ke = c1[:, None, None] * e[:, :, None] * e[:, None, :] + c2[:, None, None] * np.eye(d)
    full = np.block([[Ke, -Ke], [-Ke, Ke]])
    keep = position >= 0
    return np.bincount(position[keep], full[keep], nnz)


@njit(cache=True)
def _assemble_kernel(position, c1, c2, e, nnz):
    m_count, d = e.shape
    data = np.zeros(nnz)
    ke = np.empty((d, d))
    for m in range(m_count):
        for p in range(d):
            for q in range(d):
                ke[p, q] = c1[m] * e[m, p] * e[m, q]
            ke[p, p] += c2[m]
        for al in range(2):
            for be in range(2):
                sign = 1.0 if al == be else -1.0
                for p in range(d):
                    for q in range(d):
                        slot = position[m, al * d + p, be * d + q]
                        if slot >= 0:
                            data[slot] += sign * ke[p, q]
    return data


# --------------------------------------------------------------------------- Newton


def _stalled(values: list[float]) -> bool:
    """True when the last `_STALL_WINDOW` values did not halve the best earlier one."""
    if len(values) <= _STALL_WINDOW:
        return False
    return min(values[-_STALL_WINDOW:]) > 0.5 * min(values[:-_STALL_WINDOW])


@dataclass
class _Counters:
    iterations: int = 0
    fallbacks: int = 0
    assembly: float = 0.0
    linear: float = 0.0
    history: list[float] = field(default_factory=list)


class _Newton:
    def __init__(
        self,
        truss: _Truss,
        solver: SparseSolver,
        tol: float,
        atol: float,
        max_iterations: int,
        budget: int,
    ) -> None:
        self.truss, self.solver = truss, solver
        self.tol, self.atol, self.max_iterations = tol, atol, max_iterations
        self.budget = budget
        self.count = _Counters()
        self._fallback_solver: SparseSolver | None = None
        self.failure = ""
        self.fatal = False

    def norms(self, f: NDArray[np.float64]) -> tuple[float, float]:
        t = self.truss
        res = float(np.abs(f[t.free_dofs]).max()) if t.free_dofs.size else 0.0
        ref = float(np.abs(f[t.fixed_dofs]).max())
        return res, ref

    def is_converged(self, f: NDArray[np.float64]) -> bool:
        res, ref = self.norms(f)
        return res <= self.tol * ref + self.atol

    def direction(
        self, st: dict[str, NDArray[np.float64]], rhs: NDArray[np.float64], descent: bool
    ) -> NDArray[np.float64]:
        """Solve K_ff du = rhs; with ``descent`` require du·rhs > 0 (the energy decreases)."""
        t = self.truss
        for clip in (False, True):
            t0 = time.perf_counter()
            K = t.tangent(st, clip_geometric=clip)
            t1 = time.perf_counter()
            self.count.assembly += t1 - t0
            try:
                du = self._linear(K, rhs)
            except NotPositiveDefiniteError:
                self.count.fallbacks += 1
                continue
            finally:
                self.count.linear += time.perf_counter() - t1
            if clip or not descent or not t.geometric or float(du @ rhs) > 0.0:
                return du
            self.count.fallbacks += 1
        # The clipped tangent is positive semi-definite; if a Cholesky backend still rejects
        # it (round-off on a nearly floppy network), LU solves it.
        K = t.tangent(st, clip_geometric=True)
        return self._linear(K, rhs, force_lu=True)

    def _linear(
        self, K: sp.csr_matrix, rhs: NDArray[np.float64], force_lu: bool = False
    ) -> NDArray[np.float64]:
        if force_lu and self.solver.requires_spd:
            if self._fallback_solver is None:
                self._fallback_solver = make_solver("superlu")
            return self._fallback_solver.solve(K, rhs)
        return self.solver.solve(K, rhs)

    def line_search(
        self,
        u: NDArray[np.float64],
        du_full: NDArray[np.float64],
        g0: float,
    ) -> tuple[NDArray[np.float64], dict[str, NDArray[np.float64]], NDArray[np.float64]] | None:
        """Energy line search along du_full from u; g0 = f(u)·du_full < 0."""
        t = self.truss

        def trial(alpha: float):
            v = u + alpha * du_full
            st = t.state(v)
            if st is None:
                return None
            f = t.internal_force(st)
            return v, st, f, float(f @ du_full)

        alpha = 1.0
        hit = trial(alpha)
        halvings = 0
        while hit is None:
            halvings += 1
            if halvings > 30:
                return None
            alpha *= 0.5
            hit = trial(alpha)
        v, st, f, g = hit
        if abs(g) <= _LINE_SEARCH_ETA * abs(g0) or self.is_converged(f):
            return v, st, f
        lo, g_lo = 0.0, g0
        if g < 0.0:
            # Still descending steeply at the full step (a modified tangent that is too stiff
            # along a soft or negative-curvature direction, e.g. a buckling mode): expand the
            # step until the energy turns up, so the iteration does not creep.
            if halvings:
                return v, st, f
            best = (v, st, f)
            for _ in range(_LINE_SEARCH_EXPAND):
                lo, g_lo = alpha, g
                hit = trial(2.0 * alpha)
                if hit is None:
                    return best
                alpha = 2.0 * alpha
                v, st, f, g = hit
                best = (v, st, f)
                if g >= 0.0 or abs(g) <= _LINE_SEARCH_ETA * abs(g0):
                    break
            if g <= 0.0:
                return best
        # Minimum of the energy is bracketed by (lo, g_lo < 0) and (alpha, g > 0): Illinois.
        hi, g_hi = alpha, g
        side = 0
        best = (v, st, f)
        for _ in range(_LINE_SEARCH_MAX):
            a = hi - g_hi * (hi - lo) / (g_hi - g_lo)
            hit = trial(a)
            if hit is None:
                return best
            v, st, f, g = hit
            best = (v, st, f)
            if abs(g) <= _LINE_SEARCH_ETA * abs(g0):
                break
            if g > 0.0:
                hi, g_hi = a, g
                if side == 1:
                    g_lo *= 0.5
                side = 1
            else:
                lo, g_lo = a, g
                if side == -1:
                    g_hi *= 0.5
                side = -1
        return best

    def _admissible(
        self, base: NDArray[np.float64], du_full: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], dict, NDArray[np.float64]] | None:
        """Base + α du_full with the largest α = 2^-k (k <= 10) inside the law's domain."""
        t = self.truss
        alpha = 1.0
        for _ in range(11):
            v = base + alpha * du_full
            st = t.state(v)
            if st is not None:
                return v, st, t.internal_force(st)
            alpha *= 0.5
        return None

    def step(
        self, u: NDArray[np.float64], dp: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], dict, NDArray[np.float64], bool]:
        """One load step: prescribed increment dp (full vector, zero at free DOFs)."""
        t = self.truss
        st = t.state(u)
        assert st is not None
        f = t.internal_force(st)
        # Predictor: free DOFs follow the prescribed increment through the current tangent.
        rhs = -(f + t.tangent_apply(st, dp))[t.free_dofs]
        self.count.iterations += 1
        try:
            duf = self.direction(st, rhs, descent=False)
        except LinearSolverError as exc:
            # The tangent at an equilibrium does not depend on the step size: cutting the
            # step cannot help, so this failure is final.
            self.failure, self.fatal = f"tangent at the last equilibrium: {exc}", True
            return u, st, f, False
        base = u + dp
        du_full = np.zeros_like(u)
        du_full[t.free_dofs] = duf
        st_base = t.state(base)
        found = None
        if st_base is not None:
            # The predictor is a Newton-like step from the state with only the prescribed
            # DOFs moved; the energy line search keeps it from overshooting where the
            # linear response is large (floppy mechanisms held by weak elements).
            f_base = t.internal_force(st_base)
            g0 = float(f_base @ du_full)
            if g0 < 0.0:
                found = self.line_search(base, du_full, g0)
        if found is None:
            found = self._admissible(base, du_full)
        if found is None:
            self.failure = "the load step collapses or overstretches an element"
            return u, st, f, False
        u, st, f = found
        self.count.history.append(self.norms(f)[0])
        progress = [self.norms(f)[0]]
        steps = [float(np.abs(duf).max())]
        for _ in range(self.max_iterations):
            if self.is_converged(f):
                return u, st, f, True
            if _stalled(progress) and _stalled(steps):
                self.failure = f"no progress in {_STALL_WINDOW} Newton iterations"
                return u, st, f, False
            if self.count.iterations >= self.budget:
                # Cutting the step again cannot give back what is spent: final.
                self.failure = f"the budget of {self.budget} Newton iterations is spent"
                self.fatal = True
                return u, st, f, False
            rhs = -f[t.free_dofs]
            self.count.iterations += 1
            try:
                duf = self.direction(st, rhs, descent=True)
            except LinearSolverError as exc:
                self.failure = str(exc)
                return u, st, f, False
            du_full = np.zeros_like(u)
            du_full[t.free_dofs] = duf
            g0 = -float(rhs @ duf)
            if not g0 < 0.0:
                self.failure = "no descent direction"
                return u, st, f, False
            found = self.line_search(u, du_full, g0)
            if found is None:
                self.failure = "line search found no admissible state"
                return u, st, f, False
            steps.append(float(np.abs(found[0] - u).max()))
            u, st, f = found
            self.count.history.append(self.norms(f)[0])
            progress.append(self.count.history[-1])
        if self.is_converged(f):
            return u, st, f, True
        self.failure = f"{self.max_iterations} Newton iterations"
        return u, st, f, False


# --------------------------------------------------------------------------- the load path


def _check_options(
    tol: float,
    atol: float | None,
    max_iterations: int,
    max_total_iterations: int | None,
    load_steps: int,
    max_step_cuts: int,
) -> int:
    """Validate the numeric options of `solve`; returns the total iteration budget."""
    if not (np.isfinite(tol) and tol > 0.0):
        raise InputError(f"tol must be a positive number, got {tol!r}")
    if atol is not None and not (np.isfinite(atol) and atol >= 0.0):
        raise InputError(f"atol must be a non-negative number, got {atol!r}")
    if max_total_iterations is None:
        max_total_iterations = 10 * int(max_iterations)
    if (int(max_iterations) < 1 or int(max_total_iterations) < 1 or int(load_steps) < 1
            or int(max_step_cuts) < 0):
        raise InputError("max_iterations, max_total_iterations and load_steps must be >= 1, "
                         "max_step_cuts >= 0")
    return max_total_iterations


def _as_initial(initial: ArrayLike | None, shape: tuple[int, int]) -> NDArray[np.float64] | None:
    if initial is None:
        return None
    U0 = np.asarray(initial, dtype=np.float64)
    if U0.shape != shape or not np.all(np.isfinite(U0)):
        raise InputError(f"initial must be a finite array of shape {shape}, "
                         f"got shape {U0.shape}")
    return U0


def _round_off_atol(truss: _Truss, ubar: NDArray[np.float64]) -> float:
    """The default ``atol``: the round-off level of the force sums (module docstring)."""
    # Element vectors are formed as (X_j - X_i) + (u_j - u_i), so round-off in a strain
    # is ~ε_mach (1 + |u|/L), whatever the size of the coordinates.
    scale = 1.0 + float(np.abs(ubar).max()) / float(truss.L.min())
    return 16.0 * np.finfo(np.float64).eps * float(truss.k.max()) * scale


@dataclass
class _LoadPath:
    """The state reached along the load path λ: 0 → 1, and how it was reached."""

    u: NDArray[np.float64]
    st: dict[str, NDArray[np.float64]]
    f: NDArray[np.float64]
    lam: float = 0.0
    converged: bool = False
    accepted: int = 0
    total_cuts: int = 0
    message: str = "converged"
    initial_used: str = "none"

    def accept(self, u: NDArray[np.float64], st: dict[str, NDArray[np.float64]],
               f: NDArray[np.float64], lam: float) -> None:
        """Take the equilibrium (u, st, f) of a converged step at load factor `lam`."""
        self.u, self.st, self.f, self.lam = u, st, f, lam
        self.accepted += 1


def _start(truss: _Truss, ubar: NDArray[np.float64]) -> _LoadPath:
    """The unloaded state; with no free DOF, the prescribed state itself (converged)."""
    u = np.zeros(truss.n * truss.d)
    st = truss.state(u)
    assert st is not None
    path = _LoadPath(u, st, truss.internal_force(st))
    if truss.n_free == 0:
        path.converged, path.lam = True, 1.0
        path.u = ubar.copy()
        st = truss.state(path.u)
        if st is None:
            raise InputError("the prescribed displacements collapse or overstretch an element")
        path.st, path.f = st, truss.internal_force(st)
    return path


def _start_from_initial(newton: _Newton, path: _LoadPath, u0: NDArray[np.float64]) -> None:
    """Newton at full load from `u0`; on failure the path stays at zero load."""
    path.initial_used = "rejected"
    if newton.truss.state(u0) is None:
        return
    u, st, f, ok = newton.step(u0, np.zeros_like(u0))
    if ok:
        path.accept(u, st, f, 1.0)
        path.converged, path.initial_used = True, "used"
    else:
        newton.failure, newton.fatal = "", False


def _step_load(newton: _Newton, path: _LoadPath, ubar: NDArray[np.float64], load_steps: int,
               max_step_cuts: int) -> None:
    """Adaptive load stepping to λ = 1: halve a failing step, regrow after an easy one."""
    dlam = 1.0 / load_steps
    cuts = 0
    while not path.converged:
        target = min(1.0, path.lam + dlam)
        before = newton.count.iterations
        u, st, f, ok = newton.step(path.u, (target - path.lam) * ubar)
        if ok:
            path.accept(u, st, f, target)
            cuts = 0
            if path.lam >= 1.0:
                path.converged = True
                break
            if newton.count.iterations - before <= 12:
                dlam = min(2.0 * dlam, 1.0 - path.lam)
            else:
                dlam = min(dlam, 1.0 - path.lam)
        else:
            cuts += 1
            path.total_cuts += 1
            if cuts > max_step_cuts or newton.fatal:
                path.u, path.st, path.f = u, st, f
                path.message = (
                    f"no convergence at load factor {path.lam:.4g} (step {dlam:.3g}, "
                    f"{cuts - 1} cuts): {newton.failure}"
                )
                break
            dlam *= 0.5


def _solution(newton: _Newton, path: _LoadPath, solver: SparseSolver, t_start: float
              ) -> NetworkSolution:
    """The result object of a finished load path, with its convergence report."""
    truss = newton.truss
    res, ref = newton.norms(path.f)
    relative = res / ref if ref > 0 else (0.0 if res == 0 else float("inf"))
    reaction = np.zeros(truss.n * truss.d)
    reaction[truss.fixed_dofs] = path.f[truss.fixed_dofs]
    U = path.u.reshape(truss.n, truss.d)
    info = {
        "message": path.message,
        "load_steps": path.accepted,
        "step_cuts": path.total_cuts,
        "load_factor": path.lam,
        "linear_solver": solver.name,
        "fallbacks": newton.count.fallbacks,
        "initial": path.initial_used,
        "residual_abs": res,
        "reference_force": ref,
        "atol": float(newton.atol),
        "tol": float(newton.tol),
        "n_dof": truss.n * truss.d,
        "n_free": truss.n_free,
        "history": list(newton.count.history),
        "timings": {
            "assembly": newton.count.assembly,
            "linear": newton.count.linear,
            "total": time.perf_counter() - t_start,
        },
    }
    return NetworkSolution(
        u=U.copy(),
        strain=path.st["eps"].copy(),
        force=path.st["N"].copy(),
        converged=path.converged,
        iterations=newton.count.iterations,
        residual=relative,
        info=info,
        reaction=reaction.reshape(truss.n, truss.d),
    )


def solve(
    nodes: ArrayLike,
    elements: ArrayLike,
    *,
    stiffness: ArrayLike,
    law: Law,
    prescribed: ArrayLike,
    tol: float = 1e-8,
    atol: float | None = None,
    max_iterations: int = 200,
    max_total_iterations: int | None = None,
    load_steps: int = 1,
    max_step_cuts: int = 8,
    geometric: bool = True,
    linear_solver: str = "auto",
    initial: ArrayLike | None = None,
    strict: bool = False,
) -> NetworkSolution:
    """Equilibrium of a truss network under prescribed nodal displacements.

    Parameters
    ----------
    nodes : array_like, shape (N, d)
        Reference node positions (any length unit), d = 1, 2 or 3.
    elements : array_like of int, shape (M, 2)
        Node indices (i, j) of each element.
    stiffness : float or array_like, shape (M,)
        Axial rigidity k = E·A of each element (force units), > 0. Weak elements are simply
        elements with a small k.
    law : Law
        Normalised stress-strain law (`Bilinear`, `WormLikeChain`, or any object with
        vectorised ``stress(eps)`` and ``tangent(eps)``).
    prescribed : array_like, shape (N, d)
        Prescribed displacement components; NaN marks a free component.
    tol : float, optional
        Relative convergence tolerance on the out-of-balance force (see module docstring).
    atol : float, optional
        Absolute force tolerance added to ``tol`` × reaction; default: the round-off level.
    max_iterations : int, optional
        Newton iterations allowed per load step before the step is cut. A step is also cut
        as soon as neither its smallest out-of-balance force nor its smallest Newton step
        has halved over 30 iterations.
    max_total_iterations : int, optional
        Newton iterations allowed over the whole solve, all load steps and cut attempts
        together; default ``10 * max_iterations``. Without it a step that keeps being
        halved and regrown could creep towards full load without end; a solve that spends
        it stops unconverged.
    load_steps : int, optional
        Initial number of equal load steps (adaptively cut and regrown).
    max_step_cuts : int, optional
        Consecutive halvings of a failing load step before giving up.
    geometric : bool, optional
        True: exact kinematics (large rotations, log strain). False: linearised kinematics.
    linear_solver : str, optional
        ``"auto"``, ``"pardiso"``, ``"cholmod"``, ``"superlu"`` or ``"amg"``
        (see `dvcpipe.network.linalg`).
    initial : array_like, shape (N, d), optional
        Starting displacements, e.g. the solution of a nearby problem (a continuation in a
        parameter). Its prescribed components are replaced by the prescribed values and
        Newton starts at the full load; if that fails, the solve starts again from zero with
        load stepping (``info["initial"]`` says which happened).
    strict : bool, optional
        Raise `RuntimeError` instead of warning when the solve does not converge.

    Returns
    -------
    NetworkSolution
        Displacements, element strains and forces, reactions, and convergence report.

    Raises
    ------
    InputError
        Malformed input: wrong shapes, elements referencing missing nodes, zero-length
        elements, non-positive stiffness, no prescribed component, a part of the network
        with no path to a prescribed node, bad options.
    RuntimeError
        With ``strict=True``, if the solve does not converge.

    Warns
    -----
    RuntimeWarning
        If the solve does not converge (``strict=False``).

    Examples
    --------
    One bar along x, node 0 fixed, node 1 pulled by 10 %: ε = ln 1.1, N = k ε.

    >>> from dvcpipe.network import Bilinear, solve
    >>> sol = solve([[0.0, 0.0], [1.0, 0.0]], [[0, 1]], stiffness=2.0, law=Bilinear(0.1),
    ...             prescribed=[[0.0, 0.0], [0.1, 0.0]])
    >>> bool(sol.converged), round(float(sol.force[0]), 6)
    (True, 0.19062)
    """
    t_start = time.perf_counter()
    X = _as_nodes(nodes)
    E = _as_elements(elements, X.shape[0])
    k = _as_stiffness(stiffness, E.shape[0])
    law = _check_law(law)
    P = _as_prescribed(prescribed, X.shape)
    max_total_iterations = _check_options(tol, atol, max_iterations, max_total_iterations,
                                          load_steps, max_step_cuts)
    fixed = ~np.isnan(P)
    _check_supported(E, fixed, X.shape[0])
    U0 = _as_initial(initial, X.shape)
    truss = _Truss(X, E, k, law, ~fixed, bool(geometric))
    solver = make_solver(linear_solver, truss.n_free, truss.d)

    ubar = np.where(fixed, P, 0.0).reshape(-1)
    if atol is None:
        atol = _round_off_atol(truss, ubar)
    newton = _Newton(truss, solver, float(tol), float(atol), int(max_iterations),
                     int(max_total_iterations))
    path = _start(truss, ubar)
    if U0 is not None and not path.converged:
        _start_from_initial(newton, path, np.where(fixed, P, U0).reshape(-1))
    _step_load(newton, path, ubar, int(load_steps), int(max_step_cuts))
    sol = _solution(newton, path, solver, t_start)
    if not sol.converged:
        text = (f"network solve did not converge ({sol.info['message']}; relative residual "
                f"{sol.residual:.2e})")
        if strict:
            raise RuntimeError(text)
        warnings.warn(text, RuntimeWarning, stacklevel=2)
    return sol
