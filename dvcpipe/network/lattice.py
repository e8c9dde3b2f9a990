"""Fibre-network geometries: regular lattices, node jitter, dilution with weak elements.

Public surface
--------------
Network
    Nodes (N, d), elements (M, 2), axial rigidities (M,), a strong-element mask and an
    ``info`` dict; ``connectivity`` is the mean number of strong elements per node.
square_lattice_2d(shape, spacing=1.0, *, k=1.0)
    Square array of nodes joined to their 8 neighbours (edges and both diagonals): C = 8.
cubic_lattice_3d(shape, spacing=1.0, *, k=1.0)
    Cubic array joined along the cube edges and the 4 body diagonals of every cube: C = 14.
jitter(network, fraction, *, seed)
    Random node displacement, a fraction of the spacing.
dilute(network, connectivity, *, weak=1e-6, seed)
    Replace random strong elements by weak ones (``weak`` × their rigidity) until the mean
    connectivity is `connectivity`.
select_nodes(network, keep)
    The sub-network on a node subset (elements with both ends kept).
remove_elements(network, drop)
    The network without the elements of mask `drop`.
square_lattice_moduli(k=1.0, spacing=1.0)
    Cauchy–Born elastic constants of the undiluted 2D lattice (cubic and isotropic average).
LATTICE_CONNECTIVITY
    Bulk connectivity of each undiluted lattice: ``{"square2d": 8, "cubic3d": 14}``.

Coordinates are columns ``(x, y)`` in 2D and ``(x, y, z)`` in 3D, in the length unit of
`spacing`. Lattice index ``(i, j[, l])`` maps to node ``i + nx * (j + ny * l)``.

Connectivity convention
-----------------------
C is the mean number of strong elements per node, ``2 M_strong / N``, counted on the
unbounded lattice: an undiluted lattice has C = 8 (2D) or 14 (3D), and diluting to C keeps
the fraction ``C / C_lattice`` of the lattice's elements strong (the nearest whole number of
elements, chosen at random). On a finite piece the nodes of the outer boundary miss
neighbours, so ``2 M_strong / N`` of the piece itself (`Network.connectivity`) is slightly
lower, by a relative amount of the order of (boundary nodes) / N; both numbers are recorded
in ``info``. Deleted elements stay in the network as *weak* elements (rigidity ``weak · k``)
so that the stiffness matrix of a diluted network below rigidity percolation stays
non-singular.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from dvcpipe.errors import InputError

__all__ = [
    "LATTICE_CONNECTIVITY",
    "Network",
    "cubic_lattice_3d",
    "dilute",
    "jitter",
    "remove_elements",
    "select_nodes",
    "square_lattice_2d",
    "square_lattice_moduli",
]

LATTICE_CONNECTIVITY = {"square2d": 8, "cubic3d": 14}

# Neighbour offsets, one per element direction a node "owns" (each element counted once).
_OFFSETS_2D = ((1, 0), (0, 1), (1, 1), (1, -1))
_OFFSETS_3D = ((1, 0, 0), (0, 1, 0), (0, 0, 1),
               (1, 1, 1), (1, 1, -1), (1, -1, 1), (1, -1, -1))


@dataclass(frozen=True)
class Network:
    """A pin-jointed network of straight rod elements.

    Attributes
    ----------
    nodes : ndarray, shape (N, d), float64
        Reference node positions, columns (x, y[, z]).
    elements : ndarray, shape (M, 2), int64
        Node indices of the two ends of each element.
    stiffness : ndarray, shape (M,), float64
        Axial rigidity k = E·A of each element (force units); weak elements carry
        ``weak · k``.
    strong : ndarray, shape (M,), bool
        False for the weak elements that replace deleted ones.
    info : dict
        Provenance: ``lattice``, ``spacing``, ``lattice_connectivity``, and, once applied,
        ``jitter``, ``jitter_seed``, ``connectivity_target``, ``weak``, ``dilution_seed``.
    """

    nodes: np.ndarray
    elements: np.ndarray
    stiffness: np.ndarray
    strong: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def n_nodes(self) -> int:
        """Number of nodes N."""
        return int(self.nodes.shape[0])

    @property
    def n_elements(self) -> int:
        """Number of elements M."""
        return int(self.elements.shape[0])

    @property
    def dim(self) -> int:
        """Spatial dimension d (2 or 3)."""
        return int(self.nodes.shape[1])

    @property
    def connectivity(self) -> float:
        """Mean number of strong elements per node of this piece, ``2 M_strong / N``."""
        return 2.0 * float(np.count_nonzero(self.strong)) / max(self.n_nodes, 1)

    def lengths(self) -> np.ndarray:
        """Reference element lengths, shape (M,)."""
        d = self.nodes[self.elements[:, 1]] - self.nodes[self.elements[:, 0]]
        return np.sqrt(np.einsum("ij,ij->i", d, d))

    def degree(self, strong_only: bool = True) -> np.ndarray:
        """Number of (strong) elements at each node, shape (N,)."""
        el = self.elements[self.strong] if strong_only else self.elements
        return np.bincount(el.ravel(), minlength=self.n_nodes)


def square_lattice_2d(shape: int | tuple[int, int], spacing: float = 1.0, *,
                      k: float = 1.0) -> Network:
    """Square array of nodes, each joined to its 8 neighbours (C = 8 in the bulk).

    Parameters
    ----------
    shape : int or (nx, ny)
        Nodes along x and y (an int gives a square). At least 2 each.
    spacing : float
        Node spacing h (length unit of the model).
    k : float
        Axial rigidity E·A of every element (the same for edges and diagonals, so the
        element's axial stiffness k/L is 1/√2 as large for a diagonal).

    Returns
    -------
    Network
        Node ``i + nx * j`` sits at ``(i h, j h)``.
    """
    return _grid_lattice(_shape(shape, 2), spacing, k, _OFFSETS_2D, "square2d")


def cubic_lattice_3d(shape: int | tuple[int, int, int], spacing: float = 1.0, *,
                     k: float = 1.0) -> Network:
    """Cubic array joined along the cube edges and the 4 body diagonals (C = 14 in the bulk).

    Parameters
    ----------
    shape : int or (nx, ny, nz)
        Nodes along x, y and z. At least 2 each.
    spacing : float
        Node spacing h.
    k : float
        Axial rigidity of every element.

    Returns
    -------
    Network
        Node ``i + nx * (j + ny * l)`` sits at ``(i h, j h, l h)``.
    """
    return _grid_lattice(_shape(shape, 3), spacing, k, _OFFSETS_3D, "cubic3d")


def jitter(network: Network, fraction: float, *, seed: int | np.random.Generator) -> Network:
    """Move every node by a random offset, a fraction of the lattice spacing.

    Each coordinate shifts by an independent uniform amount in
    ``[-fraction·h/2, +fraction·h/2]``, so two neighbours approach by at most ``fraction·h``
    along any axis and no element can reach zero length for ``fraction < 1``.

    Parameters
    ----------
    network : Network
        Must carry ``info["spacing"]`` (any lattice from this module does).
    fraction : float
        In [0, 1).
    seed : int or numpy Generator
        Random state; the same seed gives the same network.
    """
    if not 0.0 <= fraction < 1.0:
        raise InputError(f"jitter fraction must be in [0, 1), got {fraction}")
    h = _spacing(network)
    rng = np.random.default_rng(seed)
    offset = rng.uniform(-0.5, 0.5, size=network.nodes.shape) * (fraction * h)
    info = {**network.info, "jitter": float(fraction), "jitter_seed": _seed_repr(seed)}
    return replace(network, nodes=network.nodes + offset, info=info)


def dilute(network: Network, connectivity: float, *, weak: float = 1e-6,
           seed: int | np.random.Generator) -> Network:
    """Lower the mean connectivity to `connectivity` by weakening random elements.

    The number of strong elements kept is ``round(M · C / C_lattice)``, with M the number of
    elements of the network (strong and weak) and C_lattice its undiluted bulk connectivity
    (8 or 14); the module docstring explains the convention. The elements to weaken are drawn
    uniformly at random among the strong ones; each keeps its place and gets rigidity
    ``weak ×`` its current one.

    Parameters
    ----------
    network : Network
        A lattice from this module (``info["lattice_connectivity"]`` is needed), possibly cut
        to a domain or already diluted (then only further dilution is possible).
    connectivity : float
        Target C, with ``0 <= C <= C_lattice``.
    weak : float
        Relative rigidity of a weak element, in (0, 1).
    seed : int or numpy Generator
        Random state; the same seed gives the same network.

    Raises
    ------
    InputError
        C out of range (above the lattice's maximum, or above what an already diluted network
        still has), or `weak` not in (0, 1).
    """
    c_max = network.info.get("lattice_connectivity")
    if c_max is None:
        raise InputError("dilute needs a lattice network (info['lattice_connectivity'])")
    if not np.isfinite(connectivity) or connectivity < 0:
        raise InputError(f"connectivity must be >= 0, got {connectivity}")
    if connectivity > c_max:
        raise InputError(
            f"connectivity {connectivity} is above the lattice's maximum C = {c_max}"
        )
    if not 0.0 < weak < 1.0:
        raise InputError(f"weak-element stiffness ratio must be in (0, 1), got {weak}")
    m = network.n_elements
    n_keep = round(m * connectivity / c_max)
    strong_idx = np.flatnonzero(network.strong)
    if n_keep > strong_idx.size:
        have = c_max * strong_idx.size / max(m, 1)
        raise InputError(
            f"connectivity {connectivity} is above this network's current C = {have:.3g}; "
            "dilution can only remove elements"
        )
    rng = np.random.default_rng(seed)
    drop = rng.choice(strong_idx, size=strong_idx.size - n_keep, replace=False)
    strong = network.strong.copy()
    strong[drop] = False
    stiffness = network.stiffness.copy()
    stiffness[drop] *= weak
    info = {**network.info, "connectivity_target": float(connectivity), "weak": float(weak),
            "dilution_seed": _seed_repr(seed)}
    out = replace(network, stiffness=stiffness, strong=strong, info=info)
    out.info["connectivity_actual"] = out.connectivity
    return out


def select_nodes(network: Network, keep: np.ndarray) -> Network:
    """The sub-network on the nodes where `keep` is true.

    Elements with an end outside the selection are dropped; nodes are renumbered in their
    original order. ``info["node_index"]`` maps new node numbers to the old ones.

    Parameters
    ----------
    network : Network
    keep : ndarray, shape (N,), bool
    """
    keep = np.asarray(keep, dtype=bool)
    if keep.shape != (network.n_nodes,):
        raise InputError(f"keep mask must have shape ({network.n_nodes},), got {keep.shape}")
    new_index = np.full(network.n_nodes, -1, dtype=np.int64)
    old = np.flatnonzero(keep)
    new_index[old] = np.arange(old.size)
    el = new_index[network.elements]
    ok = np.all(el >= 0, axis=1)
    prior = network.info.get("node_index")
    node_index = old if prior is None else np.asarray(prior)[old]
    return Network(nodes=network.nodes[old], elements=el[ok],
                   stiffness=network.stiffness[ok], strong=network.strong[ok],
                   info={**network.info, "node_index": node_index})


def remove_elements(network: Network, drop: np.ndarray) -> Network:
    """The network without the elements where `drop` is true (nodes unchanged)."""
    drop = np.asarray(drop, dtype=bool)
    if drop.shape != (network.n_elements,):
        raise InputError(
            f"drop mask must have shape ({network.n_elements},), got {drop.shape}"
        )
    ok = ~drop
    return replace(network, elements=network.elements[ok], stiffness=network.stiffness[ok],
                   strong=network.strong[ok])


def _grid_lattice(shape: tuple[int, ...], spacing: float, k: float,
                  offsets: tuple[tuple[int, ...], ...], name: str) -> Network:
    if not (np.isfinite(spacing) and spacing > 0):
        raise InputError(f"lattice spacing must be > 0, got {spacing}")
    if not (np.isfinite(k) and k > 0):
        raise InputError(f"element rigidity k must be > 0, got {k}")
    dim = len(shape)
    # Index grids in (x, y[, z]) order; node number i + nx*(j + ny*l) is Fortran order.
    idx = np.indices(shape).reshape(dim, -1, order="F").T
    nodes = idx.astype(np.float64) * spacing
    number = np.arange(idx.shape[0], dtype=np.int64).reshape(shape, order="F")
    pairs = []
    for off in offsets:
        src = tuple(slice(max(0, -o), s - max(0, o)) for o, s in zip(off, shape, strict=True))
        dst = tuple(slice(max(0, o), s - max(0, -o)) for o, s in zip(off, shape, strict=True))
        pairs.append(np.stack([number[src].ravel(order="F"), number[dst].ravel(order="F")],
                              axis=1))
    elements = np.concatenate(pairs, axis=0)
    m = elements.shape[0]
    info = {"lattice": name, "spacing": float(spacing), "shape": list(shape),
            "lattice_connectivity": LATTICE_CONNECTIVITY[name]}
    return Network(nodes=nodes, elements=elements, stiffness=np.full(m, float(k)),
                   strong=np.ones(m, dtype=bool), info=info)


def _shape(shape: int | tuple[int, ...], dim: int) -> tuple[int, ...]:
    if isinstance(shape, int | np.integer):
        shape = (int(shape),) * dim
    shape = tuple(int(s) for s in shape)
    if len(shape) != dim or any(s < 2 for s in shape):
        raise InputError(f"lattice shape must be {dim} sizes >= 2, got {shape}")
    return shape


def _spacing(network: Network) -> float:
    h = network.info.get("spacing")
    if h is None:
        raise InputError("network has no lattice spacing (info['spacing'])")
    return float(h)


def _seed_repr(seed: int | np.random.Generator) -> int | str:
    return int(seed) if isinstance(seed, int | np.integer) else "generator"



def square_lattice_moduli(k: float = 1.0, spacing: float = 1.0) -> dict[str, float]:
    """Small-strain elastic constants of the undiluted 2D lattice (Cauchy–Born rule).

    Every element of rigidity k, reference length L and direction n stores
    ``k L (n·ε·n)² / 2`` under a uniform strain ε; summing over the elements a node owns
    (two edges of length h, two diagonals of length √2 h) and dividing by the area h² per
    node gives ``C_ijkl = Σ k L n_i n_j n_k n_l / h²``:

    - C11 = C22 = (k/h)(1 + 1/√2), C12 = C66 = (k/h)/√2 (Cauchy relation of central forces);
    - cubic anisotropy ``2 C66 / (C11 - C12) = √2``;
    - isotropic average (each element's ``n⊗n⊗n⊗n`` averaged over angle, which is
      ``(δδ + δδ + δδ)/8``): λ = μ = (1 + √2) k / (4 h), so ν₂D = 1/3.

    Moduli are 2D (force per length). Returns a dict with ``C11, C12, C66, lam, mu`` (the
    isotropic average) and ``anisotropy``.
    """
    s = 1.0 / np.sqrt(2.0)
    c11 = k / spacing * (1.0 + s)
    c12 = k / spacing * s
    c66 = c12
    lam = mu = (1.0 + np.sqrt(2.0)) * k / (4.0 * spacing)
    return {"C11": c11, "C12": c12, "C66": c66, "lam": lam, "mu": mu,
            "anisotropy": 2.0 * c66 / (c11 - c12)}
