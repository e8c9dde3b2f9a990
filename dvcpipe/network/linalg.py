"""Sparse symmetric linear solves for the network solver, with runtime backend selection.

The Newton tangent of a truss network is symmetric; it is positive definite at stable states
and may be indefinite where compressed elements contribute negative geometric stiffness.
Backends (installed ones only):

``"pardiso"``
    Intel MKL PARDISO through `pypardiso` (a base dependency on x86-64, where mkl has
    wheels), sparse Cholesky (matrix type 2)
    on the upper triangle; the symbolic analysis is done once per sparsity pattern.
``"cholmod"``
    CHOLMOD supernodal Cholesky through `scikit-sparse` (extra ``cholmod``); symbolic
    analysis once per pattern.
``"superlu"``
    scipy's SuperLU with a symmetric minimum-degree ordering and diagonal pivoting
    (``SymmetricMode``), retried with the default column ordering and partial pivoting if
    that meets a zero pivot. Always available: the fallback.
``"amg"``
    Conjugate gradients preconditioned by pyamg smoothed aggregation, relative residual
    ``1e-10``. Only for well-conditioned positive-definite systems (it is slow where weak
    elements make the matrix nearly singular); never chosen by ``"auto"``.

The Cholesky-type backends (pardiso, cholmod, amg) raise `NotPositiveDefiniteError` when
the matrix is not positive definite, so the caller can switch to a descent-safe tangent or to
SuperLU. ``"auto"`` picks the first installed of pardiso, cholmod, superlu — the order in
which ``benchmarks/network_solver.py`` ranks them on large 2D circles — and for 2D systems
under 30 000 unknowns, where PARDISO's setup dominates, the order cholmod, superlu,
pardiso. Three-dimensional networks fill in far more: there PARDISO comes
first at every size, and ``"auto"`` announces SuperLU with a one-line `SlowSolverWarning`
when it has to take it for a 3D model. The timings behind this order are in
docs/network.md, section 10.

Public surface: `available_solvers`, `resolve_solver`, `make_solver`, `SparseSolver`,
`LinearSolverError`, `NotPositiveDefiniteError`, `SlowSolverWarning`.
"""

from __future__ import annotations

import copy
import functools
import importlib
import warnings
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from dvcpipe.errors import InputError

__all__ = [
    "LinearSolverError",
    "NotPositiveDefiniteError",
    "SlowSolverWarning",
    "SparseSolver",
    "available_solvers",
    "make_solver",
    "resolve_solver",
]

_AUTO_ORDER = ("pardiso", "cholmod", "superlu")
_AUTO_ORDER_SMALL = ("cholmod", "superlu", "pardiso")
_SMALL = 30_000
_ALL = ("pardiso", "cholmod", "superlu", "amg")
_MODULE = {"pardiso": "pypardiso", "cholmod": "scikit-sparse", "superlu": "scipy", "amg": "pyamg"}
# The backends' packages are optional: each is imported where its backend is made (and by
# `_installed`, which probes them), so the module imports without any of them.
_IMPORT = {
    "pardiso": "pypardiso.pardiso_wrapper",
    "cholmod": "sksparse.cholmod",
    "superlu": "scipy.sparse.linalg",
    "amg": "pyamg",
}


class LinearSolverError(RuntimeError):
    """The linear system could not be solved (singular matrix or backend failure)."""


class NotPositiveDefiniteError(LinearSolverError):
    """A Cholesky-type backend found the matrix not positive definite."""


class SlowSolverWarning(UserWarning):
    """``"auto"`` fell back to SuperLU for a 3D network (no faster backend installed)."""


class SparseSolver(Protocol):
    """A backend bound to one sparsity pattern: ``solve(K, b)`` for a full symmetric CSR K."""

    name: str
    requires_spd: bool

    def solve(self, K: sp.csr_matrix, b: NDArray[np.float64]) -> NDArray[np.float64]:
        """Solve ``K x = b`` for x, shape (n,)."""


def _installed(name: str) -> bool:
    # Import rather than find_spec: a wheel whose shared library fails to load (MKL,
    # SuiteSparse) is not available either.
    try:
        importlib.import_module(_IMPORT[name])
    except (ImportError, OSError):
        return False
    return True


def available_solvers() -> tuple[str, ...]:
    """Names of the installed backends, in order of preference (``"amg"`` last).

    Returns
    -------
    tuple of str
        Subset of ``("pardiso", "cholmod", "superlu", "amg")``.
    """
    return tuple(name for name in _ALL if _installed(name))


def resolve_solver(name: str, size: int | None = None, dim: int = 2) -> str:
    """Map ``"auto"`` to the best installed backend and check an explicit name.

    Parameters
    ----------
    name : str
        ``"auto"`` or a backend name.
    size : int, optional
        Number of unknowns, for ``"auto"`` (None: large).
    dim : int, optional
        Spatial dimension of the network, for ``"auto"`` (3: the large-system order at
        every size).

    Raises
    ------
    InputError
        If the name is unknown or the backend's package is not installed.
    """
    if name == "auto":
        small = size is not None and size < _SMALL and dim < 3
        order = _AUTO_ORDER_SMALL if small else _AUTO_ORDER
        chosen = next(n for n in order if _installed(n))
        if chosen == "superlu" and dim >= 3:
            warnings.warn("linear solver: SuperLU, several times slower than PARDISO on 3D "
                          "networks; install pypardiso (x86-64) or scikit-sparse",
                          SlowSolverWarning, stacklevel=2)
        return chosen
    if name not in _ALL:
        raise InputError(f"linear_solver must be 'auto' or one of {_ALL}, got {name!r}")
    if not _installed(name):
        raise InputError(
            f"linear_solver {name!r} needs the package {_MODULE[name]!r}, which is not installed"
        )
    return name


class _SuperLU:
    name = "superlu"
    requires_spd = False

    def solve(self, K: sp.csr_matrix, b: NDArray[np.float64]) -> NDArray[np.float64]:
        A = sp.csc_matrix(K)
        try:
            # For a symmetric matrix a symmetric ordering with diagonal pivots fills in far
            # less than COLAMD with partial pivoting (docs/network.md, section 10).
            lu = spla.splu(
                A,
                permc_spec="MMD_AT_PLUS_A",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        except RuntimeError:
            try:
                lu = spla.splu(A)
            except RuntimeError as exc:
                raise LinearSolverError(f"SuperLU: {exc}") from exc
        x = lu.solve(b)
        if not np.all(np.isfinite(x)):
            raise LinearSolverError("SuperLU returned non-finite values (singular matrix)")
        return x


class _Cholmod:
    name = "cholmod"
    requires_spd = True

    def __init__(self) -> None:
        from sksparse import cholmod

        self._cholmod = cholmod
        self._factor = None

    def solve(self, K: sp.csr_matrix, b: NDArray[np.float64]) -> NDArray[np.float64]:
        A = sp.csc_matrix(K)
        try:
            if self._factor is None:
                self._factor = self._cholmod.analyze(A, mode="supernodal")
            self._factor.cholesky_inplace(A)
        except self._cholmod.CholmodNotPositiveDefiniteError as exc:
            raise NotPositiveDefiniteError(f"CHOLMOD: {exc}") from exc
        except self._cholmod.CholmodError as exc:
            raise LinearSolverError(f"CHOLMOD: {exc}") from exc
        x = self._factor(b)
        if not np.all(np.isfinite(x)):
            raise LinearSolverError("CHOLMOD returned non-finite values")
        return x


@functools.cache
def _pardiso_template() -> Any:
    # Constructing a PyPardisoSolver may search sys.prefix for libmkl_rt, which is slow
    # (docs/network.md, section 10); the package's module-level instance has done it once,
    # so new solvers copy its library handle.
    import pypardiso

    return pypardiso.ps


class _Pardiso:
    name = "pardiso"
    requires_spd = True

    def __init__(self) -> None:
        from pypardiso.pardiso_wrapper import PyPardisoError

        self._error = PyPardisoError
        solver = copy.copy(_pardiso_template())
        # Fresh internal state: handle, parameters, permutation.
        solver.pt = np.zeros_like(solver.pt)
        solver.iparm = np.zeros_like(solver.iparm)
        solver.perm = np.zeros(0, dtype=np.int32)
        solver.set_matrix_type(2)
        self._solver = solver
        self._analysed = False
        self._upper: tuple[NDArray[np.bool_], NDArray[np.int32], NDArray[np.int32]] | None = None

    def _triu(self, K: sp.csr_matrix) -> sp.csr_matrix:
        # PARDISO's symmetric types read the upper triangle; the pattern is fixed, so the
        # selection mask is computed once.
        if self._upper is None:
            rows = np.repeat(np.arange(K.shape[0]), np.diff(K.indptr))
            mask = K.indices >= rows
            counts = np.bincount(rows[mask], minlength=K.shape[0])
            indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
            self._upper = (mask, indptr, K.indices[mask].astype(np.int32))
        mask, indptr, indices = self._upper
        return sp.csr_matrix((K.data[mask], indices, indptr), shape=K.shape)

    def solve(self, K: sp.csr_matrix, b: NDArray[np.float64]) -> NDArray[np.float64]:
        A = self._triu(K)
        rhs = np.asfortranarray(b, dtype=np.float64)
        solver = self._solver
        try:
            # Phase 11 (ordering, symbolic factorisation) depends on the pattern only: once.
            if not self._analysed:
                solver.set_phase(11)
                solver._call_pardiso(A, rhs)
                # Phase 11 filled iparm with MKL's defaults (iparm[0] = 1 now). Iterative
                # refinement (iparm(8) = 2 steps) costs solve time and buys nothing for a
                # Cholesky factor of an SPD matrix (docs/network.md, section 10), and Newton
                # only needs a modest linear accuracy.
                solver.iparm[7] = 0
                self._analysed = True
            solver.set_phase(22)
            solver._call_pardiso(A, rhs)
            solver.set_phase(33)
            x = solver._call_pardiso(A, rhs)
        except self._error as exc:
            # MKL error -4: zero or negative pivot in the Cholesky factorisation.
            if "-4" in str(exc):
                raise NotPositiveDefiniteError(f"PARDISO: {exc}") from exc
            raise LinearSolverError(f"PARDISO: {exc}") from exc
        x = np.ascontiguousarray(x).reshape(b.shape)
        if not np.all(np.isfinite(x)):
            raise LinearSolverError("PARDISO returned non-finite values")
        return x

    def __del__(self) -> None:
        try:
            self._solver.free_memory(everything=True)
        except Exception:  # interpreter shutdown may have unloaded MKL already
            pass


class _AMG:
    name = "amg"
    requires_spd = True
    rtol = 1e-10
    max_iterations = 500

    def solve(self, K: sp.csr_matrix, b: NDArray[np.float64]) -> NDArray[np.float64]:
        import pyamg

        A = sp.csr_matrix(K)
        if np.any(A.diagonal() <= 0.0):
            raise NotPositiveDefiniteError("AMG-CG: non-positive diagonal entry")
        ml = pyamg.smoothed_aggregation_solver(A, symmetry="symmetric")
        iterations = 0

        def count(_: NDArray[np.float64]) -> None:
            nonlocal iterations
            iterations += 1

        # scipy's CG rather than pyamg's: the latter forces its own warnings on.
        x, _ = spla.cg(
            A,
            b,
            rtol=self.rtol,
            maxiter=self.max_iterations,
            M=ml.aspreconditioner(cycle="V"),
            callback=count,
        )
        bnorm = float(np.linalg.norm(b))
        if not np.all(np.isfinite(x)):
            raise NotPositiveDefiniteError("AMG-CG diverged (matrix not positive definite?)")
        rel = float(np.linalg.norm(b - A @ x)) / bnorm if bnorm > 0 else 0.0
        if rel > 1e3 * self.rtol:
            raise NotPositiveDefiniteError(
                f"AMG-CG stopped at relative residual {rel:.1e} after {iterations} iterations"
            )
        return x


def make_solver(name: str, size: int | None = None, dim: int = 2) -> SparseSolver:
    """A fresh backend instance (it caches the symbolic analysis of the first matrix's pattern).

    Parameters
    ----------
    name : str
        ``"auto"`` or a backend name (see module docstring).
    size : int, optional
        Number of unknowns, used by ``"auto"``.
    dim : int, optional
        Spatial dimension, used by ``"auto"``.

    Returns
    -------
    SparseSolver
        Object with ``name``, ``requires_spd`` and ``solve(K, b)``; use one instance per
        sparsity pattern.
    """
    resolved = resolve_solver(name, size, dim)
    if resolved == "pardiso":
        return _Pardiso()
    if resolved == "cholmod":
        return _Cholmod()
    if resolved == "amg":
        return _AMG()
    return _SuperLU()
