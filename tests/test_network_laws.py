"""Constitutive laws: values against their defining formulas, tangents against differences."""

import numpy as np
import pytest

from dvcpipe.errors import InputError
from dvcpipe.network.laws import Bilinear, Law, WormLikeChain


def central_difference(fn, x, h=1e-6):
    return (fn(x + h) - fn(x - h)) / (2.0 * h)


def test_bilinear_branches():
    law = Bilinear(0.1)
    eps = np.array([-0.5, -1e-3, 0.0, 1e-3, 0.7])
    # Definition: σ̂ = ε in tension, ρε in compression (exact in floating point).
    np.testing.assert_array_equal(law.stress(eps), [-0.05, -1e-4, 0.0, 1e-3, 0.7])
    # At ε = 0 the tangent takes the tensile branch, so an unstressed network is linear.
    np.testing.assert_array_equal(law.tangent(eps), [0.1, 0.1, 1.0, 1.0, 1.0])
    assert np.asarray(law.stress(0.2)).shape == ()


@pytest.mark.parametrize("law", [Bilinear(0.3), Bilinear(0.1, eps_b=0.02),
                                 WormLikeChain(0.1, eps_c=0.8), WormLikeChain(1.0)])
def test_tangent_matches_finite_differences(law):
    rng = np.random.default_rng(1)
    eps_c = getattr(law, "eps_c", 1.0)
    eps = rng.uniform(-0.6, 0.7 * eps_c, 200)
    kink = -getattr(law, "eps_b", 0.0)
    eps = eps[np.abs(eps - kink) > 1e-3]  # keep the kink out of the difference stencil
    fd = central_difference(law.stress, eps)
    # Central differences with h = 1e-6 on smooth branches: truncation ~h²·σ̂''' and
    # round-off ~1e-16/h, both far below 1e-7 relative.
    np.testing.assert_allclose(law.tangent(eps), fd, rtol=1e-7, atol=1e-9)


def test_bilinear_buckling_strain():
    rho, eps_b = 0.1, 0.02
    law = Bilinear(rho, eps_b=eps_b)
    eps = np.array([-0.5, -0.03, -0.02, -0.01, 0.0, 0.3])
    # Linear (slope 1) down to -ε_b, then slope ρ from the buckling point (-ε_b, -ε_b):
    # σ̂(-0.5) = -0.02 + 0.1·(-0.48) = -0.068, σ̂(-0.03) = -0.02 + 0.1·(-0.01) = -0.021.
    np.testing.assert_allclose(law.stress(eps), [-0.068, -0.021, -0.02, -0.01, 0.0, 0.3],
                               rtol=1e-14, atol=0.0)
    np.testing.assert_array_equal(law.tangent(eps), [0.1, 0.1, 1.0, 1.0, 1.0, 1.0])
    # Continuous at the buckling strain.
    assert abs(float(law.stress(-eps_b * (1 + 1e-12))) + eps_b) < 1e-13


def test_bilinear_zero_buckling_strain_is_the_default_bit_for_bit():
    rng = np.random.default_rng(3)
    eps = np.concatenate([rng.normal(0.0, 0.1, 1000), [0.0, -0.0, -1e-300, 1e-300]])
    for rho in (0.1, 0.37, 1.0):
        law = Bilinear(rho)
        assert law.eps_b == 0.0 and law == Bilinear(rho, eps_b=0.0)
        # The published law, σ̂ = ε (ε ≥ 0) and ρ ε (ε < 0), to the last bit.
        expected = np.where(eps >= 0.0, eps, rho * eps)
        assert law.stress(eps).tobytes() == expected.tobytes()
        assert law.tangent(eps).tobytes() == np.where(eps >= 0.0, 1.0, rho).tobytes()


@pytest.mark.parametrize("eps_b", [-1e-3, float("inf"), float("nan"), "x"])
def test_bad_buckling_strain_is_input_error(eps_b):
    with pytest.raises(InputError, match="eps_b"):
        Bilinear(0.1, eps_b=eps_b)


def test_wlc_is_marko_siggia_with_unit_initial_tangent():
    eps_c = 0.4
    law = WormLikeChain(0.1, eps_c=eps_c)
    x = np.linspace(0.0, 0.99, 50)
    # Marko–Siggia force in units of kT/P: F(x) = 1/(4(1-x)²) - 1/4 + x, whose slope at 0 is
    # 3/2; the law is F scaled to unit slope in the strain: σ̂(ε) = (2 ε_c / 3) F(ε/ε_c).
    marko_siggia = 0.25 / (1.0 - x) ** 2 - 0.25 + x
    np.testing.assert_allclose(law.stress(x * eps_c), 2.0 * eps_c / 3.0 * marko_siggia, rtol=1e-14)
    assert float(law.tangent(0.0)) == 1.0
    # Stress and slope continuity at zero from the tension side (slope 1 + O(ε)).
    assert abs(float(law.stress(1e-9)) - 1e-9) < 1e-15
    # Compression: ρ ε.
    np.testing.assert_allclose(law.stress([-0.2, -0.01]), [-0.02, -0.001], rtol=1e-14)
    # Divergence at the contour length, and the domain boundary is reported as inf.
    assert float(law.stress(eps_c * (1 - 1e-4))) > 1e6 * eps_c
    assert np.isinf(law.stress(eps_c)) and np.isinf(law.tangent(1.2 * eps_c))


def test_wlc_rho_one_has_continuous_slope():
    law = WormLikeChain(1.0, eps_c=0.5)
    assert float(law.tangent(-1e-12)) == pytest.approx(float(law.tangent(1e-12)), rel=1e-9)


def test_user_law_satisfies_protocol():
    class Cubic:
        def stress(self, eps):
            return np.asarray(eps) + np.asarray(eps) ** 3

        def tangent(self, eps):
            return 1.0 + 3.0 * np.asarray(eps) ** 2

    assert isinstance(Cubic(), Law)
    assert isinstance(Bilinear(1.0), Law) and isinstance(WormLikeChain(0.5), Law)


@pytest.mark.parametrize("rho", [0.0, -0.1, 1.0000001, 2.0, float("nan"), "soft", None])
def test_rho_out_of_range_is_input_error(rho):
    with pytest.raises(InputError, match="rho"):
        Bilinear(rho)
    with pytest.raises(InputError, match="rho"):
        WormLikeChain(rho)


@pytest.mark.parametrize("eps_c", [0.0, -1.0, float("inf"), "x"])
def test_bad_stiffening_parameter_is_input_error(eps_c):
    with pytest.raises(InputError, match="eps_c"):
        WormLikeChain(0.5, eps_c=eps_c)
