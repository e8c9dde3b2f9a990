"""The contracting-circle scene against continuum and limiting-case references."""

from __future__ import annotations

import numpy as np
import pytest

from dvcpipe.errors import InputError
from dvcpipe.io.scenes import load_scene, save_scene
from dvcpipe.network.lattice import square_lattice_moduli
from dvcpipe.network.scenes import get_scene
from dvcpipe.network.scenes.circle import Params, build, lame_annulus, simulate


def small(**kw) -> Params:
    """A small disc (b = 6a, a/h = 2: ~460 nodes) for checks that need no far field."""
    base = {"resolution": 2.0, "outer_ratio": 6.0, "fit_range": (2.0, 5.0),
            "finite_fit_range": (2.0, 6.0)}
    return Params(**{**base, **kw})


def test_build_geometry_cell_ring_and_prescribed_motion():
    p = small(jitter=0.3, contraction=0.1, connectivity=8.0)
    m = build(p)
    net = m.network
    r = np.linalg.norm(net.nodes, axis=1)
    h = 1.0 / p.resolution
    # The cell is the ring |r - a| <= h/2; nothing is left further inside.
    assert np.all(np.abs(r[m.cell] - 1.0) <= h / 2)
    assert np.all(r[~m.cell] > 1.0 + h / 2 - 1e-12)
    assert r.min() >= 1.0 - h / 2
    # Jitter moves nodes by at most 0.3 h / 2 per coordinate off the disc r <= b.
    assert r.max() <= p.outer_ratio + 0.3 * h / np.sqrt(2) + 1e-12
    # Cell nodes move 0.1 a radially inward, both components fixed; all others free.
    u = m.prescribed[m.cell]
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 0.1)
    np.testing.assert_allclose(np.einsum("ij,ij->i", u, net.nodes[m.cell]),
                               -0.1 * r[m.cell])
    assert np.all(np.isnan(m.prescribed[~m.cell]))
    # No element joins two cell nodes (they would carry nothing).
    assert not np.any(m.cell[net.elements[:, 0]] & m.cell[net.elements[:, 1]])
    # Same seed, same model.
    np.testing.assert_array_equal(build(p).network.nodes, net.nodes)


def test_lame_annulus_solves_its_boundary_value_problem():
    # Check the closed form independently: u(a) = u_a and σ_rr(b) = (λ+2μ) u' + λ u / r = 0.
    lam, mu, a, b = 0.7, 0.4, 1.0, 9.0
    u = lambda r: lame_annulus(r, a=a, b=b, u_a=-0.1, lam=lam, mu=mu)  # noqa: E731
    assert u(a) == pytest.approx(-0.1)
    d = 1e-6
    du = (u(b + d) - u(b - d)) / (2 * d)
    assert (lam + 2 * mu) * du + lam * u(b) / b == pytest.approx(0.0, abs=1e-9)


def test_linear_lattice_matches_lame_annulus_with_cauchy_born_moduli():
    # ρ = 1 and a 0.1 % contraction: linear elasticity of the C = 8 lattice, no jitter, so the
    # difference from the continuum is lattice anisotropy plus the discrete cell outline.
    # b = 8a, a/h = 4: ~3 200 nodes.
    b = 8.0
    p = Params(resolution=4.0, outer_ratio=b, rho=1.0, connectivity=8.0, contraction=1e-3,
               jitter=0.0, fit_range=(2.0, 6.0), finite_fit_range=(2.0, 8.0))
    res = simulate(p)
    assert res.scalars["converged"]
    r, ur = res.arrays["r"], res.arrays["u_radial"]
    mod = square_lattice_moduli()
    a_eff = res.scalars["cell_radius"]

    def shape(lam, mu):
        ref = -lame_annulus(r, a=a_eff, b=b, u_a=-1e-3, lam=lam, mu=mu)
        return ref * r / (ref * r)[i0]

    i0 = int(np.argmin(np.abs(r - 2.0)))
    sel = (r >= 2.0) & (r <= 0.95 * b)
    measured = (ur * r / (ur * r)[i0])[sel]
    iso = shape(mod["lam"], mod["mu"])[sel]
    # Tolerance from the anisotropy: the Lamé curve with the lattice's two extreme shear moduli
    # (C66 along the axes, (C11 - C12)/2 along the diagonals) spans this band; add 2 % for
    # the jagged cell outline, whose ring-to-ring scatter the h-wide rings do not average out.
    band = np.abs(shape(mod["C12"], mod["C66"]) - shape(mod["C12"],
                                                        (mod["C11"] - mod["C12"]) / 2))[sel]
    assert np.all(np.abs(measured - iso) <= band + 0.02)
    # The outer free edge matters: a pure 1/r decay (the infinite plane) is rejected.
    assert np.max(np.abs(measured - 1.0)) > 3 * (band.max() + 0.02)
    # Amplitude: u r at 2a equals u_a a_eff up to the effective radius of a discrete ring,
    # uncertain by half a spacing (h / 2a = 12.5 %).
    ref_amp = -lame_annulus(r[i0], a=a_eff, b=b, u_a=-1e-3, lam=mod["lam"], mu=mod["mu"])
    assert (ur[i0] / ref_amp) == pytest.approx(1.0, abs=0.125)
    # Small strain: |u| is the radial part (no tangential motion in a symmetric lattice).
    np.testing.assert_allclose(res.arrays["u"][sel], ur[sel], rtol=5e-3)


@pytest.mark.parametrize("connectivity", [3.0, 5.0])
def test_weak_element_stiffness_does_not_change_displacements(connectivity):
    # Weak elements only regularise: 1e-6 → 1e-8 must change u by < 1e-3 relative, above and
    # below rigidity percolation (C = 4).
    runs = [simulate(small(connectivity=connectivity, weak=w, rho=0.1, store_fields=True))
            for w in (1e-6, 1e-8)]
    assert all(r.scalars["converged"] for r in runs)
    u6, u8 = (r.arrays["displacement"] for r in runs)
    assert np.linalg.norm(u8 - u6) / np.linalg.norm(u6) < 1e-3


def test_low_connectivity_and_small_rho_converge():
    # C = 2.5 (far below percolation) and ρ = 0.01 are the hardest cases for Newton.
    for p in (small(connectivity=2.5, rho=0.1), small(connectivity=8.0, rho=0.01)):
        res = simulate(p)
        assert res.scalars["converged"], p
        assert res.scalars["residual"] <= p.tol * 10  # documented relative criterion


def test_microbuckling_slows_the_decay():
    # ρ = 0.1 decays more slowly than ρ = 1 on the same network: the core claim of the model.
    n = {rho: simulate(small(rho=rho, outer_ratio=12.0, fit_range=(2.0, 6.0),
                             finite_fit_range=(2.0, 12.0))).scalars["n_power"]
         for rho in (0.1, 1.0)}
    # Continuum bounds: ρ = 1 gives n <= 1 (the free edge flattens 1/r); the anisotropic
    # small-strain argument gives √ρ ≈ 0.32 for ρ = 0.1. Allow 0.15 for the small domain.
    assert n[1.0] == pytest.approx(1.0, abs=0.15)
    assert n[0.1] < n[1.0] - 0.3


@pytest.mark.parametrize("kw, match", [
    ({"connectivity": 8.5}, "maximum is C = 8"),
    ({"connectivity": 0.0}, "connectivity"),
    ({"rho": 0.0}, "rho"),
    ({"rho": 1.5}, "rho"),
    ({"resolution": 0.5}, "resolution"),
    ({"contraction": 1.0}, "contraction"),
    ({"jitter": 1.0}, "jitter"),
    ({"weak": 0.0}, "weak"),
    ({"fit_range": (2.0, 60.0)}, "fit_range"),
])
def test_invalid_parameters_are_input_errors(kw, match):
    with pytest.raises(InputError, match=match):
        Params(**kw)


def test_fit_range_with_too_few_rings_is_an_input_error():
    with pytest.raises(InputError, match="fewer than 4 rings"):
        simulate(small(fit_range=(2.0, 2.5)))


def test_scene_registry_and_result_round_trip(tmp_path):
    assert get_scene("circle").NAME == "circle"
    with pytest.raises(InputError, match="unknown scene"):
        get_scene("ellipse-typo")
    res = simulate(small())
    save_scene(res, tmp_path / "run")
    back = load_scene(tmp_path / "run")
    assert back.scalars.keys() == res.scalars.keys()
    for k, v in res.scalars.items():
        if isinstance(v, float) and np.isnan(v):
            assert np.isnan(back.scalars[k]), k
        else:
            assert back.scalars[k] == v, k
    for k, v in res.arrays.items():
        np.testing.assert_array_equal(back.arrays[k], v)
    assert back.params == res.params


def test_far_field_frame_removes_only_the_rigid_rotation():
    # The frame changes |u| but not the radial part; in the far-field frame the outer half
    # has no rigid rotation left, in the cell frame it keeps the solved one.
    p = small(connectivity=5.0, rho=1.0, outer_ratio=8.0, seed=3)
    far = simulate(p)
    cell = simulate(Params(**{**p.__dict__, "frame": "cell"}))
    np.testing.assert_allclose(far.arrays["u_radial"], cell.arrays["u_radial"], rtol=1e-12)
    assert far.scalars["rotation_outer"] == cell.scalars["rotation_outer"] != 0.0
    from dvcpipe.network.analysis import rigid_rotation, rotate_frame

    net, u = far.network, far.solution.u
    v = rotate_frame(net.nodes, u, far.scalars["rotation_outer"], centre=(0, 0))
    assert rigid_rotation(net.nodes, v, centre=(0, 0), r_min=4.0, r_max=8.0) == \
        pytest.approx(0.0, abs=1e-15)
    # With the rotation removed the outer |u| is smaller.
    assert far.arrays["u"][-5:].mean() < cell.arrays["u"][-5:].mean()


def test_every_scene_follows_the_scene_protocol():
    from dvcpipe.network.scenes import SCENES, FigureSpec, Scene
    from dvcpipe.plots.scenes import _PLOTS

    for name in SCENES:
        module = get_scene(name)
        assert isinstance(module, Scene) and module.NAME == name
        module.Params()  # every parameter has a valid default
        specs = module.figures()
        assert specs and all(isinstance(s, FigureSpec) and s.kind in _PLOTS
                             for s in specs.values()), name
