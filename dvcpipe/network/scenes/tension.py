"""Scene: uniaxial tension of a square network and its effective Poisson ratio (SPEC section 3).

Public surface
--------------
NAME = "tension"
SUMMARY
    The Poisson ratios at the first and last applied strain, aggregated over seeds.
Params
    Shared network parameters plus the region size and the applied strains.
build(params, strain) -> TensionModel
simulate(params) -> SceneResult
    One solve per applied strain; apparent strains and the effective Poisson ratio.
figures() -> dict[str, FigureSpec]
    The scene's own figures (drawn by `dvcpipe.plots.scenes`).
poisson_small_strain(rho) -> float
    The perfect lattice's small-strain Poisson ratio (Cauchy–Born), for checks.

Geometry
--------
Lengths in units of the lattice spacing h = 1. The region is the square ``|x| <= H/2``,
``0 <= y <= H`` (H = ``size``). The bottom y = 0 is a symmetry boundary (uy = 0, the
network continued by its mirror image), the top y = H is displaced by ``strain · H``
vertically (ux free), the sides are free. A top that moves vertically with ux free is a
frictionless grip, which is a moving mirror plane: its row of nodes stays flat and its
in-plane elements are halved like those of the bottom (`_common`), so that the region is the
middle of a longer specimen rather than one ending in a stiffer top row. The problem is also
mirror-symmetric about x = 0, so only x >= 0 is modelled with a mirror plane there (half the
nodes); that plane also removes the rigid translation along x that the conditions leave
free.

Outputs
-------
For each applied strain ε (solved from the unloaded state): the apparent displacement
gradient from a least-squares fit ``u = G X + c`` over every node
(`_common.displacement_gradient`), the apparent strains ``strain_xx = G_xx``,
``strain_yy = G_yy`` (engineering) and the effective Poisson ratio
``poisson = -G_xx / G_yy``. In 2D, ν > 1 means a negative compressibility (the area shrinks
under tension).

Small-strain value of the perfect lattice
-----------------------------------------
Square lattice with both diagonals, every element of rigidity k, uniform strain, σ_xx = 0:
``σ_xx h = k_h ε_xx + (k/√2)(ε_xx + ε_yy) = 0`` (horizontal element rigidity k_h, the two
diagonals' axial strain (ε_xx + ε_yy)/2), so ``ν = (1/√2) / (k_h/k + 1/√2)``. Under tension
the horizontal elements are compressed: k_h = ρk for the bilinear law, ν = 1/(1 + √2 ρ) —
0.414 for ρ = 1, 0.876 for ρ = 0.1. The uniform state also balances every node of the free
sides (the missing elements' forces sum to σ_xx h = 0) and, with the halved rows, of the
mirror planes and grips, corners included, so a finite perfect lattice follows it exactly
(to the geometric nonlinearity, of the order of the applied strain).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.network.lattice import Network, dilute, square_lattice_2d
from dvcpipe.network.scenes import FigureSpec, SceneResult
from dvcpipe.network.scenes._common import (
    BaseParams,
    Plane,
    base_scalars,
    displacement_gradient,
    field_arrays,
    halve_in_plane,
    mirror_conditions,
    mirror_jitter,
    plain,
    seeds,
    solve_scene,
)

__all__ = ["NAME", "SUMMARY", "Params", "TensionModel", "build", "figures",
           "poisson_small_strain", "simulate"]

NAME = "tension"

# Aggregated over seeds by the ``simulate`` pipeline (summary.csv).
SUMMARY = ("poisson_small", "poisson_large")

PLANES = [Plane(0), Plane(1)]


@dataclass(frozen=True)
class Params(BaseParams):
    """Parameters of one tension run (shared fields: `BaseParams`).

    Attributes
    ----------
    size : int
        Side H of the square region in lattice spacings, even, >= 4.
    strains : tuple of float
        Applied engineering strains of the top (each > 0), solved independently.
    """

    size: int = 60
    strains: tuple[float, ...] = (0.001, 0.01, 0.02, 0.05, 0.1, 0.15, 0.2)

    def __post_init__(self) -> None:
        self.check_common(8.0)
        if self.size < 4 or self.size % 2:
            raise InputError(f"size must be even and >= 4 (spacings), got {self.size}")
        if not self.strains or any(not 0.0 < s < 1.0 for s in self.strains):
            raise InputError(f"strains must be a non-empty list of values in (0, 1), "
                             f"got {list(self.strains)}")


@dataclass(frozen=True)
class TensionModel:
    """The assembled half problem: network, prescribed components (NaN = free), top nodes."""

    network: Network
    prescribed: np.ndarray
    top: np.ndarray


def poisson_small_strain(rho: float) -> float:
    """Small-strain Poisson ratio 1/(1 + √2 ρ) of the perfect lattice (module doc)."""
    return 1.0 / (1.0 + math.sqrt(2.0) * rho)


def build(params: Params, strain: float) -> TensionModel:
    """Half square, mirror jitter, dilution, halving, and the conditions for `strain`."""
    n = params.size
    net = square_lattice_2d((n // 2 + 1, n + 1), 1.0)
    jitter_rng, dilution_rng = seeds(params.seed)
    top_plane = Plane(1, float(n))
    top = top_plane.on(net.nodes, 1.0)
    net = mirror_jitter(net, params.jitter, [*PLANES, top_plane], seed=jitter_rng)
    net = dilute(net, params.connectivity, weak=params.weak, seed=dilution_rng)
    net = halve_in_plane(net, [*PLANES, top_plane])
    net.info.update(seed=params.seed)
    prescribed = np.full(net.nodes.shape, np.nan)
    prescribed[top, 1] = strain * n
    prescribed = mirror_conditions(prescribed, net.nodes, PLANES, 1.0)
    return TensionModel(network=net, prescribed=prescribed, top=top)


def simulate(params: Params) -> SceneResult:
    """Run the tension test at every applied strain.

    Returns
    -------
    SceneResult
        ``arrays``: ``applied``, ``strain_xx``, ``strain_yy``, ``poisson`` (NaN where the
        solve did not converge), ``converged``, ``iterations``, ``solve_s`` (one entry per
        applied strain); with ``store_fields`` the fields of the largest strain.
        ``scalars``: ``converged`` (all), ``poisson_small`` and ``poisson_large`` (first
        and last applied strain), and size, timing and strain summary of the last solve.
    """
    rows = []
    for strain in params.strains:
        model = build(params, strain)
        net = model.network
        sol, solve_s = solve_scene(net, model.prescribed, params)
        g = displacement_gradient(net.nodes, sol.u)
        ok = bool(sol.converged)
        rows.append((strain, g[0, 0], g[1, 1], -g[0, 0] / g[1, 1] if ok else float("nan"),
                     ok, sol.iterations, solve_s))
    cols = list(zip(*rows, strict=True))
    arrays = {name: np.asarray(col) for name, col in zip(
        ("applied", "strain_xx", "strain_yy", "poisson", "converged", "iterations",
         "solve_s"), cols, strict=True)}
    scalars = base_scalars(net, model.prescribed, sol, float(np.sum(arrays["solve_s"])))
    scalars.update(converged=bool(np.all(arrays["converged"])),
                   iterations=int(np.sum(arrays["iterations"])),
                   poisson_small=float(arrays["poisson"][0]),
                   poisson_large=float(arrays["poisson"][-1]))
    if params.store_fields:
        arrays.update(field_arrays(net, sol))
    return SceneResult(scene=NAME, params=plain(params), scalars=scalars, arrays=arrays,
                       network=net, solution=sol)


def figures() -> dict[str, FigureSpec]:
    """The effective Poisson ratio ν against the applied strain."""
    return {"poisson": FigureSpec("curves", {"x": "applied", "y": "poisson",
                                        "xlabel": "applied strain ΔH / H",
                                        "ylabel": "effective Poisson ratio ν",
                                        "reference": 1.0})}
