"""Lattice generation, jitter, dilution, Cauchy–Born moduli and ring averages."""

from __future__ import annotations

import numpy as np
import pytest

from dvcpipe.errors import InputError
from dvcpipe.network.analysis import mean_profile, ring_average, ring_edges, strain_summary
from dvcpipe.network.lattice import (
    cubic_lattice_3d,
    dilute,
    jitter,
    remove_elements,
    select_nodes,
    square_lattice_2d,
    square_lattice_moduli,
)


def _unique_pairs(elements):
    return np.unique(np.sort(elements, axis=1), axis=0).shape[0]


def test_square_lattice_counts_lengths_and_bulk_degree():
    nx, ny, h = 7, 5, 0.5
    net = square_lattice_2d((nx, ny), h)
    assert net.nodes.shape == (nx * ny, 2)
    # Counted by hand: edges along x and y, then two diagonals per square.
    m = (nx - 1) * ny + nx * (ny - 1) + 2 * (nx - 1) * (ny - 1)
    assert net.n_elements == m == _unique_pairs(net.elements)
    lengths = np.sort(np.unique(np.round(net.lengths() / h, 12)))
    np.testing.assert_allclose(lengths, [1.0, np.sqrt(2.0)])
    deg = net.degree().reshape(ny, nx)  # node i + nx*j
    assert np.all(deg[1:-1, 1:-1] == 8)
    assert deg[0, 0] == 3
    np.testing.assert_allclose(net.nodes[nx + 2], [2 * h, h])


def test_cubic_lattice_counts_lengths_and_bulk_degree():
    n = 5
    net = cubic_lattice_3d(n, 2.0)
    m = 3 * (n - 1) * n * n + 4 * (n - 1) ** 3
    assert net.n_elements == m == _unique_pairs(net.elements)
    lengths = np.sort(np.unique(np.round(net.lengths() / 2.0, 12)))
    np.testing.assert_allclose(lengths, [1.0, np.sqrt(3.0)])
    deg = net.degree().reshape(n, n, n)
    assert np.all(deg[1:-1, 1:-1, 1:-1] == 14)


def test_jitter_bounded_seeded_and_validated():
    net = square_lattice_2d(20, 2.0)
    a = jitter(net, 0.3, seed=4)
    b = jitter(net, 0.3, seed=4)
    c = jitter(net, 0.3, seed=5)
    np.testing.assert_array_equal(a.nodes, b.nodes)
    assert not np.array_equal(a.nodes, c.nodes)
    off = a.nodes - net.nodes
    # Each coordinate moves by at most fraction * h / 2 = 0.3, and the draws fill that range.
    assert np.abs(off).max() <= 0.3
    assert np.abs(off).max() > 0.29
    assert np.all(a.lengths() > 0)
    np.testing.assert_array_equal(net.nodes, square_lattice_2d(20, 2.0).nodes)  # input kept
    for bad in (-0.1, 1.0):
        with pytest.raises(InputError, match="jitter"):
            jitter(net, bad, seed=0)


def test_dilute_exact_count_weak_stiffness_and_seed():
    net = square_lattice_2d(30, 1.0, k=2.0)
    d = dilute(net, 3.5, weak=1e-5, seed=1)
    m = net.n_elements
    assert np.count_nonzero(d.strong) == round(m * 3.5 / 8)
    np.testing.assert_allclose(d.stiffness[d.strong], 2.0)
    np.testing.assert_allclose(d.stiffness[~d.strong], 2e-5)
    # Same seed, same network; the finite piece's own 2M/N is the target scaled by 2M/(8N).
    np.testing.assert_array_equal(d.strong, dilute(net, 3.5, weak=1e-5, seed=1).strong)
    assert not np.array_equal(d.strong, dilute(net, 3.5, weak=1e-5, seed=2).strong)
    expected = 2 * round(m * 3.5 / 8) / net.n_nodes
    assert d.connectivity == pytest.approx(expected)
    assert d.info["connectivity_actual"] == pytest.approx(expected)
    assert np.all(net.strong)  # input not modified
    # Diluting further removes more elements; going back up is refused.
    dd = dilute(d, 2.5, seed=3)
    assert np.count_nonzero(dd.strong) == round(m * 2.5 / 8)
    assert np.all(dd.strong <= d.strong)
    with pytest.raises(InputError, match="only remove"):
        dilute(d, 5.0, seed=0)


def test_dilute_bulk_connectivity_matches_target():
    # Far from the boundary, the mean strong degree is the target C (binomial scatter only).
    net = dilute(square_lattice_2d(120, 1.0), 4.0, seed=7)
    deg = net.degree().reshape(120, 120)[10:-10, 10:-10]
    # 10 000 nodes, degree variance <= 8 * 1/4 * 2: standard error of the mean < 0.02.
    assert deg.mean() == pytest.approx(4.0, abs=0.06)


@pytest.mark.parametrize("bad, match", [(8.5, "maximum"), (-1.0, ">= 0")])
def test_dilute_rejects_connectivity_out_of_range(bad, match):
    with pytest.raises(InputError, match=match):
        dilute(square_lattice_2d(5), bad, seed=0)


def test_dilute_rejects_bad_weak_ratio_and_cubic_maximum():
    with pytest.raises(InputError, match="weak"):
        dilute(square_lattice_2d(5), 4.0, weak=0.0, seed=0)
    with pytest.raises(InputError, match="maximum C = 14"):
        dilute(cubic_lattice_3d(3), 15.0, seed=0)
    assert np.count_nonzero(dilute(cubic_lattice_3d(4), 3.5, seed=0).strong) == round(
        cubic_lattice_3d(4).n_elements * 3.5 / 14)


def test_select_nodes_renumbers_and_drops_cut_elements():
    net = square_lattice_2d((4, 3))
    keep = net.nodes[:, 0] < 2.5  # the first three columns
    sub = select_nodes(net, keep)
    assert sub.n_nodes == 9
    np.testing.assert_array_equal(sub.info["node_index"], np.flatnonzero(keep))
    # Elements survive iff both ends are kept, and keep their reference geometry.
    expect = np.all(keep[net.elements], axis=1)
    assert sub.n_elements == np.count_nonzero(expect)
    np.testing.assert_allclose(np.sort(sub.lengths()), np.sort(net.lengths()[expect]))
    cut = remove_elements(sub, sub.lengths() > 1.2)
    assert cut.n_elements == np.count_nonzero(sub.lengths() <= 1.2)


def test_square_lattice_moduli_match_affine_energy_of_a_large_lattice():
    # Independent check of the Cauchy–Born constants: the elastic energy of a large lattice
    # under a uniform strain, per unit area, is (1/2) ε:C:ε. Boundary elements are missing a
    # fraction ~1/n of the area's share, so n = 801 gives a relative error ~ 2/n < 0.3 %.
    n, h, k = 801, 0.7, 3.0
    net = square_lattice_2d(n, h, k=k)
    mod = square_lattice_moduli(k, h)
    c = np.array([[mod["C11"], mod["C12"], 0], [mod["C12"], mod["C11"], 0],
                  [0, 0, mod["C66"]]])
    d = net.nodes[net.elements[:, 1]] - net.nodes[net.elements[:, 0]]
    length = net.lengths()
    area = ((n - 1) * h) ** 2
    for eps in (np.array([[1e-3, 0], [0, 0]]), np.array([[0, 5e-4], [5e-4, 0]]),
                np.array([[2e-4, -3e-4], [-3e-4, 7e-4]])):
        dl = np.einsum("mi,ij,mj->m", d, eps, d) / length  # small-strain change of length
        energy = 0.5 * np.sum(k / length * dl**2) / area
        voigt = np.array([eps[0, 0], eps[1, 1], 2 * eps[0, 1]])
        assert energy == pytest.approx(0.5 * voigt @ c @ voigt, rel=3e-3)
    # Isotropic average: the angle average of C1111 equals (3 C11 + C12 + 2 C66) / 4 = λ + 2μ.
    iso = (3 * mod["C11"] + mod["C12"] + 2 * mod["C66"]) / 4
    assert mod["lam"] + 2 * mod["mu"] == pytest.approx(iso)
    assert mod["anisotropy"] == pytest.approx(np.sqrt(2.0))


def test_ring_average_of_uniform_contraction_is_exact():
    # u = -α x gives |u| = α r at every node, so each ring's mean |u| is α times its mean r.
    net = jitter(square_lattice_2d(41, 1.0), 0.4, seed=0)
    centre = np.array([20.0, 20.0])
    alpha = 0.01
    u = -alpha * (net.nodes - centre)
    prof = ring_average(net.nodes, u, centre=centre, edges=ring_edges(1.0, 19.0, 1.0))
    assert prof.r.size == 18
    np.testing.assert_allclose(prof.u, alpha * prof.r, rtol=1e-12)
    np.testing.assert_allclose(prof.u_radial, alpha * prof.r, rtol=1e-12)
    assert np.all((prof.r >= prof.edges[:-1]) & (prof.r < prof.edges[1:]))
    # Ring counts add up to the nodes in the annulus.
    r = np.linalg.norm(net.nodes - centre, axis=1)
    assert prof.count.sum() == np.count_nonzero((r >= 1.0) & (r < 19.0))


def test_ring_average_translation_has_no_radial_part():
    net = square_lattice_2d(61, 1.0)
    centre = np.array([30.0, 30.0])
    u = np.tile([0.3, -0.4], (net.n_nodes, 1))
    prof = ring_average(net.nodes, u, centre=centre, edges=ring_edges(2.0, 28.0, 2.0))
    np.testing.assert_allclose(prof.u, 0.5)
    np.testing.assert_allclose(prof.u_sd, 0.0, atol=1e-12)
    # The square lattice is symmetric under inversion about a node: radial parts cancel.
    np.testing.assert_allclose(prof.u_radial, 0.0, atol=1e-12)


def test_ring_edges_and_strain_summary():
    np.testing.assert_allclose(ring_edges(1.0, 3.7, 0.5), [1, 1.5, 2, 2.5, 3, 3.5])
    with pytest.raises(InputError):
        ring_edges(1.0, 1.2, 0.5)
    s = strain_summary(np.array([-0.2, -0.1, 0.0, 0.1, 0.3, 0.5]),
                       strong=np.array([True, True, True, True, True, False]))
    assert s["n_elements"] == 5
    assert s["fraction_tension"] == pytest.approx(0.4)
    assert s["fraction_compression"] == pytest.approx(0.4)
    assert s["mean_tension"] == pytest.approx(0.2)
    assert s["mean_compression"] == pytest.approx(-0.15)
    assert s["max_tension"] == pytest.approx(0.3)
    assert s["max_compression"] == pytest.approx(-0.2)


def test_rigid_rotation_is_recovered_and_removed():
    # u = radial contraction + rigid rotation ω about the centre: the least-squares fit
    # recovers ω exactly (the radial part has no r u_θ), and the rotated frame has none left.
    from dvcpipe.network.analysis import rigid_rotation, rotate_frame

    net = jitter(square_lattice_2d(31, 1.0), 0.3, seed=2)
    centre = np.array([15.0, 15.0])
    d = net.nodes - centre
    omega = 3e-3
    u = -0.02 * d + omega * np.stack([-d[:, 1], d[:, 0]], axis=1)
    assert rigid_rotation(net.nodes, u, centre=centre, r_min=5, r_max=14) == pytest.approx(
        omega, rel=1e-12)
    v = rotate_frame(net.nodes, u, omega, centre=centre)
    np.testing.assert_allclose(v, -0.02 * d, atol=1e-15)
    with pytest.raises(InputError, match="annulus"):
        rigid_rotation(net.nodes, u, centre=centre, r_min=100, r_max=200)


def test_mean_profile_is_geometric_mean_of_power_laws():
    # Log-log interpolation is exact for power laws, so seeds u_i = A_i r^-n on their own
    # radii average to (prod A_i)^(1/k) r^-n on the first seed's radii.
    r0 = np.linspace(2.0, 8.0, 13)
    amplitudes = [0.5, 1.0, 2.0]  # geometric mean 1
    curves = [(r0 * s, a * (r0 * s) ** -0.7) for a, s in zip(amplitudes, (1.0, 0.9, 0.8),
                                                             strict=True)]
    r, u = mean_profile(curves)
    inside = r <= 8.0 * 0.8  # np.interp does not extrapolate past the shortest curve
    np.testing.assert_array_equal(r, r0)
    np.testing.assert_allclose(u[inside], 1.0 * r0[inside] ** -0.7, rtol=1e-12)
    # Points without a positive value are left out of a curve, not averaged as log 0.
    holed = curves[1][1].copy()
    holed[4] = 0.0
    _, u2 = mean_profile([curves[0], (curves[1][0], holed), curves[2]])
    assert np.all(np.isfinite(u2))
    with pytest.raises(ValueError, match="at least one"):
        mean_profile([])
