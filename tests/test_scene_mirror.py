"""Mirror planes of the scenes: a half (quarter) model equals the full mirror-symmetric model.

The full network is built by reflecting the scene's own reduced network (`_common.reflect`),
so the two describe the same random network; the full one is solved with no mirror
condition at all. Both solves converge to a relative force residual of 1e-10; the stiffness
of these small networks keeps the displacement error of such a residual below 1e-7 of the
cell's motion, so agreement to 1e-6 (relative to max |u|) means the mirror conditions and
the halved in-plane rigidities are exact.
"""

import numpy as np

from dvcpipe.network import solve
from dvcpipe.network.laws import make_law
from dvcpipe.network.scenes import sphere, two_cells
from dvcpipe.network.scenes._common import Plane, reflect, reflect_field

TOL = 1e-10


def _reflect_twice(net, u, planes):
    full, index = net, np.arange(net.n_nodes)
    fields = u
    for plane in planes:
        n_half = full.n_nodes
        full, idx = reflect(full, plane)
        fields = reflect_field(fields, idx, n_half, plane.axis)
        index = index[idx]
    return full, fields, index


def test_sphere_quarter_equals_full():
    params = sphere.Params(nodes=11, box_ratio=6.0, connectivity=11.0, rho=0.1, seed=3,
                           fit_range=(1.5, 3.0), finite_fit_range=(1.5, 3.0), tol=TOL)
    model = sphere.build(params)
    net = model.network
    law = make_law("bilinear", 0.1)
    half = solve(net.nodes, net.elements, stiffness=net.stiffness, law=law,
                 prescribed=model.prescribed, tol=TOL)
    full, u_mirror, index = _reflect_twice(net, half.u, [Plane(0), Plane(1)])
    cell = model.cell[index]
    prescribed = np.full(full.nodes.shape, np.nan)
    xc = full.nodes[cell]
    prescribed[cell] = -0.1 * xc / np.linalg.norm(xc, axis=1)[:, None]
    bottom = np.abs(full.nodes[:, 2] + model.half) < 1e-12
    prescribed[bottom & ~cell, 2] = 0.0
    whole = solve(full.nodes, full.elements, stiffness=full.stiffness, law=law,
                  prescribed=prescribed, tol=TOL)
    assert half.converged and whole.converged
    assert full.n_nodes > 3 * net.n_nodes
    assert np.abs(whole.u - u_mirror).max() <= 1e-6 * np.abs(whole.u).max()


def test_two_cells_quarter_equals_full():
    params = two_cells.Params(resolution=2.0, size=12.0, height=3.0, connectivity=6.0,
                              rho=0.1, seed=1, fit_range=(1.5, 5.0),
                              finite_fit_range=(1.5, 6.0), tol=TOL)
    model = two_cells.build(params)
    net = model.network
    law = make_law("bilinear", 0.1)
    half = solve(net.nodes, net.elements, stiffness=net.stiffness, law=law,
                 prescribed=model.prescribed, tol=TOL)
    full, u_mirror, index = _reflect_twice(net, half.u, [Plane(0), Plane(1)])
    cell = model.cell[index]
    prescribed = np.full(full.nodes.shape, np.nan)
    for centre in (model.centre, -model.centre):
        mine = cell & (np.sign(full.nodes[:, 1]) == np.sign(centre[1]))
        d = full.nodes[mine] - centre
        prescribed[mine] = -0.1 * d / np.linalg.norm(d, axis=1)[:, None]
    whole = solve(full.nodes, full.elements, stiffness=full.stiffness, law=law,
                  prescribed=prescribed, tol=TOL)
    assert half.converged and whole.converged
    assert np.abs(whole.u - u_mirror).max() <= 1e-6 * np.abs(whole.u).max()
