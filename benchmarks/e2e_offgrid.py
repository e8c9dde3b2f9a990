"""The default pipeline on synthetic series off the e2e benchmark's grid: right, or refused.

`e2e_accuracy.py` measures bias and coverage on a fixed grid of cases. These twelve series
each change what that grid holds fixed (cell radius, volume shape, voxel size and
anisotropy, amplitude, number of time points, fibre density, PSF, photons), one seed each,
to check that the defaults give either a fit whose 95 % interval holds the truth or a
refusal with its reason, never a wrong number marked ok. Each runs through the command line
with nothing but the files and the channels, as a lab would:

    dvcpipe correlate t0.tif ... --channel 0 --cell-channel 1 --out run.zarr
    dvcpipe decay run.zarr --out fits

    python benchmarks/e2e_offgrid.py [--jobs 2] [--cases NAME ...]

Writes ``benchmarks/results/e2e_offgrid.csv`` and prints the table; a rerun replaces it.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import io
import multiprocessing
import shutil
import tempfile
import time
from pathlib import Path

import pandas as pd

OUT = Path(__file__).resolve().parent / "results" / "e2e_offgrid.csv"

#: name: shape (voxels), voxel size (µm), cell radius (µm), u0 per time point (µm), n,
#: fibre density, PSF sd (µm), photons, seed.
CASES = {
    "small cell, n 0.7": ((40, 100, 100), (1, 1, 1), 4.0, (0.4, 0.8, 1.2), 0.7, 0.05,
                          (1.0, 1.0, 1.0), 200, 11),
    "large cell": ((40, 100, 100), (1, 1, 1), 10.0, (0.5, 1.0, 1.5), 0.5, 0.05,
                   (1.0, 1.0, 1.0), 200, 12),
    "0.5 µm voxels, n 1": ((60, 160, 160), (0.5, 0.5, 0.5), 5.0, (0.3, 0.6, 0.9), 1.0, 0.05,
                           (0.6, 0.6, 0.6), 200, 13),
    "z 2.5 µm voxels": ((24, 128, 128), (2.5, 0.7, 0.7), 6.0, (0.5, 1.0, 1.5), 0.5, 0.05,
                        (1.5, 0.6, 0.6), 200, 14),
    "two time points, n 1.5": ((40, 100, 100), (1, 1, 1), 6.0, (0.8, 1.6), 1.5, 0.05,
                               (1.2, 1.2, 1.2), 200, 15),
    "small amplitude": ((40, 100, 100), (1, 1, 1), 6.0, (0.1, 0.2, 0.3), 0.5, 0.05,
                        (1.0, 1.0, 1.0), 200, 16),
    "large amplitude, n 0.3": ((40, 100, 100), (1, 1, 1), 6.0, (1.5, 3.0, 4.5), 0.3, 0.05,
                               (1.0, 1.0, 1.0), 200, 17),
    "sparse fibres": ((40, 100, 100), (1, 1, 1), 6.0, (0.5, 1.0, 1.5), 0.5, 0.02,
                      (1.0, 1.0, 1.0), 200, 18),
    "bright, n 1": ((40, 100, 100), (1, 1, 1), 6.0, (0.5, 1.0, 1.5), 1.0, 0.05,
                    (1.5, 1.5, 1.5), 3000, 19),
    "dim": ((40, 100, 100), (1, 1, 1), 6.0, (0.5, 1.0, 1.5), 0.5, 0.05, (1.0, 1.0, 1.0),
            20, 20),
    "flat slab": ((20, 140, 140), (1.5, 0.8, 0.8), 5.0, (0.5, 1.0, 1.5), 0.5, 0.05,
                  (1.2, 0.8, 0.8), 200, 21),
    "n 2, large amplitude": ((40, 100, 100), (1, 1, 1), 6.0, (1.0, 2.0, 3.0), 2.0, 0.05,
                             (1.0, 1.0, 1.0), 200, 22),
}


def run_case(name: str) -> dict:
    """Write one series, run correlate and decay with defaults, return the fit or refusal."""
    from dvcpipe.cli import main
    from dvcpipe.synthetic import write_series

    shape, vs, radius, u0, n, density, psf, photons, seed = CASES[name]
    work = Path(tempfile.mkdtemp(prefix="offgrid-"))
    row = {"case": name, "n_true": n}
    try:
        truth = write_series(work, shape=shape, voxel_size=vs, cell_radius_um=radius,
                             u0_um=u0, n=n, density=density, psf_sigma_um=psf,
                             photons=photons, repeat=False, seed=seed)
        stacks = [str(work / s) for s in truth["stacks"]]
        log = io.StringIO()
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            status = main(["correlate", *stacks, "--channel", "0", "--cell-channel", "1",
                           "--out", str(work / "run.zarr"), "--workers", "1", "--threads",
                           "1", "--no-progress"])
            t1 = time.perf_counter()
            if status == 0:
                status = main(["decay", str(work / "run.zarr"), "--out", str(work / "fits")])
        t2 = time.perf_counter()
        lines = log.getvalue().splitlines()
        row.update(correlate_s=round(t1 - t0, 1), decay_s=round(t2 - t1, 1),
                   window=next((ln.split("voxels (")[1].split(",")[0] for ln in lines
                                if ln.startswith("  window ")), ""),
                   capped=any("window capped at" in ln for ln in lines))
        if status == 0:
            fit = pd.read_csv(work / "fits" / "fits.csv").iloc[0]
            row.update(n_fit=fit["n"], ci_low=fit["n_ci_low"], ci_high=fit["n_ci_high"],
                       ok=bool(fit["ok"]), reason=fit["reason"] if not fit["ok"] else "",
                       covered=bool(fit["n_ci_low"] <= n <= fit["n_ci_high"]))
        else:
            row.update(ok=False, reason=next((ln for ln in reversed(lines) if "error" in ln),
                                             "failed"))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    args = ap.parse_args()
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(args.jobs, mp_context=ctx) as ex:
        rows = list(ex.map(run_case, args.cases))
    table = pd.DataFrame(rows)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(OUT, index=False, float_format="%.4f")
    with pd.option_context("display.width", 200, "display.max_colwidth", 60):
        print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    fitted = table[table["ok"].astype(bool)]
    wrong = fitted[~fitted["covered"].astype(bool)]
    print(f"{len(fitted)} of {len(table)} fitted ok, {int(fitted['covered'].sum())} of them "
          f"covering the truth; {len(table) - len(fitted)} refused; {len(wrong)} wrong and "
          "marked ok")


if __name__ == "__main__":
    main()
