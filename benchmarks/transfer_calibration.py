"""What the correlation does to a cell's radial field, and the transfer calibration's fix.

A known field u = -u0 (a/r)^n r_hat (a = 6 µm, u0 = 1.5 µm, n = 0.5) moves the fibres of a
40 x 100 x 100 µm network of 1 µm voxels (200 photons); the pair is correlated with a
12-voxel window on a 6-voxel grid, the cell masked. Three rows per PSF sampling, each the
median over grid points near the cell's mid-plane of |u| measured / |u| true at radius r:

- ``exact warp``: 1 + the radial increment the engine measures when both volumes are warped
  by the true field itself (midpoint form) — the measurement's own bias, without the grid;
- ``measured``: the engine's result;
- ``corrected``: divided by the transfer that `dvcpipe.workflow.transfer` measures (the
  reference's content moved by -u/2 and +u/2 of the model field, `calibration_pair`,
  correlated with the same settings), here with the true model, at grid points.

    python benchmarks/transfer_calibration.py

Writes ``benchmarks/results/transfer_calibration.csv``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from dvcpipe import synthetic
from dvcpipe.dvc import correlate
from dvcpipe.dvc import fft as _fft
from dvcpipe.dvc import subpixel as _subpixel
from dvcpipe.dvc import warp as _warp
from dvcpipe.dvc.grid import make_grid
from dvcpipe.workflow.transfer import CellModel, _half_way_source, calibration_pair

OUT = Path(__file__).resolve().parent / "results" / "transfer_calibration.csv"
SHAPE, VS = (40, 100, 100), (1.0, 1.0, 1.0)
A_CELL, U0, N = 6.0, 1.5, 0.5
WINDOW, SPACING = 12, 6
RADII = (12, 15, 18, 21, 24, 30, 36, 42)


def _shells(grid_um, values, truth, centre, valid=None):
    g = np.stack(np.meshgrid(*grid_um, indexing="ij"))
    r = np.linalg.norm(g - centre.reshape(3, 1, 1, 1), axis=0)
    mid = np.abs(g[0] - centre[0]) < SPACING
    out = []
    for r0 in RADII:
        sel = (np.abs(r - r0) < SPACING / 2) & mid
        if valid is not None:
            sel &= valid
        out.append(float(np.median(values[sel] / truth[sel])))
    return out


def _exact_warp_ratio(ref, dfm, field, centre):
    """1 + the radial increment measured with both volumes warped by the true field."""
    x = np.indices(SHAPE, dtype=np.float64)
    X = x.copy()
    for _ in range(30):                 # the midpoint form: u_mid(x) = u(X), x = X + u/2
        X = x - 0.5 * np.stack(field(*X))
    dense = np.stack(field(*X)).astype(np.float32)
    a = _warp.warp(_warp.prefilter(ref, 5), dense, -0.5, interpolation="quintic")
    b = _warp.warp(_warp.prefilter(dfm, 5), dense, 0.5, interpolation="quintic")
    grid = make_grid(SHAPE, (WINDOW,) * 3, (SPACING,) * 3)
    res = _fft.zncc_peaks(a, b, grid.all_starts(), grid.window, max_lag=[2, 2, 2])
    offset, _ok = _subpixel.subvoxel(res.neighbourhood, "gaussian")
    du = (res.lag + offset).T.reshape(3, *grid.shape)
    g = np.stack(np.meshgrid(*grid.centres, indexing="ij"))
    d = g - centre.reshape(3, 1, 1, 1)
    rhat = d / np.maximum(np.linalg.norm(d, axis=0), 1e-9)
    true = np.stack(field(*g))
    mag = np.linalg.norm(true, axis=0)
    # The true field points inward: an inward increment (negative radial) means "more".
    return _shells(grid.centres, mag - np.sum(du * rhat, axis=0), mag, centre)


def run_case(psf: float) -> list[dict]:
    centre = np.array([(s - 1) * d / 2 for s, d in zip(SHAPE, VS, strict=True)])
    fib = synthetic.fibre_network(SHAPE, VS, density=0.05, seed=0,
                                  exclude=(tuple(centre), A_CELL))
    field = synthetic.contracting_cell(centre, A_CELL, U0, N)
    ref = synthetic.render(fib, SHAPE, VS, psf_sigma_um=psf, photons=200, seed=1)
    dfm = synthetic.render(fib, SHAPE, VS, psf_sigma_um=psf, photons=200, seed=2,
                           displacement=field)
    z, y, x = np.indices(SHAPE)
    mask = ((z - centre[0]) ** 2 + (y - centre[1]) ** 2 + (x - centre[2]) ** 2) < A_CELL ** 2
    kw = dict(voxel_size=VS, window=WINDOW, spacing=SPACING, mask=mask)
    measured = correlate(ref, dfm, **kw)
    model = CellModel(tuple(centre), A_CELL, U0 * A_CELL ** N, N, -1.0)
    calibration = correlate(*calibration_pair(ref, [model], VS), **kw)
    g = np.stack(np.meshgrid(*measured.grid, indexing="ij"))
    truth = np.linalg.norm(np.stack(field(*g)), axis=0)
    # The pair's displacement at a grid point of its first image is the model's half a
    # displacement further on.
    cal_truth = np.linalg.norm(np.stack(field(*_half_way_source([model], g))), axis=0)
    both = measured.valid & calibration.valid
    meas = np.linalg.norm(measured.u, axis=0)
    cal = np.linalg.norm(calibration.u, axis=0)
    rows = {
        "exact warp": _exact_warp_ratio(ref, dfm, field, centre),
        "measured": _shells(measured.grid, meas, truth, centre, both),
        "corrected": _shells(measured.grid,
                             meas * cal_truth / np.where(cal > 0, cal, np.nan),
                             truth, centre, both),
    }
    return [{"psf_vox_per_sd": psf, "row": k, **{f"r={r}": v for r, v in zip(RADII, vals,
                                                                          strict=True)}}
            for k, vals in rows.items()]


def main() -> None:
    table = pd.DataFrame([row for psf in (1.5, 0.6) for row in run_case(psf)])
    OUT.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(OUT, index=False, float_format="%.4f")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))


if __name__ == "__main__":
    main()
