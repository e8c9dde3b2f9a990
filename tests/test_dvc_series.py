"""Time series: cumulative and incremental modes agree with the imposed history; resume."""

import numpy as np
import pytest

from dvcpipe import synthetic as sy
from dvcpipe.dvc import DisplacementField, correlate_series, sample_field
from dvcpipe.errors import InputError

SHAPE = (32, 48, 48)
VS = (1.0, 1.0, 1.0)
KW = {"voxel_size": VS, "window": 16, "spacing": 8}


@pytest.fixture(scope="module")
def series():
    fib = sy.fibre_network(SHAPE, VS, seed=5)
    centre = np.array([15.5, 23.5, 23.5])
    # A growing homogeneous stretch: the incremental mode must follow material points.
    grads = [np.zeros((3, 3)), np.diag([0.01, 0.02, -0.015]), np.diag([0.02, 0.04, -0.03])]
    stacks = [sy.render(fib, SHAPE, VS, psf_sigma_um=1.0, seed=10 + k,
                        displacement=sy.uniform_strain(g, centre))
              for k, g in enumerate(grads)]
    return stacks, grads, centre


def _truth(field, g, centre):
    z, y, x = np.meshgrid(*field.grid, indexing="ij")
    return np.einsum("ij,j...->i...", g, np.stack([z, y, x]) - centre[:, None, None, None])


@pytest.mark.parametrize("mode", ["cumulative", "incremental"])
def test_modes_recover_the_history(series, mode):
    stacks, grads, centre = series
    seen = []
    fields = correlate_series(stacks, mode=mode, on_result=lambda k, f: seen.append(k), **KW)
    assert len(fields) == 2 and seen == [0, 1]
    for k, f in enumerate(fields):
        assert f.info["time_index"] == k + 1 and f.info["mode"] == mode
        err = (f.u - _truth(f, grads[k + 1], centre))[:, f.valid]
        assert f.valid.mean() > 0.8
        # Up to 1.4 voxel of stretch at the edges; per-point noise ~0.01 voxel, and
        # incremental errors add over two steps: within 0.05 voxel everywhere.
        assert np.abs(err).max() < 0.05
        assert f.converged
        np.testing.assert_array_equal(np.isnan(f.sd), np.broadcast_to(~f.valid, f.sd.shape))
    if mode == "incremental":  # two increments' variances add
        ratio = np.nanmedian(fields[1].sd / fields[0].sd)
        assert 1.2 < ratio < 1.6


def test_done_entries_are_skipped_and_used(series):
    stacks, grads, centre = series
    first = correlate_series(stacks[:2], **KW)[0]
    seen = []
    fields = correlate_series(stacks, done={0: first}, on_result=lambda k, f: seen.append(k),
                              **KW)
    assert seen == [1] and fields[0] is first
    # The entry computed after resuming is as good as a fresh one.
    err = (fields[1].u - _truth(fields[1], grads[2], centre))[:, fields[1].valid]
    assert np.abs(err).max() < 0.05


def test_incremental_mode_keeps_the_first_automatic_window(series, monkeypatch):
    import dvcpipe.dvc.series as series_module

    stacks = series[0]
    calls = []
    real = series_module.correlate
    monkeypatch.setattr(series_module, "correlate",
                        lambda *a, **kw: calls.append(kw) or real(*a, **kw))
    fields = correlate_series(stacks, mode="incremental", voxel_size=VS, max_iterations=2)
    first = fields[0].settings
    assert fields[0].info["settings"]["choice"].source == "automatic"
    assert "window" not in calls[0]
    assert calls[1]["window"] == first.window and calls[1]["spacing"] == first.spacing
    # The composed field keeps the volumes' voxel size and shape, and the window.
    assert fields[1].voxel_size == VS and fields[1].volume_shape == SHAPE
    assert fields[1].settings.window == first.window


def test_sample_field_is_trilinear_and_honest():
    grid = (np.array([0.0, 2.0]), np.array([0.0, 1.0, 2.0]), np.array([0.0, 4.0]))
    z, y, x = np.meshgrid(*grid, indexing="ij")
    u = np.stack([z + 2 * y, -x, np.full_like(z, 3.0)]).astype(np.float32)
    valid = np.ones(z.shape, bool)
    f = DisplacementField(grid=grid, u=u, quality=np.ones(z.shape), valid=valid)
    pts = np.array([[1.0, 0.5, 2.0], [2.0, 2.0, 4.0], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(sample_field(f, pts),
                               [[2.0, -2.0, 3.0], [6.0, -4.0, 3.0], [0.0, 0.0, 3.0]],
                               atol=1e-6)
    # Outside the grid, or next to an invalid point: NaN, never an extrapolated number.
    valid[1, 2, 1] = False
    f = DisplacementField(grid=grid, u=u, quality=np.ones(z.shape), valid=valid)
    out = sample_field(f, np.array([[3.1, 0.0, 0.0], [1.5, 1.5, 3.0], [0.5, 0.5, 0.5],
                                    [2.9, 0.0, 0.0]]))
    assert np.isnan(out[0]).all() and np.isnan(out[1]).all() and np.isfinite(out[2]).all()
    # Within half a grid step outside, the end cell is extended linearly.
    np.testing.assert_allclose(out[3], [2.9, 0.0, 3.0], atol=1e-6)


def test_bad_series_input():
    with pytest.raises(InputError, match="mode"):
        correlate_series([np.zeros(SHAPE)] * 2, mode="forward")
    with pytest.raises(InputError, match="at least two"):
        correlate_series([np.zeros(SHAPE)])
