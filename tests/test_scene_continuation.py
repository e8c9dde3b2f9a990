"""The scenes' continuation in the weak elements' rigidity solves the problem as posed."""

import numpy as np
import pytest

from dvcpipe.errors import InputError
from dvcpipe.network.scenes import circle, sphere


def small_sphere(**kw) -> sphere.Params:
    # 13³ nodes in an 8a cube (quarter model, ~700 nodes), below 3D rigidity percolation.
    base = {"nodes": 13, "box_ratio": 8.0, "fit_range": (1.5, 4.0),
            "finite_fit_range": (1.5, 4.0), "connectivity": 3.5, "rho": 0.1}
    return sphere.Params(**{**base, **kw})


@pytest.mark.parametrize("rho", [0.1, 1.0])
def test_continuation_reaches_the_direct_solution(rho):
    direct = sphere.simulate(small_sphere(rho=rho, continuation=0.0))
    cont = sphere.simulate(small_sphere(rho=rho))
    assert direct.scalars["converged"] and cont.scalars["converged"]
    assert "continuation" not in direct.solution.info
    stages = cont.solution.info["continuation"]
    assert [s["weak"] for s in stages] == [1e-4, 1e-5, 1e-6]
    assert all(s["converged"] for s in stages)
    assert cont.scalars["iterations"] == sum(s["iterations"] for s in stages)
    # The last stage is the problem as posed, to the same force tolerance, so both are the
    # same equilibrium. Measured: 1e-10 relative (the worst case the tolerance allows on
    # weak-only directions is tol / weak = 1e-2; another equilibrium branch differs at O(1)).
    u0, u1 = direct.solution.u, cont.solution.u
    assert np.abs(u1 - u0).max() <= 1e-6 * np.abs(u0).max()
    np.testing.assert_allclose(cont.arrays["u"], direct.arrays["u"], rtol=1e-6)


def test_networks_without_weak_elements_skip_the_continuation():
    res = sphere.simulate(small_sphere(connectivity=14.0))
    assert res.scalars["converged"]
    assert "continuation" not in res.solution.info


def test_runs_with_different_weak_share_the_path():
    # Stages are fixed decades from `continuation`, so weak = 1e-7 passes through the
    # weak = 1e-6 problem and ends next to its solution.
    p = {"resolution": 2.0, "outer_ratio": 6.0, "fit_range": (2.0, 5.0),
         "finite_fit_range": (2.0, 6.0), "connectivity": 5.0, "rho": 0.1,
         "store_fields": True}
    a = circle.simulate(circle.Params(**p, weak=1e-6))
    b = circle.simulate(circle.Params(**p, weak=1e-7))
    assert [s["weak"] for s in b.solution.info["continuation"]] == [1e-4, 1e-5, 1e-6, 1e-7]
    ua, ub = a.arrays["displacement"], b.arrays["displacement"]
    assert np.linalg.norm(ub - ua) / np.linalg.norm(ua) < 1e-3


@pytest.mark.parametrize("value", [2.0, 1e-7, -1.0])
def test_bad_continuation_is_input_error(value):
    with pytest.raises(InputError, match="continuation"):
        small_sphere(continuation=value)
    with pytest.raises(InputError, match="continuation"):
        circle.Params(continuation=value)
