"""Calibration of the per-point standard deviation `dvcpipe.dvc.correlate` predicts (``sd``).

Synthetic fibre volumes (48 x 96 x 96 voxels of (1.0, 0.5, 0.5) µm, PSF sd (1.5, 0.5, 0.5)
µm, fibre density 0.05; Poisson noise at ``photons`` per fibre peak plus read noise 2),
each imaged with fresh noise in both volumes for every noise seed, under two fields: a
sub-voxel translation and an affine one (a translation plus strains and shears of
about 1 %). Windows of 12, 16 and 24 voxels per axis on a spacing of half a window,
`balanced` otherwise. Per window, photon count, field and axis, over the valid grid points
of every realisation: the standard deviation of error / sd (about its mean), the median
predicted sd and the RMS error, both in voxels of that axis.

The factor (`dvcpipe.dvc.noise.RESIDUAL_FACTOR`) is chosen on a calibration set (fibre networks
0 and 1, noise seeds 100-102) as the midpoint of the smallest and largest ratio of the
measured error to the bound, which makes the largest deviation from 1 as small as it can
be; it is checked on a separate set (networks 10 and 11, noise seeds 200-202). The factor
that would put the most calibration cells within 10 % of 1 is printed for comparison. The table
uses the factor the package ships; ``chosen_factor`` is what this run measured.

    python benchmarks/dvc_uncertainty.py          # about 7 minutes on 2 busy cores

Writes ``results.csv`` (one row per set, field, window, photons and axis) to ``--out``
(default benchmarks/results/dvc_uncertainty/).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from dvcpipe import synthetic as sy
from dvcpipe.atomic import atomic_path
from dvcpipe.dvc import correlate
from dvcpipe.dvc.noise import RESIDUAL_FACTOR

SHAPE = (48, 96, 96)
VOXEL = np.array([1.0, 0.5, 0.5])
PSF = (1.5, 0.5, 0.5)
READ_NOISE = 2.0
WINDOWS = (12, 16, 24)
PHOTONS = (50.0, 200.0, 1000.0)
SETS = {"calibration": ((0, 1), (100, 101, 102)), "check": ((10, 11), (200, 201, 202))}
SHIFT_UM = np.array([0.3, -0.45, 0.6])  # (0.3, -0.9, 1.2) voxels
# Rows uz, uy, ux; columns z, y, x: strains and shears of about 1 %.
GRADIENT = np.array([[0.010, 0.004, 0.0], [0.0, -0.008, 0.005], [0.003, 0.0, 0.012]])
CENTRE_UM = np.asarray(SHAPE) * VOXEL / 2.0


def _fields():
    shift = sy.translation(SHIFT_UM)
    strain = sy.uniform_strain(GRADIENT, CENTRE_UM)

    def affine(z, y, x):
        return tuple(a + b for a, b in zip(shift(z, y, x), strain(z, y, x), strict=True))

    def truth_affine(points):
        return SHIFT_UM[:, None] + GRADIENT @ (points - CENTRE_UM[:, None])

    def truth_shift(points):
        return np.broadcast_to(SHIFT_UM[:, None], points.shape)

    return {"translation": (shift, truth_shift), "affine": (affine, truth_affine)}


def _run_set(networks, noise_seeds) -> list[dict]:
    """Errors and predicted SDs (voxels) per field, window, photon count and axis."""
    fields = _fields()
    pooled: dict[tuple, dict[str, list]] = {}
    for net in networks:
        fib = sy.fibre_network(SHAPE, VOXEL, seed=net)
        for photons in PHOTONS:
            for seed in noise_seeds:
                ref = sy.render(fib, SHAPE, VOXEL, psf_sigma_um=PSF, photons=photons,
                                read_noise=READ_NOISE, seed=seed)
                for fname, (disp, truth) in fields.items():
                    dfm = sy.render(fib, SHAPE, VOXEL, psf_sigma_um=PSF, photons=photons,
                                    read_noise=READ_NOISE, seed=seed + 1000,
                                    displacement=disp)
                    for w in WINDOWS:
                        res = correlate(ref, dfm, voxel_size=VOXEL, settings="balanced",
                                        window=w, spacing=w // 2)
                        z, y, x = np.meshgrid(*res.grid, indexing="ij")
                        pts = np.stack([z.ravel(), y.ravel(), x.ravel()])
                        err = (res.u.reshape(3, -1) - truth(pts)) / VOXEL[:, None]
                        sd = res.sd.reshape(3, -1) / VOXEL[:, None]
                        ok = res.valid.ravel()
                        cell = pooled.setdefault((fname, w, photons),
                                                 {"err": [], "sd": [], "t": []})
                        cell["err"].append(err[:, ok])
                        cell["sd"].append(sd[:, ok])
                        cell["t"].append(res.info["timings"]["sd_s"]
                                         / res.info["timings"]["total_s"])
    rows = []
    for (fname, w, photons), cell in pooled.items():
        err = np.concatenate(cell["err"], axis=1)
        sd = np.concatenate(cell["sd"], axis=1)
        for a, axis in enumerate("zyx"):
            ratio = err[a] / sd[a]
            rows.append({"field": fname, "window": w, "photons": photons, "axis": axis,
                         "n": int(ratio.size), "sd_of_ratio": float(np.std(ratio)),
                         "mean_ratio": float(np.mean(ratio)),
                         "median_sd_vox": float(np.median(sd[a])),
                         "rms_error_vox": float(np.sqrt(np.mean(err[a] ** 2))),
                         "sd_time_fraction": float(np.mean(cell["t"]))})
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / "dvc_uncertainty")
    args = ap.parse_args()
    t0 = time.perf_counter()
    frames = []
    for name, (networks, seeds) in SETS.items():
        df = pd.DataFrame(_run_set(networks, seeds))
        df.insert(0, "set", name)
        frames.append(df)
    table = pd.concat(frames, ignore_index=True)
    cal = table[table["set"] == "calibration"]
    # The ratio of the error to the bound alone (factor 1) on the calibration set.
    raw = cal["sd_of_ratio"].to_numpy() * RESIDUAL_FACTOR
    chosen = float((raw.min() + raw.max()) / 2.0)
    # The factor that puts the most calibration cells within 10 %, for comparison.
    trial = np.linspace(raw.min(), raw.max(), 2001)
    count = [int(np.sum(np.abs(raw / f - 1.0) <= 0.1)) for f in trial]
    most = float(np.median(trial[np.asarray(count) == max(count)]))
    table["chosen_factor"] = chosen
    table["shipped_factor"] = RESIDUAL_FACTOR
    args.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out / "results.csv") as tmp:
        table.to_csv(tmp, index=False, float_format="%.5g")
    pd.set_option("display.width", 160)
    print(table.drop(columns=["chosen_factor", "shipped_factor"]).to_string(
        index=False, float_format=lambda v: f"{v:.4g}"))
    for name, df in table.groupby("set"):
        dev = np.abs(df["sd_of_ratio"] - 1.0)
        print(f"{name}: SD of error/sd in [{df['sd_of_ratio'].min():.3f}, "
              f"{df['sd_of_ratio'].max():.3f}], {int(np.sum(dev <= 0.1))} of {len(df)} "
              f"within 10 % of 1 (shipped factor {RESIDUAL_FACTOR})")
    print(f"factor with the most calibration cells within 10 %: {most:.3f} ({max(count)} of "
          f"{len(raw)})")
    print(f"factor chosen on the calibration set: {chosen:.3f}; sd time / total "
          f"{table['sd_time_fraction'].mean():.4f}; {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
