"""`dvcpipe decay run.zarr --cells cells.csv`: three cells fitted in one call.

The store holds an analytic field, three contracting cells superposed (each cell's u also
carries its neighbours' fields), on a 1 µm grid. The paths run along grid lines with the
grid's step, so every sample is a grid point and the expected u(r) of each cell is the mean
of |u · d| (d the path direction) over its paths and time points, from the formula: of the
superposed field with ``--neighbours none``, of the cell's own field by default (the
others' fitted fields subtracted).
"""

import json

import numpy as np
import pandas as pd
import pytest

from dvcpipe.cli import main
from dvcpipe.dvc import DisplacementField
from dvcpipe.io.results import write_displacements

SHAPE = (12, 40, 40)                      # voxels of 1 µm: the volume is 12 x 40 x 40 µm
SPACING = 1.0                             # a grid point on every voxel centre
# label: (centre (z, y, x) µm, amplitude at r = 2 µm, decay power n)
CELLS = {
    "c1": ((6.0, 10.0, 10.0), 0.20, 0.5),
    "c2": ((6.0, 10.0, 28.0), 0.40, 1.0),
    "c3": ((6.0, 28.0, 20.0), 0.30, 0.8),
}
TIMES = (1, 2, 3)                         # the field of time point t is t times the base field
DIRECTIONS = [(0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)]
R_UM = np.arange(2.0, 9.0)               # 7 radii: the fit needs at least 6


def _base_field(z, y, x):
    """Superposed u = -A (2/r)^n r_hat of every cell at points (z, y, x) µm; shape (3, ...)."""
    u = np.zeros((3, *np.shape(z)))
    for centre, amp, n in CELLS.values():
        d = np.stack([z - centre[0], y - centre[1], x - centre[2]])
        r = np.sqrt((d ** 2).sum(0))
        # At a cell's own centre (a grid point, never sampled) u is set to 0, not 0/0.
        safe = np.maximum(r, 1e-9)
        u -= amp * (2.0 / safe) ** n * d / safe
    return u


def _one_field(label, z, y, x):
    """The field of cell `label` alone, as in `_base_field`."""
    centre, amp, n = CELLS[label]
    d = np.stack([z - centre[0], y - centre[1], x - centre[2]])
    r = np.maximum(np.sqrt((d ** 2).sum(0)), 1e-9)
    return -amp * (2.0 / r) ** n * d / r


def _store(tmp_path, drift=(0.0, 0.0, 0.0), noise_sd=0.0):
    """The fields of TIMES; time point t also moved by t * `drift` (µm) and noisy."""
    grid = [np.arange(0.0, n, SPACING) for n in SHAPE]
    z, y, x = np.meshgrid(*grid, indexing="ij")
    base = _base_field(z, y, x)
    near = np.zeros(z.shape, dtype=bool)
    for centre, _, _ in CELLS.values():
        near |= (z - centre[0]) ** 2 + (y - centre[1]) ** 2 + (x - centre[2]) ** 2 < 2.0 ** 2
    rng = np.random.default_rng(0)
    shift = np.asarray(drift, dtype=float)[:, None, None, None]
    fields = [DisplacementField(grid=grid, u=0.1 * t * base + t * shift
                                + rng.normal(0.0, noise_sd, base.shape),
                                quality=np.full(z.shape, 0.9),
                                valid=~near, info={"converged": True}) for t in TIMES]
    return write_displacements(tmp_path / "run.zarr", fields,
                               attrs={"voxel_size": [1.0, 1.0, 1.0],
                                      "stack_shape": [len(TIMES) + 1, *SHAPE]})


def _expected_profile(label: str) -> np.ndarray:
    """Mean of |u · d| over the four paths and three time points at each radius in R_UM."""
    centre = np.array(CELLS[label][0])
    mags = []
    for d in DIRECTIONS:
        pts = centre[:, None] + np.array(d, dtype=float)[:, None] * R_UM[None]
        # The profile is the displacement along the path, |u · d| (neighbours' fields
        # turn u away from d).
        mags.append(np.abs(np.sum(_base_field(*pts) * np.array(d, dtype=float)[:, None],
                                  axis=0)))
    return np.mean(TIMES) * 0.1 * np.mean(mags, axis=0)


def _run(tmp_path, *extra, **field):
    store = _store(tmp_path, **field)
    table = tmp_path / "cells.csv"
    pd.DataFrame({"label": list(CELLS),
                  "z": [c[0][0] for c in CELLS.values()],
                  "y": [c[0][1] for c in CELLS.values()],
                  "x": [c[0][2] for c in CELLS.values()]}).to_csv(table, index=False)
    out = tmp_path / "fits"
    args = ["decay", str(store), "--out", str(out), "--cells", str(table),
            "--noise-from", "given", "--noise-sd", "0.001", "--bootstrap", "20",
            "--path-start", "2", "--path-length", "8", "--path-step", "1"]
    for d in DIRECTIONS:
        args += ["--direction", *map(str, d)]
    assert main([*args, *extra]) == 0
    return out


@pytest.fixture
def fitted(tmp_path):
    return _run(tmp_path, "--neighbours", "none")


def test_neighbours_subtracted_leave_each_cells_own_field(tmp_path):
    # The fields are of the model's form, so the fitted neighbours' fields are theirs and
    # each profile is the cell's own field, amplitude (2/r)^n, and its n is its own power.
    out = _run(tmp_path)
    fits = pd.read_csv(out / "fits.csv", dtype={"cell": str}).set_index("cell")
    every = pd.read_csv(out / "profiles.csv", dtype={"cell": str, "path": str})
    for label, (_, amp, n) in CELLS.items():
        mean = every[(every["cell"] == label) & (every["path"] == "mean")]
        np.testing.assert_allclose(mean["r_um"], R_UM)
        np.testing.assert_allclose(mean["u_um"], np.mean(TIMES) * 0.1 * amp
                                   * (2.0 / R_UM) ** n, rtol=1e-4)
        assert fits.loc[label, "n"] == pytest.approx(n, abs=1e-4)
    # The fields are exactly the model's: every replicate of the joint fit finds the same
    # fields, so the neighbours add next to nothing to n's interval, and every fit is ok.
    summary = json.loads((out / "summary.json").read_text())
    cells = summary["neighbours"]["cells"]
    assert set(cells) == set(CELLS)
    assert max(c["n_sd"] for c in cells.values()) <= 1e-3
    assert fits["ok"].all()


def test_the_neighbours_sd_does_not_depend_on_the_drift(tmp_path):
    # The same noisy fields, once without and once with a stage drift of several µm per
    # time point: the drift is fitted and removed, the replicates of the joint fit replace
    # it by their own, so the neighbours' part of n's interval is the same (a replicate
    # made on the drift-free fields once put the whole drift back, and shrank it tenfold).
    sds = []
    for name, drift in (("still", (0.0, 0.0, 0.0)), ("drifting", (2.0, -3.0, 4.0))):
        out = _run(tmp_path / name, noise_sd=0.003, drift=drift)
        cells = json.loads((out / "summary.json").read_text())["neighbours"]["cells"]
        sds.append(np.array([cells[label]["n_sd"] for label in CELLS]))
    assert np.all(sds[0] > 0)
    np.testing.assert_allclose(sds[1], sds[0], rtol=0.05)


def test_three_cells_in_one_call(fitted):
    fits = pd.read_csv(fitted / "fits.csv", dtype={"cell": str})
    assert list(fits["cell"]) == list(CELLS)
    # Each cell's paths also carry its neighbours' fields (--neighbours none). Their share of
    # the cell's u(r), from the formula: the others' field along the paths over the
    # superposed profile, summed over r. Above 5 % the cell is refused and says so.
    summary = json.loads((fitted / "summary.json").read_text())
    for row in fits.itertuples():
        centre = np.array(CELLS[row.cell][0])
        others = []
        for d in DIRECTIONS:
            pts = centre[:, None] + np.array(d, dtype=float)[:, None] * R_UM[None]
            v = _base_field(*pts) - _one_field(row.cell, *pts)
            others.append(np.abs(np.sum(v * np.array(d, dtype=float)[:, None], axis=0)))
        share = (np.mean(TIMES) * 0.1 * np.mean(others, axis=0)).sum() / _expected_profile(
            row.cell).sum()
        assert summary["neighbours"]["cells"][row.cell]["share"] == pytest.approx(share,
                                                                                  rel=0.02)
        assert share > 0.05 and not row.ok
        assert "and are not subtracted (--neighbours none)" in row.reason
    assert (fitted / "decay.png").read_bytes()[:4] == b"\x89PNG"
    assert (fitted / "field.png").exists()
    summary = json.loads((fitted / "summary.json").read_text())
    assert summary["cells"] == list(CELLS)
    paths = json.loads((fitted / "paths.json").read_text())
    for label, (centre, _, _) in CELLS.items():
        assert (fitted / "cells" / label / "field.png").exists()
        assert (fitted / "cells" / label / "decay.png").read_bytes()[:4] == b"\x89PNG"
        np.testing.assert_allclose(paths[label]["centre_um"], centre)


def test_each_cell_gets_its_own_profile_and_fit(fitted):
    fits = pd.read_csv(fitted / "fits.csv", dtype={"cell": str}).set_index("cell")
    every = pd.read_csv(fitted / "profiles.csv", dtype={"cell": str, "path": str})
    for label in CELLS:
        own = pd.read_csv(fitted / "cells" / label / "profiles.csv",
                          dtype={"cell": str, "path": str})
        # The per-cell file is exactly that cell's rows of the run's profiles.csv.
        pd.testing.assert_frame_equal(
            own, every[every["cell"] == label].reset_index(drop=True))
        mean = own[own["path"] == "mean"]
        # Samples at grid points: the averaged |u| is the formula's to float32 round-off.
        np.testing.assert_allclose(mean["r_um"], R_UM)
        np.testing.assert_allclose(mean["u_um"], _expected_profile(label), rtol=1e-5)
        # The log fit is least squares of ln u on ln r over the used points: a straight
        # line through them, computed here with numpy, gives the same n (both files hold
        # six significant digits, hence 1e-5 relative).
        used = mean[mean["used"]]
        assert len(used) == len(R_UM)
        slope = np.polyfit(np.log(used["r_um"]), np.log(used["u_um"]), 1)[0]
        assert fits.loc[label, "n"] == pytest.approx(-slope, rel=1e-5)
    # The neighbours' fields make each cell's n differ from its own power, but the three
    # cells keep the order of their powers (0.5 < 0.8 < 1.0): the profiles are not mixed up.
    assert fits.loc["c1", "n"] < fits.loc["c3", "n"] < fits.loc["c2", "n"]
