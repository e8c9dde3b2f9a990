"""The decay power with stage drift, with and without its removal (`dvcpipe.workflow.drift`).

A synthetic series as in `e2e_accuracy.py` (40 x 100 x 100 µm of 1 µm voxels, a cell of
radius 6 µm contracting with u = u0 (a/r)^0.5, u0 = 0.5, 1, 1.5 µm, PSF sd 1 µm, 200
photons) gets a stage drift t·D at time point t: the fibres move by t·D on top of the cell's
field and the cell body by t·D. Each series is correlated once with the defaults and fitted
twice: ``dvcpipe decay`` (drift removed) and ``dvcpipe decay --drift none``.

    python benchmarks/drift_accuracy.py [--jobs 2]

Writes ``benchmarks/results/drift_accuracy.csv`` and prints the table.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import io
import json
import multiprocessing
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

OUT = Path(__file__).resolve().parent / "results" / "drift_accuracy.csv"
DRIFTS = ((0.0, 0.0, 0.0), (0.0, 0.05, 0.0), (0.05, 0.15, -0.1), (0.3, 0.8, -0.6))
SHAPE, VOXEL, RADIUS, U0, N, PSF, SEED = (40, 100, 100), (1.0, 1.0, 1.0), 6.0, \
    (0.5, 1.0, 1.5), 0.5, 1.0, 5


def write_drifting_series(directory: Path, drift_per_t) -> list[str]:
    """Two-channel ImageJ TIFFs of the series with the drift t·D at time point t."""
    import tifffile

    from dvcpipe import synthetic as sy

    directory.mkdir(parents=True, exist_ok=True)
    centre = tuple(float((s - 1) * d / 2.0) for s, d in zip(SHAPE, VOXEL, strict=True))
    fibres = sy.fibre_network(SHAPE, VOXEL, density=0.05, seed=SEED, exclude=(centre, RADIUS))
    files = []
    for t, u0 in enumerate((0.0, *U0)):
        shift = np.asarray(drift_per_t, dtype=np.float64) * t
        cell = sy.contracting_cell(centre, RADIUS, u0, N) if u0 else None

        def field(z, y, x, cell=cell, shift=shift):
            # Material at X goes to X + D + c(X): the stage moves everything by D.
            base = cell(z, y, x) if cell is not None else (np.zeros(np.broadcast(
                z, y, x).shape),) * 3
            return tuple(base[i] + shift[i] for i in range(3))

        gel = sy.render(fibres, SHAPE, VOXEL, displacement=field, psf_sigma_um=PSF,
                        photons=200.0, seed=SEED * 1000 + t)
        body = sy.render_cell(SHAPE, VOXEL, tuple(np.add(centre, shift)), RADIUS - u0,
                              psf_sigma_um=PSF, photons=200.0, seed=SEED * 1000 + 500 + t)
        path = directory / f"t{t}.tif"
        tifffile.imwrite(path, np.stack([gel, body], axis=1).astype(np.float32),
                         imagej=True, resolution=(1.0 / VOXEL[2], 1.0 / VOXEL[1]),
                         metadata={"axes": "ZCYX", "spacing": VOXEL[0], "unit": "um"})
        files.append(str(path))
    return files


def run_case(drift) -> list[dict]:
    """Correlate one drifting series; fit it with and without the drift's removal."""
    from dvcpipe.cli import main

    work = Path(tempfile.mkdtemp(prefix="drift-"))
    rows = []
    try:
        files = write_drifting_series(work, drift)
        log = io.StringIO()
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            if main(["correlate", *files, "--channel", "0", "--cell-channel", "1", "--out",
                     str(work / "run.zarr"), "--workers", "1", "--threads", "1",
                     "--no-progress"]):
                raise RuntimeError(log.getvalue().strip().splitlines()[-1])
            for method in ("fit", "none"):
                out = work / f"fits_{method}"
                status = main(["decay", str(work / "run.zarr"), "--out", str(out),
                               "--drift", method])
                row = {"drift_um_per_t": " ".join(f"{v:g}" for v in drift),
                       "removal": method, "n_true": N}
                if status == 0:
                    fit = pd.read_csv(out / "fits.csv").iloc[0]
                    summary = json.loads((out / "summary.json").read_text())
                    row.update(n=fit["n"], ci_low=fit["n_ci_low"], ci_high=fit["n_ci_high"],
                               ok=bool(fit["ok"]),
                               reason="" if fit["ok"] else fit["reason"])
                    if method == "fit":
                        est = np.array([summary["drift"]["times"][str(t)]["shift_um"]
                                        for t in (1, 2, 3)])
                        truth = np.outer([1, 2, 3], drift)
                        row["drift_error_um"] = float(np.max(np.abs(est - truth)))
                else:
                    row.update(ok=False, reason="decay refused")
                rows.append(row)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(args.jobs, mp_context=ctx) as ex:
        table = pd.DataFrame([r for rows in ex.map(run_case, DRIFTS) for r in rows])
    OUT.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(OUT, index=False, float_format="%.4f")
    with pd.option_context("display.width", 200, "display.max_colwidth", 50):
        print(table.to_string(index=False, float_format=lambda v: f"{v:.4f}"))


if __name__ == "__main__":
    main()
