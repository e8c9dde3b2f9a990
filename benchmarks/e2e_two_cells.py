"""Two contracting cells in one field of view, through the command line with its defaults.

Each series is a synthetic confocal time lapse (`dvcpipe.synthetic`: a fibre network imaged
with a PSF of (1.2, 0.6, 0.6) µm sd and 200 photons, a cell channel) of 40 x 100 x 200
voxels of 1 µm, with two cells of radius 6 µm whose fields ``-u0 (a/r)^n r_hat`` add (u0
0.8, 1.6, 2.4 µm at the three time points). The fibres are moved by the summed field, then
imaged with fresh noise. ``dvcpipe correlate`` runs with only the files and the channels;
``dvcpipe decay --cells cells.csv`` lists both cells, once with the other cell's fitted field
subtracted (the default, ``--neighbours subtract``) and once as measured
(``--neighbours none``). Each fit is reported as right (ok, interval holding the truth),
refused (with its reason), or wrong and marked ok.

    python benchmarks/e2e_two_cells.py [--separations 60 120] [--seed 0]

Writes ``benchmarks/results/e2e_two_cells.csv`` and prints the table.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

OUT = Path(__file__).resolve().parent / "results" / "e2e_two_cells.csv"
SHAPE = (40, 100, 200)
VOXEL = (1.0, 1.0, 1.0)
PSF = (1.2, 0.6, 0.6)
RADIUS = 6.0
U0 = (0.8, 1.6, 2.4)


def write_two_cell_series(directory: Path, separation: float, powers, seed: int):
    """The stacks (reference first) and the cells' table; returns (files, centres)."""
    import tifffile

    from dvcpipe import synthetic as sy

    (directory / "stacks").mkdir(parents=True, exist_ok=True)
    mid = [(s - 1) * v / 2 for s, v in zip(SHAPE, VOXEL, strict=True)]
    centres = [(mid[0], mid[1], mid[2] + side * separation / 2) for side in (-1, 1)]
    fibres = sy.fibre_network(SHAPE, VOXEL, density=0.05, seed=seed,
                              exclude=(centres[0], RADIUS))
    files = []
    for t, u0 in enumerate((0.0, *U0)):
        parts = [sy.contracting_cell(c, RADIUS, u0, n) for c, n in zip(centres, powers,
                                                                         strict=True)]

        def field(z, y, x, parts=parts):
            return tuple(np.sum(c, axis=0) for c in zip(*(p(z, y, x) for p in parts),
                                                         strict=True))

        gel = sy.render(fibres, SHAPE, VOXEL, displacement=field if u0 else None,
                        psf_sigma_um=PSF, photons=200.0, seed=seed * 1000 + 10 * t + 1)
        cell = sum(sy.render_cell(SHAPE, VOXEL, c, RADIUS - u0, psf_sigma_um=PSF,
                                  photons=200.0, seed=seed * 1000 + 10 * t + 2 + k)
                   for k, c in enumerate(centres))
        path = directory / "stacks" / f"t{t}.tif"
        tifffile.imwrite(path, np.stack([gel, cell], axis=1).astype(np.float32),
                         imagej=True, resolution=(1.0 / VOXEL[2], 1.0 / VOXEL[1]),
                         metadata={"axes": "ZCYX", "spacing": VOXEL[0], "unit": "um"})
        files.append(str(path))
    pd.DataFrame({"label": ["1", "2"], "z": [c[0] for c in centres],
                  "y": [c[1] for c in centres], "x": [c[2] for c in centres],
                  "radius": [RADIUS, RADIUS]}).to_csv(directory / "cells.csv", index=False)
    return files, centres


def run_case(work: Path, separation: float, powers, seed: int) -> list[dict]:
    from dvcpipe.cli import main

    files, _ = write_two_cell_series(work, separation, powers, seed)
    log = io.StringIO()
    rows = []
    with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        if main(["correlate", *files, "--channel", "0", "--cell-channel", "1",
                 "--out", str(work / "run.zarr"), "--no-progress", "--workers", "1"]):
            raise RuntimeError(log.getvalue()[-2000:])
        for method in ("subtract", "none"):
            out = work / f"fits_{method}"
            if main(["decay", str(work / "run.zarr"), "--cells", str(work / "cells.csv"),
                     "--out", str(out), "--neighbours", method]):
                raise RuntimeError(log.getvalue()[-2000:])
            fits = pd.read_csv(out / "fits.csv", dtype={"cell": str})
            for (_, f), truth in zip(fits.iterrows(), powers, strict=True):
                covered = bool(f["n_ci_low"] <= truth <= f["n_ci_high"])
                verdict = ("refused" if not f["ok"] else "right" if covered
                           else "wrong, marked ok")
                rows.append({"separation_um": separation, "seed": seed,
                             "neighbours": method, "cell": f["cell"], "n_true": truth,
                             "n": f["n"], "n_ci_low": f["n_ci_low"],
                             "n_ci_high": f["n_ci_high"], "ok": bool(f["ok"]),
                             "verdict": verdict, "reason": f["reason"]})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--separations", type=float, nargs="+", default=[60.0, 120.0])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rows = []
    for sep in args.separations:
        for powers in ((0.5, 0.5), (0.5, 1.0)):
            with tempfile.TemporaryDirectory() as tmp:
                rows += run_case(Path(tmp), sep, powers, args.seed)
    df = pd.DataFrame(rows)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    tmp = OUT.with_suffix(".csv.tmp")
    df.to_csv(tmp, index=False, float_format="%.4g")
    tmp.replace(OUT)
    with pd.option_context("display.width", 200, "display.max_colwidth", 60):
        print(df.drop(columns=["seed"]).to_string(index=False, float_format=lambda v:
                                                   f"{v:.3f}"))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
