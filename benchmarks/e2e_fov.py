"""Fields of view with several cells, through the command line with its defaults only.

Each case is a synthetic confocal time lapse (`dvcpipe.synthetic`: a fibre network imaged
with a PSF of (1.2, 0.6, 0.6) µm SD and 200 photons, and a cell channel) holding 2 to 4
cells (and, as the baseline, one) of radius 6 µm in the mid-z plane, 40 to 120 µm apart,
each contracting with its own ``-u0 (a/r)^n r_hat`` (n drawn from {0.3, 0.5, 0.8, 1.2}; u0
0.5, 1.0, 1.5 µm at the three time points). The fields add, and the stage drifts by a fixed
vector per time point (its length 0, 1.5 or 3 µm, a random direction): the fibres at time
point t are moved by the summed field plus t times the drift, then imaged with fresh noise.
The commands are exactly a new user's:

    dvcpipe correlate t0.tif t1.tif t2.tif t3.tif --channel 0 --cell-channel 1 --out run.zarr
    dvcpipe decay run.zarr --out fits

Every row of ``fits.csv`` is matched to the true cell whose centre is nearest its
``z_um, y_um, x_um`` (within one radius; a fit that matches no cell, or a cell that no row
matches, is counted). Per cell the table gives the bias of n, whether the 95 % interval
covers the truth, refusals and fits that are wrong but marked ok.

    python benchmarks/e2e_fov.py [--seeds 3] [--jobs 2] [--voxels iso aniso]
                                 [--layouts pair60 ...] [--drifts 0 1.5 3]

Writes ``benchmarks/results/e2e_fov/runs.csv`` (one row per cell and run, with its n before
the transfer calibration, ``n_uncalibrated``, and the neighbours' SD and share; a rerun keeps
the finished runs), ``summary.csv`` (per layout and voxel size) and prints both.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import io
import json
import multiprocessing
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

OUT = Path(__file__).resolve().parent / "results" / "e2e_fov"
RADIUS_UM = 6.0
U0_UM = (0.5, 1.0, 1.5)
POWERS = (0.3, 0.5, 0.8, 1.2)
PSF_UM = (1.2, 0.6, 0.6)
VOXELS = {"iso": (1.0, 1.0, 1.0), "aniso": (1.0, 0.4, 0.4)}
# name: (in-plane offsets of the cells from the volume's middle (y, x) µm, extent z y x µm)
LAYOUTS = {
    # One cell: the baseline of the same scenes, powers and drifts without neighbours.
    "single": ([(0.0, 0.0)], (40.0, 90.0, 90.0)),
    "pair40": ([(0.0, -20.0), (0.0, 20.0)], (40.0, 90.0, 130.0)),
    "pair60": ([(0.0, -30.0), (0.0, 30.0)], (40.0, 90.0, 150.0)),
    "pair120": ([(0.0, -60.0), (0.0, 60.0)], (40.0, 90.0, 210.0)),
    "row3_50": ([(0.0, -50.0), (0.0, 0.0), (0.0, 50.0)], (40.0, 90.0, 190.0)),
    "square4_70": ([(-35.0, -35.0), (-35.0, 35.0), (35.0, -35.0), (35.0, 35.0)],
                   (40.0, 160.0, 160.0)),
}
# The anisotropic voxels hold 6x as many voxels per µm³: their layouts stay small.
ANISO_LAYOUTS = ("single", "pair40", "pair60")


def case_truth(layout: str, voxels: str, drift_um: float, seed: int) -> dict:
    """Centres (µm), powers and the drift per time point of one case."""
    offsets, extent = LAYOUTS[layout]
    vs = VOXELS[voxels]
    shape = [round(e / v) for e, v in zip(extent, vs, strict=True)]
    mid = [(s - 1) * v / 2 for s, v in zip(shape, vs, strict=True)]
    rng = np.random.default_rng(1000 + seed)
    powers = [float(p) for p in rng.choice(POWERS, size=len(offsets), replace=True)]
    direction = rng.normal(size=3)
    drift = drift_um * direction / np.linalg.norm(direction)
    centres = [(mid[0], mid[1] + dy, mid[2] + dx) for dy, dx in offsets]
    return {"shape": shape, "voxel_size": list(vs), "centres": centres, "powers": powers,
            "drift_um": drift.tolist()}


def write_case(directory: Path, truth: dict, seed: int) -> list[str]:
    """The stacks (reference first), two channels each: matrix and cells."""
    import tifffile

    from dvcpipe import synthetic as sy

    shape, vs = truth["shape"], truth["voxel_size"]
    directory.mkdir(parents=True, exist_ok=True)
    fibres = sy.fibre_network(shape, vs, density=0.05, seed=seed)
    files = []
    for t, u0 in enumerate((0.0, *U0_UM)):
        parts = [sy.contracting_cell(c, RADIUS_UM, u0, n)
                 for c, n in zip(truth["centres"], truth["powers"], strict=True)]
        shift = t * np.asarray(truth["drift_um"])

        def field(z, y, x, parts=parts, shift=shift):
            total = [np.sum(c, axis=0) for c in zip(*(p(z, y, x) for p in parts),
                                                    strict=True)]
            return tuple(total[i] + shift[i] for i in range(3))

        gel = sy.render(fibres, shape, vs, displacement=field if t else None,
                        psf_sigma_um=PSF_UM, photons=200.0, seed=seed * 1000 + 10 * t + 1)
        cells = sum(sy.render_cell(shape, vs, np.asarray(c) + shift, RADIUS_UM - u0,
                                   psf_sigma_um=PSF_UM, photons=200.0,
                                   seed=seed * 1000 + 10 * t + 2 + k)
                    for k, c in enumerate(truth["centres"]))
        path = directory / f"t{t}.tif"
        tifffile.imwrite(path, np.stack([gel, cells], axis=1).astype(np.float32),
                         imagej=True, resolution=(1.0 / vs[2], 1.0 / vs[1]),
                         metadata={"axes": "ZCYX", "spacing": vs[0], "unit": "um"})
        files.append(str(path))
    return files


def run_case(case: dict) -> list[dict]:
    """Correlate and fit one case with the defaults; one row per true cell."""
    from dvcpipe.cli import main

    truth = case_truth(case["layout"], case["voxels"], case["drift"], case["seed"])
    base = {k: case[k] for k in ("layout", "voxels", "drift", "seed")}
    log = io.StringIO()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        files = write_case(work / "stacks", truth, case["seed"])
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
            status = main(["correlate", *files, "--channel", "0", "--cell-channel", "1",
                           "--out", str(work / "run.zarr"), "--no-progress",
                           "--workers", "1"])
            t1 = time.perf_counter()
            if status == 0:
                status = main(["decay", str(work / "run.zarr"), "--out", str(work / "fits")])
        t2 = time.perf_counter()
        if status != 0:
            return [{**base, "cell": k, "n_true": n, "status": "error",
                     "error": log.getvalue()[-300:]}
                    for k, n in enumerate(truth["powers"])]
        fits = pd.read_csv(work / "fits" / "fits.csv", dtype={"cell": str, "reason": str})
        summary = json.loads((work / "fits" / "summary.json").read_text())
    # n before the transfer calibration: which step moved a fit away from the truth.
    powers = summary.get("transfer", {}).get("powers") or [{}]
    centres = np.asarray(truth["centres"])
    found = fits[["z_um", "y_um", "x_um"]].to_numpy(dtype=float)
    rows, matched = [], set()
    for k, (c, n) in enumerate(zip(centres, truth["powers"], strict=True)):
        d = np.linalg.norm(found - c, axis=1) if len(found) else np.array([])
        j = int(np.argmin(d)) if len(d) else -1
        row = {**base, "cell": k, "n_true": n, "correlate_s": t1 - t0, "decay_s": t2 - t1,
               "cells_found": len(fits)}
        if j < 0 or d[j] > RADIUS_UM:
            rows.append({**row, "status": "not found"})
            continue
        matched.add(j)
        f = fits.iloc[j]
        covered = bool(f["n_ci_low"] <= n <= f["n_ci_high"])
        verdict = ("refused" if not f["ok"] else "right" if covered
                   else "wrong, marked ok")
        rows.append({**row, "status": "ok", "label": f["cell"], "n": f["n"],
                     "n_ci_low": f["n_ci_low"], "n_ci_high": f["n_ci_high"],
                     "covered": covered, "ok": bool(f["ok"]), "verdict": verdict,
                     "centre_error_um": float(d[j]),
                     "n_uncalibrated": powers[0].get(str(f["cell"]), np.nan),
                     "n_neighbour_sd": f.get("n_neighbour_sd", np.nan),
                     "neighbour_share": f.get("neighbour_share", np.nan),
                     "reason": "" if pd.isna(f["reason"]) else f["reason"]})
    for row in rows:
        row["extra_fits"] = len(fits) - len(matched)
    return rows


def summarise(runs: pd.DataFrame) -> pd.DataFrame:
    """Per layout and voxel size: bias, coverage, refusals and wrong-and-ok over cells."""
    out = []
    for (layout, voxels), g in runs.groupby(["layout", "voxels"], sort=False):
        fitted = g[g["status"] == "ok"]
        ok = fitted[fitted["ok"].astype(bool)]
        err = fitted["n"] - fitted["n_true"]
        out.append({
            "layout": layout, "voxels": voxels, "cells": len(g),
            "runs": g[["drift", "seed"]].drop_duplicates().shape[0],
            "not_found": int((g["status"] == "not found").sum()),
            "errors": int((g["status"] == "error").sum()),
            "bias": float(err.mean()) if len(err) else np.nan,
            "max_abs_err": float(err.abs().max()) if len(err) else np.nan,
            "max_abs_err_ok": float((ok["n"] - ok["n_true"]).abs().max()) if len(ok)
            else np.nan,
            "coverage": float(fitted["covered"].mean()) if len(fitted) else np.nan,
            "refused": int((~fitted["ok"].astype(bool)).sum()),
            "wrong_and_ok": int((fitted["verdict"] == "wrong, marked ok").sum()),
            "extra_fits": int(g.groupby(["drift", "seed"])["extra_fits"].first().sum()),
            "time_s": float((g["correlate_s"] + g["decay_s"]).mean()),
        })
    return pd.DataFrame(out)


def _write(df: pd.DataFrame, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".csv.tmp")
    df.to_csv(tmp, index=False, float_format="%.4g")
    tmp.replace(path)


def _one(case: dict) -> list[dict]:
    # One thread per worker process: the cases run side by side.
    import os

    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    return run_case(case)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--voxels", nargs="+", default=list(VOXELS), choices=list(VOXELS))
    ap.add_argument("--layouts", nargs="+", default=list(LAYOUTS), choices=list(LAYOUTS))
    ap.add_argument("--drifts", type=float, nargs="+", default=[0.0, 1.5, 3.0])
    args = ap.parse_args()
    runs_path = OUT / "runs.csv"
    done = pd.read_csv(runs_path) if runs_path.exists() else pd.DataFrame()
    key = ["layout", "voxels", "drift", "seed"]
    finished = (set(map(tuple, done[key].astype(str).to_numpy())) if len(done) else set())
    cases = []
    for voxels in args.voxels:
        for layout in args.layouts:
            if voxels == "aniso" and layout not in ANISO_LAYOUTS:
                continue
            for seed in range(args.seeds):
                # Each seed takes one drift in turn: drift and seed both vary, runs stay few.
                drift = args.drifts[seed % len(args.drifts)]
                case = {"layout": layout, "voxels": voxels, "drift": drift, "seed": seed}
                if tuple(str(case[k]) for k in key) not in finished:
                    cases.append(case)
    print(f"{len(cases)} run(s) to do, {len(finished)} kept", flush=True)
    rows = done.to_dict("records")
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(args.jobs, mp_context=ctx) as pool:
        futures = {pool.submit(_one, c): c for c in cases}
        for fut in cf.as_completed(futures):
            c = futures[fut]
            new = fut.result()
            rows += new
            _write(pd.DataFrame(rows), runs_path)
            print(json.dumps(c), " ".join(
                f"{r.get('n', float('nan')):.3f}/{r['n_true']}"
                f"{'' if r.get('ok', False) else '(refused)'}" for r in new), flush=True)
    runs = pd.DataFrame(rows)
    summary = summarise(runs)
    _write(summary, OUT / "summary.csv")
    with pd.option_context("display.width", 220, "display.max_colwidth", 80):
        print(summary.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        bad = runs[runs.get("verdict", pd.Series(dtype=str)) != "right"]
        if len(bad):
            print(bad.reindex(columns=[*key, "cell", "n_true", "n", "n_ci_low", "n_ci_high",
                                       "verdict", "status", "reason"]).to_string(index=False))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
