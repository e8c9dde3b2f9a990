"""Radial exponent of a contracting hole in a bimodular fibre continuum (affine, small strain).

Usage: ``python continuum.py`` prints the table of docs/reproduction.md ("The free-edge
number: what moves it").

u_r = -c r^-n gives eps_rr = n c r^(-n-1) > 0 and eps_tt = -c r^(-n-1) < 0: the strain ratio
is the same at every r, so a fibre at angle phi from the radial direction, strain
eps_rr cos^2 + eps_tt sin^2 ∝ n cos^2 phi - sin^2 phi, is stretched or compressed at every r,
the tangent moduli are constant, and r^-n solves the radial ODE
C_rrrr (r^2 u'' + r u') - C_tttt u = 0 exactly (C_rrtt cancels) when n^2 = C_tttt / C_rrrr.
"""
import numpy as np
from scipy.optimize import brentq

LAT_PHI = np.array([0.0, np.pi / 2, np.pi / 4, -np.pi / 4])   # the 8-neighbour lattice
LAT_W = np.array([1.0, 1.0, np.sqrt(2), np.sqrt(2)])          # energy weight E A L / h^2
THETAS = np.linspace(0.0, np.pi / 4, 46)                       # polar angle of the ring point


def moduli(n, rho, phis, weights):
    """C_rrrr, C_tttt, C_rrtt of fibres at angles `phis` from radial under the n-pattern."""
    eps = n * np.cos(phis) ** 2 - np.sin(phis) ** 2
    k = weights * np.where(eps > 0, 1.0, rho)
    c, s = np.cos(phis), np.sin(phis)
    return np.array([(k * c**4).sum(), (k * s**4).sum(), (k * c**2 * s**2).sum()])


def lattice_moduli(n, rho):
    """Lattice moduli averaged over the polar angle (the ring average)."""
    return np.mean([moduli(n, rho, LAT_PHI - th, LAT_W) for th in THETAS], axis=0)


def exponent(rho, mods):
    if rho == 1.0:
        return 1.0
    return brentq(lambda n: n * n - mods(n, rho)[1] / mods(n, rho)[0], 1e-6, 1.0 - 1e-12)


def free_edge_fit(n, c11, c12, b=50.0, fit=(2.0, 10.0), h=0.5):
    """u = A r^-n + B r^n with sigma_rr(b) = c11 u' + c12 u / r = 0; A r^-m fitted on ln u at
    the ring centres a + h/2, a + 3h/2, ... inside `fit` (a = 1)."""
    beta = (n * c11 - c12) / (n * c11 + c12) * b ** (-2 * n)   # B / A
    r = 1.0 + h * (np.arange(int((b - 1.0) / h)) + 0.5)
    r = r[(r >= fit[0]) & (r <= fit[1])]
    u = r ** -n + beta * r**n
    return -np.polyfit(np.log(r), np.log(u), 1)[0]


def radial_hoop(n, rho):
    """Radial and hoop fibres only: n = sqrt(rho) exactly."""
    return moduli(n, rho, np.array([0.0, np.pi / 2]), np.ones(2))


ISO_PHI = np.linspace(-np.pi / 2, np.pi / 2, 20000, endpoint=False)


def isotropic(n, rho):
    """Fibres in every direction with equal weight."""
    return moduli(n, rho, ISO_PHI, np.ones_like(ISO_PHI))


if __name__ == "__main__":
    print("| ρ | √ρ | radial + hoop fibres | isotropic fibres | lattice (ring-averaged) | "
          "lattice, free edge b = 50a, fit 2a–10a | lattice, free edge, fit 1a–50a |")
    print("|---|---|---|---|---|---|---|")
    for rho in (0.01, 0.03, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0):
        n_lat = exponent(rho, lattice_moduli)
        c11, _, c12 = lattice_moduli(n_lat, rho)
        row = [rho, np.sqrt(rho), exponent(rho, radial_hoop), exponent(rho, isotropic), n_lat,
               free_edge_fit(n_lat, c11, c12), free_edge_fit(n_lat, c11, c12, fit=(1.0, 50.0))]
        print("| " + " | ".join(f"{x:.3f}" if i else f"{x:g}" for i, x in enumerate(row)) + " |")
