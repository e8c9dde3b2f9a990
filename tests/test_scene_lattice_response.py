"""Tension and shear of a perfect lattice against the small-strain values derived for it.

The square lattice with both diagonals under a uniform strain (Cauchy–Born): the derivations
are in the docstrings of `dvcpipe.network.scenes.tension` and `...shear`. At an applied strain
of 1e-4 the geometric nonlinearity changes the apparent strains by a relative amount of the
order of 1e-4, so 1e-3 is a safe tolerance where the uniform state is exact (tension); in
the shear strip the free ends disturb it, which decays over a length of order H away from
them (2 % allowed in the central half of a strip of aspect 10).
"""

import math

import numpy as np
import pytest

from dvcpipe.network.lattice import square_lattice_moduli
from dvcpipe.network.scenes import shear, tension


def test_poisson_formula_matches_lattice_moduli():
    # ρ = 1: ν = C12 / C11 under uniaxial stress, from the lattice module's own moduli.
    m = square_lattice_moduli()
    assert tension.poisson_small_strain(1.0) == pytest.approx(m["C12"] / m["C11"], rel=1e-12)


@pytest.mark.parametrize("rho", [1.0, 0.1])
def test_perfect_lattice_poisson_ratio(rho):
    res = tension.simulate(tension.Params(rho=rho, jitter=0.0, size=8, strains=(1e-4,)))
    assert res.scalars["converged"]
    expected = 1.0 / (1.0 + math.sqrt(2.0) * rho)
    assert res.arrays["poisson"][0] == pytest.approx(expected, rel=1e-3)
    assert res.arrays["strain_yy"][0] == pytest.approx(1e-4, rel=1e-3)


@pytest.mark.parametrize("rho", [1.0, 0.1])
def test_perfect_lattice_shear(rho):
    gamma = 1e-4
    res = shear.simulate(shear.Params(rho=rho, jitter=0.0, height=6, shears=(gamma,)))
    assert res.scalars["converged"]
    assert res.arrays["shear_strain"][0] == pytest.approx(gamma, rel=1e-3)
    ratio = res.arrays["normal_strain"][0] / gamma
    expected = -(1.0 - rho) / (1.0 + rho + 2.0 * math.sqrt(2.0) * rho)
    assert ratio == pytest.approx(expected, abs=0.02 * max(abs(expected), 0.05))


def test_microbuckling_makes_a_network_contract_under_shear_and_widen_under_tension():
    # Jittered, diluted networks: the ordering ρ = 0.1 versus ρ = 1 that the perfect lattice
    # predicts (larger ν, more negative normal strain) must survive disorder.
    out = {}
    for rho in (1.0, 0.1):
        t = tension.simulate(tension.Params(rho=rho, connectivity=6.0, size=16,
                                            strains=(0.01,), seed=2))
        s = shear.simulate(shear.Params(rho=rho, connectivity=8.0, height=6,
                                        shears=(0.05,), seed=2))
        out[rho] = (t.arrays["poisson"][0], s.arrays["normal_strain"][0])
    assert out[0.1][0] > out[1.0][0] + 0.2
    assert out[0.1][1] < out[1.0][1] - 0.01
    assert np.isfinite(list(out.values())).all()
