"""Scene: shear of a thin network strip and the normal strain it induces (SPEC section 3).

Public surface
--------------
NAME = "shear"
Params
    Shared network parameters plus the strip height, aspect and the applied shears.
build(params, shear) -> ShearModel
simulate(params) -> SceneResult
    One solve per applied shear; apparent shear and normal strain in the strip's centre.
figures() -> dict[str, FigureSpec]
    The scene's own figures (drawn by `dvcpipe.plots.scenes`).
normal_strain_small(rho) -> float
    The perfect lattice's small-strain normal strain per unit shear (Cauchy–Born).

Geometry
--------
Lengths in units of the spacing h = 1. The strip is ``0 <= x <= W``, ``0 <= y <= H`` with
H = ``height`` and W = ``aspect`` · H (aspect 10: the study's 1/10 strip). The bottom is
fixed, the top is displaced horizontally by ``shear · H`` with its vertical displacement
free, the sides are free. Simple shear has no mirror symmetry, and the strip is small, so
the whole strip is modelled.

Outputs
-------
For each applied shear γ (solved from the unloaded state), over the nodes of the central
half ``|x - W/2| <= W/4`` (clear of the free ends, where the shear stress must vanish and
the state is not simple shear): the apparent gradient ``u = G X + c``
(`_common.displacement_gradient`), ``shear_strain = G_xy`` and ``normal_strain = G_yy``
(engineering, negative: the strip contracts); ``top_normal``, the mean vertical displacement
of the central top nodes over H; and ``shear_stress``, the horizontal reaction of the top
over W (force per length, units of k/h).

Small-strain value of the perfect lattice
-----------------------------------------
In the central part ε_xx = 0 (top and bottom rows move rigidly along x), ε_xy = γ/2 and
σ_yy = 0. The diagonals' axial strains are ``ε± = ε_yy/2 ± γ/2``: under shear one diagonal
family is stretched, the other compressed (rigidity ρk); with the verticals compressed too,
``σ_yy h = ρ ε_yy + (ε+ + ρ ε-)/√2 = 0`` gives
``ε_yy = -(1 - ρ) γ / (1 + ρ + 2√2 ρ)``: zero for ρ = 1 (the normal strain is then of
second order in γ), -0.651 γ for ρ = 0.1. The uniform state balances the top and bottom
rows' nodes; the free ends disturb it over a length of the order of H.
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
    mirror_jitter,
    plain,
    seeds,
    solve_scene,
)

__all__ = ["NAME", "Params", "ShearModel", "build", "figures", "normal_strain_small", "simulate"]

NAME = "shear"


@dataclass(frozen=True)
class Params(BaseParams):
    """Parameters of one shear run (shared fields: `BaseParams`).

    Attributes
    ----------
    height : int
        Strip height H in lattice spacings, >= 2.
    aspect : int
        Strip width over height, >= 2 (the study: 10).
    shears : tuple of float
        Applied shears γ (top displacement over H), each > 0, solved independently.
    """

    height: int = 12
    aspect: int = 10
    shears: tuple[float, ...] = (0.001, 0.01, 0.02, 0.05, 0.1, 0.15, 0.2)

    def __post_init__(self) -> None:
        self.check_common(8.0)
        if self.height < 2 or self.aspect < 2:
            raise InputError(f"height and aspect must be >= 2, got {self.height}, "
                             f"{self.aspect}")
        if not self.shears or any(not 0.0 < s < 1.0 for s in self.shears):
            raise InputError(f"shears must be a non-empty list of values in (0, 1), "
                             f"got {list(self.shears)}")


@dataclass(frozen=True)
class ShearModel:
    """The assembled strip.

    The network, its prescribed components (NaN = free), and the top and central node masks.
    """

    network: Network
    prescribed: np.ndarray
    top: np.ndarray
    centre: np.ndarray


def normal_strain_small(rho: float) -> float:
    """Small-strain ``ε_yy / γ = -(1 - ρ)/(1 + ρ + 2√2 ρ)`` of the perfect lattice."""
    return -(1.0 - rho) / (1.0 + rho + 2.0 * math.sqrt(2.0) * rho)


def build(params: Params, shear: float) -> ShearModel:
    """Strip, jitter (top and bottom rows kept flat), dilution and the conditions."""
    H, W = params.height, params.height * params.aspect
    net = square_lattice_2d((W + 1, H + 1), 1.0)
    jitter_rng, dilution_rng = seeds(params.seed)
    bottom_plane, top_plane = Plane(1, 0.0), Plane(1, float(H))
    bottom, top = bottom_plane.on(net.nodes, 1.0), top_plane.on(net.nodes, 1.0)
    net = mirror_jitter(net, params.jitter, [bottom_plane, top_plane], seed=jitter_rng)
    net = dilute(net, params.connectivity, weak=params.weak, seed=dilution_rng)
    net.info.update(seed=params.seed)
    prescribed = np.full(net.nodes.shape, np.nan)
    prescribed[bottom] = 0.0
    prescribed[top, 0] = shear * H
    centre = np.abs(net.nodes[:, 0] - W / 2) <= W / 4
    return ShearModel(network=net, prescribed=prescribed, top=top, centre=centre)


def simulate(params: Params) -> SceneResult:
    """Run the shear test at every applied shear.

    Returns
    -------
    SceneResult
        ``arrays``: ``applied``, ``shear_strain``, ``normal_strain``, ``top_normal``,
        ``shear_stress`` (NaN where the solve did not converge), ``converged``,
        ``iterations``, ``solve_s``; with ``store_fields`` the fields of the largest shear.
        ``scalars``: ``converged`` (all), ``normal_ratio_small`` and ``normal_ratio_large``
        (normal strain over applied shear at the first and last shear), size, timing and
        the strain summary of the last solve.
    """
    H, W = params.height, params.height * params.aspect
    rows = []
    for shear in params.shears:
        model = build(params, shear)
        net = model.network
        sol, solve_s = solve_scene(net, model.prescribed, params)
        ok = bool(sol.converged)
        c = model.centre
        g = displacement_gradient(net.nodes[c], sol.u[c])
        nan = float("nan")
        rows.append((shear, g[0, 1] if ok else nan, g[1, 1] if ok else nan,
                     float(np.mean(sol.u[model.top & c, 1])) / H if ok else nan,
                     float(np.sum(sol.reaction[model.top, 0])) / W if ok else nan,
                     ok, sol.iterations, solve_s))
    cols = list(zip(*rows, strict=True))
    arrays = {name: np.asarray(col) for name, col in zip(
        ("applied", "shear_strain", "normal_strain", "top_normal", "shear_stress",
         "converged", "iterations", "solve_s"), cols, strict=True)}
    scalars = base_scalars(net, model.prescribed, sol, float(np.sum(arrays["solve_s"])))
    ratio = arrays["normal_strain"] / arrays["applied"]
    scalars.update(converged=bool(np.all(arrays["converged"])),
                   iterations=int(np.sum(arrays["iterations"])),
                   normal_ratio_small=float(ratio[0]), normal_ratio_large=float(ratio[-1]))
    if params.store_fields:
        arrays.update(field_arrays(net, sol))
    return SceneResult(scene=NAME, params=plain(params), scalars=scalars, arrays=arrays,
                       network=net, solution=sol)


def figures() -> dict[str, FigureSpec]:
    """The normal strain against the applied shear."""
    return {"normal_strain": FigureSpec("curves", {"x": "applied", "y": "normal_strain",
                                              "xlabel": "applied shear γ",
                                              "ylabel": "normal strain ε$_{yy}$",
                                              "reference": 0.0})}
