"""Fibre-network simulator: truss networks, constitutive laws, the geometrically exact solver.

Public surface
--------------
solve(nodes, elements, *, stiffness, law, prescribed, ...) -> NetworkSolution
    Quasi-static equilibrium under prescribed displacements (`dvcpipe.network.solver`).
NetworkSolution
    ``u`` (N, d), ``strain`` (M,), ``force`` (M,), ``reaction`` (N, d), ``converged``,
    ``iterations``, ``residual``, ``info``.
Law, Bilinear(rho), WormLikeChain(rho, eps_c)
    Normalised stress-strain laws σ̂(ε) with ``stress`` and ``tangent`` (`dvcpipe.network.laws`).
available_solvers()
    Installed sparse linear-solver backends (`dvcpipe.network.linalg`).
"""

from dvcpipe.network.laws import Bilinear, Law, WormLikeChain
from dvcpipe.network.linalg import available_solvers
from dvcpipe.network.solver import NetworkSolution, solve

__all__ = [
    "Bilinear",
    "Law",
    "NetworkSolution",
    "WormLikeChain",
    "available_solvers",
    "solve",
]
