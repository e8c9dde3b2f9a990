"""Fibre-network simulator: truss networks, constitutive laws, the geometrically exact solver.

Public surface
--------------
solve(nodes, elements, *, stiffness, law, prescribed, ...) -> NetworkSolution
    Quasi-static equilibrium under prescribed displacements (`dvcpipe.network.solver`).
NetworkSolution
    ``u`` (N, d), ``strain`` (M,), ``force`` (M,), ``reaction`` (N, d), ``converged``,
    ``iterations``, ``residual``, ``info``.
Law, Bilinear(rho), WormLikeChain(rho, eps_c), make_law(name, rho, options)
    Normalised stress-strain laws σ̂(ε) with ``stress`` and ``tangent``, and a law from its
    name (`dvcpipe.network.laws`).
available_solvers()
    Installed sparse linear-solver backends (`dvcpipe.network.linalg`).
Network, square_lattice_2d, cubic_lattice_3d, jitter, dilute, select_nodes, remove_elements,
square_lattice_moduli
    Lattices (C = 8 in 2D, 14 in 3D), node jitter, dilution to a connectivity C with weak
    elements, sub-networks, Cauchy–Born moduli (`dvcpipe.network.lattice`).
ring_average, ring_edges, RingProfile, mean_profile, strain_summary
    Ring-averaged displacement, the geometric mean of several profiles, element-strain
    summaries (`dvcpipe.network.analysis`).
SCENES, get_scene, Scene, SceneResult
    Boundary-value scenes (``"circle"``, ...), the protocol a scene module follows and what
    a run returns (`dvcpipe.network.scenes`; stored by `dvcpipe.io.scenes`).
"""

from dvcpipe.network.analysis import (
    RingProfile,
    mean_profile,
    ring_average,
    ring_edges,
    strain_summary,
)
from dvcpipe.network.lattice import (
    Network,
    cubic_lattice_3d,
    dilute,
    jitter,
    remove_elements,
    select_nodes,
    square_lattice_2d,
    square_lattice_moduli,
)
from dvcpipe.network.laws import Bilinear, Law, WormLikeChain, make_law
from dvcpipe.network.linalg import available_solvers
from dvcpipe.network.scenes import SCENES, Scene, SceneResult, get_scene
from dvcpipe.network.solver import NetworkSolution, solve

__all__ = [
    "SCENES",
    "Network",
    "RingProfile",
    "Scene",
    "SceneResult",
    "cubic_lattice_3d",
    "dilute",
    "get_scene",
    "jitter",
    "mean_profile",
    "remove_elements",
    "ring_average",
    "ring_edges",
    "select_nodes",
    "square_lattice_2d",
    "square_lattice_moduli",
    "strain_summary",
    "Bilinear",
    "Law",
    "NetworkSolution",
    "WormLikeChain",
    "available_solvers",
    "make_law",
    "solve",
]
