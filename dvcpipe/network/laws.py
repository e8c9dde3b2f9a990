"""Normalised axial stress-strain laws for network elements.

A law maps the element strain ε = ln(l/L) to the normalised axial stress σ̂(ε) = σ/E, so that
the element's axial force is N = k·σ̂(ε) with k = E·A its axial rigidity. Laws are small
immutable objects with two vectorised methods, ``stress(eps)`` and ``tangent(eps)``
(= dσ̂/dε); any object with those two methods (see `Law`) can be handed to
`dvcpipe.network.solve`.

Public surface: `Law` (the protocol), `Bilinear` (with an optional buckling strain),
`WormLikeChain`, `LAWS` (name → class) and `make_law(name, rho, options)` (a law from a
scene's ``law`` name).

Both laws normalise the tensile tangent at zero strain to 1, and use ρ ∈ (0, 1] as the ratio of
the compressive to the tensile stiffness: ρ = 1 is a fibre that does not buckle, ρ = 0.1 the
"microbuckling" fibre of the published model. At ε = 0 exactly, `tangent` takes the tensile
branch (1), so the reference state of an unstressed network is linear-elastic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from dvcpipe.errors import InputError

__all__ = ["LAWS", "Bilinear", "Law", "WormLikeChain", "make_law"]


@runtime_checkable
class Law(Protocol):
    """What the solver needs from a constitutive law.

    ``stress(eps)`` returns σ̂(ε) and ``tangent(eps)`` returns dσ̂/dε, both elementwise over
    a float64 array of log strains, both dimensionless (stress normalised by the tensile
    modulus E). ``tangent`` must be positive wherever ``stress`` is finite. A strain outside
    the law's domain returns ``inf`` or ``nan``; the solver then shortens its step.
    """

    def stress(self, eps: ArrayLike) -> NDArray[np.float64]:
        """Normalised stress σ̂(ε) of log strains `eps` (elementwise, float64)."""

    def tangent(self, eps: ArrayLike) -> NDArray[np.float64]:
        """Tangent dσ̂/dε at log strains `eps` (elementwise, float64)."""


def _check_rho(rho: float) -> float:
    try:
        value = float(rho)
    except (TypeError, ValueError):
        raise InputError(f"rho must be a number in (0, 1], got {rho!r}") from None
    if not (0.0 < value <= 1.0):
        raise InputError(f"rho must lie in (0, 1] (compression/tension stiffness), got {rho!r}")
    return value


@dataclass(frozen=True)
class Bilinear:
    """Linear in tension, ρ times softer in compression beyond a buckling strain.

    With ε_b ≥ 0 the buckling strain (a compressive strain magnitude),

        σ̂(ε) = ε                      for ε ≥ −ε_b,
        σ̂(ε) = ρ ε − (1 − ρ) ε_b      for ε < −ε_b,

    continuous at ε = −ε_b; dσ̂/dε = 1 for ε ≥ −ε_b and ρ below. The default ε_b = 0 is the
    published law, σ̂ = ε in tension and ρ ε in compression (the same numbers bit for bit).

    Parameters
    ----------
    rho : float
        Compressive/tensile stiffness ratio, 0 < ρ ≤ 1. ρ = 1 is linear elasticity (in the log
        strain); ρ < 1 models fibre microbuckling.
    eps_b : float, optional
        Buckling strain ε_b ≥ 0: a fibre stays linear (slope 1) down to ε = −ε_b and softens
        to ρ only beyond it. 0 (default) buckles at zero strain.

    Raises
    ------
    InputError
        If ρ is outside (0, 1] or ε_b is not a non-negative finite number.

    Examples
    --------
    >>> law = Bilinear(0.5)
    >>> law.stress([-0.2, 0.0, 0.3]).tolist()
    [-0.1, 0.0, 0.3]
    """

    rho: float
    eps_b: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "rho", _check_rho(self.rho))
        try:
            eps_b = float(self.eps_b)
        except (TypeError, ValueError):
            raise InputError(f"eps_b must be a non-negative number, got {self.eps_b!r}") from None
        if not (np.isfinite(eps_b) and eps_b >= 0.0):
            raise InputError(f"eps_b must be a non-negative finite strain, got {self.eps_b!r}")
        object.__setattr__(self, "eps_b", eps_b)

    def stress(self, eps: ArrayLike) -> NDArray[np.float64]:
        """Normalised stress σ̂(ε) of log strains `eps` (elementwise, float64)."""
        e = np.asarray(eps, dtype=np.float64)
        # With ε_b = 0 the offset is exactly 0.0, so the default is ρ ε to the last bit.
        return np.where(e >= -self.eps_b, e, self.rho * e - (1.0 - self.rho) * self.eps_b)

    def tangent(self, eps: ArrayLike) -> NDArray[np.float64]:
        """Tangent dσ̂/dε at log strains `eps` (elementwise, float64)."""
        e = np.asarray(eps, dtype=np.float64)
        return np.where(e >= -self.eps_b, 1.0, self.rho)


@dataclass(frozen=True)
class WormLikeChain:
    """Strain-stiffening in tension (Marko–Siggia form), ρ-linear in compression.

    For tension, with x = ε/ε_c,

        σ̂(ε) = (2 ε_c / 3) · [ 1/(4 (1 - x)²) - 1/4 + x ],        0 ≤ ε < ε_c,

    the Marko–Siggia interpolation of the worm-like chain scaled so that the tangent at zero is
    exactly 1: dσ̂/dε = (2/3) · [ 1/(2 (1 - x)³) + 1 ], which is 1 at ε = 0 and diverges as
    ε → ε_c (the chain's contour length is reached). For compression σ̂(ε) = ρ ε.
    Strains ε ≥ ε_c are outside the domain: `stress` and `tangent` return ``inf`` there.

    Parameters
    ----------
    rho : float
        Compressive/tensile stiffness ratio, 0 < ρ ≤ 1 (ρ = 1: slope continuous at zero).
    eps_c : float, optional
        Stiffening parameter: the log strain at which the force diverges, > 0. The tangent has
        doubled at ε ≈ 0.37 ε_c and is ten times its small-strain value at ε ≈ 0.67 ε_c.

    Raises
    ------
    InputError
        If ρ is outside (0, 1] or ε_c is not a positive finite number.

    Examples
    --------
    >>> law = WormLikeChain(1.0, eps_c=0.5)
    >>> float(law.tangent(0.0))
    1.0
    """

    rho: float
    eps_c: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "rho", _check_rho(self.rho))
        try:
            eps_c = float(self.eps_c)
        except (TypeError, ValueError):
            raise InputError(f"eps_c must be a positive number, got {self.eps_c!r}") from None
        if not (np.isfinite(eps_c) and eps_c > 0.0):
            raise InputError(f"eps_c must be a positive finite strain, got {self.eps_c!r}")
        object.__setattr__(self, "eps_c", eps_c)

    def stress(self, eps: ArrayLike) -> NDArray[np.float64]:
        """Normalised stress σ̂(ε) of log strains `eps` (elementwise, float64)."""
        e = np.asarray(eps, dtype=np.float64)
        x = np.clip(e / self.eps_c, 0.0, None)
        inside = x < 1.0
        q = np.where(inside, 1.0 - x, 1.0)
        tension = (2.0 * self.eps_c / 3.0) * (0.25 / q**2 - 0.25 + x)
        tension = np.where(inside, tension, np.inf)
        return np.where(e >= 0.0, tension, self.rho * e)

    def tangent(self, eps: ArrayLike) -> NDArray[np.float64]:
        """Tangent dσ̂/dε at log strains `eps` (elementwise, float64)."""
        e = np.asarray(eps, dtype=np.float64)
        x = np.clip(e / self.eps_c, 0.0, None)
        inside = x < 1.0
        q = np.where(inside, 1.0 - x, 1.0)
        tension = (2.0 / 3.0) * (0.5 / q**3 + 1.0)
        tension = np.where(inside, tension, np.inf)
        return np.where(e >= 0.0, tension, self.rho)


LAWS: dict[str, type] = {"bilinear": Bilinear, "wlc": WormLikeChain}


def make_law(name: str, rho: float, options: dict[str, float] | None = None) -> Law:
    """The law called `name` (a key of `LAWS`) with ratio `rho` and extra keyword `options`.

    Raises
    ------
    InputError
        An unknown name or an option the law does not take.
    """
    if name not in LAWS:
        raise InputError(f"unknown law {name!r}; use {' or '.join(map(repr, LAWS))}")
    try:
        return LAWS[name](rho, **dict(options or {}))
    except TypeError as exc:
        raise InputError(f"law {name!r}: {exc}") from None
