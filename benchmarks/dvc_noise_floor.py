"""The random error of `dvcpipe.dvc.correlate` against three noise floors, on repeated noise.

The scene of ``dvc_accuracy.py`` (64x128x128 fibre volumes of (1.0, 0.5, 0.5) µm voxels,
PSF sd (1.5, 0.5, 0.5) µm, Poisson noise at 200 photons per fibre peak plus read noise 2)
under a sub-voxel translation, imaged ``--seeds`` times with fresh noise in both volumes.
Per axis and setting, over the points valid in every realisation:

* ``random``: the standard deviation of the error over the points of one realisation (what
  ``dvc_accuracy.py`` reports), averaged over the realisations;
* ``noise``: the part that changes with the noise, sqrt(mean over points of the variance
  across realisations); ``fixed`` = sqrt(random^2 - noise^2), the part that does not (the
  texture's own error pattern);
* three floors, each the RMS over the points of a per-subset value, in voxels:
  ``pan``, Pan's formula sqrt(2) sigma / (sqrt(N) g) with sigma^2 the subset's mean noise
  variance and g by central differences (the bound reported up to version 8cbb223; median
  over the points, as it was); ``crb``, the Cramér–Rao bound, 2 / sum(g^2 / sigma^2) with the
  exact derivative of the noise-free image and every voxel's own variance
  (`dvcpipe.dvc.cramer_rao_bound` with `synthetic.image_gradients`); ``unweighted``,
  2 sum(g^2 sigma^2) / sum(g^2)^2, the least an estimator that weights every voxel alike
  (as zero-normalised cross-correlation does) can reach.

Writes ``results.csv`` to ``--out`` (default benchmarks/results/dvc_noise_floor/) and
prints the table.

    python benchmarks/dvc_noise_floor.py        # ~3 minutes on 2 cores
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from dvcpipe import synthetic as sy
from dvcpipe.atomic import atomic_path
from dvcpipe.dvc import correlate, cramer_rao_bound
from dvcpipe.dvc.noise import subset_moments

VOXEL = (1.0, 0.5, 0.5)
PSF = (1.5, 0.5, 0.5)
PHOTONS = 200.0
READ_NOISE = 2.0
SETTINGS = [
    ("balanced, automatic window", {"settings": "balanced"}),
    ("balanced (32/16)", {"settings": "balanced", "window": 32, "spacing": 16}),
    ("accurate (32/8)", {"settings": "accurate", "window": 32, "spacing": 8}),
    ("balanced (32/16) + gauss-newton", {"settings": "balanced", "window": 32, "spacing": 16,
                                         "refine": "gauss-newton"}),
]


def floors(clean, var, grads, starts, window):
    """Per-subset floors (nb, 3) in voxels: Pan's formula, the CRB and the unweighted one."""
    w = np.asarray(window)
    n = float(np.prod(w))
    m = subset_moments(clean, starts, w, variance=var)
    with np.errstate(divide="ignore"):
        pan = np.sqrt(2.0 * m[:, 5:6] / (n * m[:, 2:5]))
    crb = cramer_rao_bound(clean, np.sqrt(var), starts, w, gradients=grads)
    unweighted = np.empty_like(crb)
    for k, s in enumerate(starts):
        sl = tuple(slice(a, a + b) for a, b in zip(s, w, strict=True))
        for a in range(3):
            g2 = grads[a][sl] ** 2
            unweighted[k, a] = np.sqrt(2.0 * np.sum(g2 * var[sl])) / np.sum(g2)
    return pan, crb, unweighted


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/dvc_noise_floor"))
    p.add_argument("--shape", type=int, nargs=3, default=(64, 128, 128))
    p.add_argument("--fractions", type=float, nargs="+", default=(0.25, 0.5),
                   help="fractional part of the translation (voxels) on every axis")
    p.add_argument("--seeds", type=int, default=3, help="noise realisations (at least 2)")
    args = p.parse_args(argv)
    if args.seeds < 2:
        p.error("--seeds must be at least 2")
    shape, vs = tuple(args.shape), np.array(VOXEL)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    fib = sy.fibre_network(shape, VOXEL, density=0.05, seed=0)
    clean = PHOTONS * sy.render(fib, shape, VOXEL, psf_sigma_um=PSF,
                                photons=None).astype(np.float64)
    var = clean + READ_NOISE ** 2
    grads = [PHOTONS * g for g in sy.image_gradients(fib, shape, VOXEL, psf_sigma_um=PSF)]
    refs = [sy.render(fib, shape, VOXEL, psf_sigma_um=PSF, photons=PHOTONS,
                      read_noise=READ_NOISE, seed=100 + s) for s in range(args.seeds)]
    correlate(refs[0], refs[0], voxel_size=VOXEL, settings="fast")  # compile outside
    rows = []
    for f in args.fractions:
        shift = (np.array([0.0, 1.0, 2.0]) + f) * vs
        disp = sy.translation(shift)
        dfms = [sy.render(fib, shape, VOXEL, psf_sigma_um=PSF, photons=PHOTONS,
                          read_noise=READ_NOISE, displacement=disp, seed=200 + s)
                for s in range(args.seeds)]
        for label, kw in SETTINGS:
            errs, valid = [], None
            for ref, dfm in zip(refs, dfms, strict=True):
                res = correlate(ref, dfm, voxel_size=VOXEL, **kw)
                e = (res.u - np.asarray(shift)[:, None, None, None]) / vs[:, None, None, None]
                errs.append(e)
                valid = res.valid if valid is None else valid & res.valid
            errs = np.stack([e[:, valid] for e in errs])  # (seeds, 3, points)
            w = np.array(res.settings.window)
            centres = [np.round(g / v - (wa - 1) / 2).astype(np.int64)
                       for g, v, wa in zip(res.grid, vs, w, strict=True)]
            starts = np.stack([c[valid] for c in np.meshgrid(*centres, indexing="ij")], axis=1)
            pan, crb, unweighted = floors(clean, var, grads, starts, w)
            row = {"setting": label, "fraction": f, "window": "x".join(map(str, w)),
                   "points": int(valid.sum())}
            for a, name in enumerate("zyx"):
                random = float(np.mean(np.std(errs[:, a], axis=1)))
                noise = float(np.sqrt(np.mean(np.var(errs[:, a], axis=0, ddof=1))))
                row[f"random_{name}"] = random
                row[f"noise_{name}"] = noise
                row[f"fixed_{name}"] = float(np.sqrt(max(random ** 2 - noise ** 2, 0.0)))
                row[f"pan_{name}"] = float(np.median(pan[:, a]))
                row[f"crb_{name}"] = float(np.sqrt(np.mean(crb[:, a] ** 2)))
                row[f"unweighted_{name}"] = float(np.sqrt(np.mean(unweighted[:, a] ** 2)))
            for q in ("random", "noise"):
                for floor in ("pan", "crb", "unweighted"):
                    row[f"{q}/{floor}"] = float(np.mean([row[f"{q}_{a}"] / row[f"{floor}_{a}"]
                                                         for a in "zyx"]))
            rows.append(row)
            print(f"+{f:.2f} {label:32s} window {row['window']:8s} random/CRB "
                  f"{row['random/crb']:.2f} (Pan {row['random/pan']:.2f}) noise/unweighted "
                  f"{row['noise/unweighted']:.2f}", flush=True)
    table = pd.DataFrame(rows)
    with atomic_path(args.out / "results.csv") as tmp:
        table.to_csv(tmp, index=False, float_format="%.6g")
    cols = ["random/pan", "random/crb", "random/unweighted", "noise/crb", "noise/unweighted"]
    summary = table.groupby("setting", sort=False)[cols].mean()
    summary["fixed/random"] = (table.assign(r=table[[f"fixed_{a}" for a in "zyx"]].mean(axis=1)
                                            / table[[f"random_{a}" for a in "zyx"]].mean(axis=1))
                               .groupby("setting", sort=False)["r"].mean())
    pd.set_option("display.width", 200)
    print(f"\nMean over axes and fractions, {args.seeds} noise realisations:")
    print(summary.round(3).to_string())
    print(f"\nwrote {args.out / 'results.csv'} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
