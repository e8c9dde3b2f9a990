"""Large displacements and unrelated volumes: the defaults against the old defaults.

Cases (synthetic fibre volumes, `dvcpipe.synthetic`, the deformed volume rendered from moved
fibres, Poisson and read noise; the network extends 25 µm beyond the volume so that fibres
moved inwards fill it):

- ``large``: 64^3 voxels, a translation of (3.2, -11.6, 14.3) voxels (issue 24);
- ``z20``, ``y20``, ``x20``: 84^3 voxels, 20 voxels along one axis (plus 0.3 along the
  others);
- ``quarter``: 40^3 voxels, (10, -10, 10) voxels, a quarter of the extent;
- ``zero``: 64^3 voxels, no displacement (new noise only);
- ``drift+cell``: the demo's geometry (48 x 128 x 128 voxels of 2 x 1 x 1 µm, a cell
  contracting at the centre, u0 = 2.4 µm, n = 0.5) plus a drift of (10, -15, 18) µm;
- ``cell``: the same without drift (the typical pair: its time is the ratio asked for);
- ``unrelated noise``: two independent Gaussian-smoothed noise volumes (sd 2 voxels), 64^3;
- ``unrelated fibres``: two independent fibre networks, 64^3.

Each case is correlated with the defaults (``new``) and with ``preregister=False,
capture=0, min_significance=0`` (``old``: the defaults before the pre-registration, the
passes sized by the window alone, the peak threshold `min_quality` alone), alternating,
`--repeats` times, one thread; the table gives the median times and their ratio.

``large w16`` is ``large`` with the former fixed window of `balanced` (16 voxels on an
8-voxel grid) in both modes.

Columns: error (voxels) over the valid points against the imposed field: RMS of the vector
error (``rms_vox``), RMS per component (``rms_comp_vox``), the largest component; fraction
valid; count of valid points wrong by more than 0.5 voxel; converged; the
pre-registration's shift and significance.

    python benchmarks/dvc_large_motion.py [--repeats 3] [--cases large,cell]

Writes ``benchmarks/results/dvc_large_motion.csv`` and prints the table.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.ndimage import gaussian_filter

from dvcpipe import synthetic as sy
from dvcpipe.dvc import correlate

OUT = Path(__file__).resolve().parent / "results" / "dvc_large_motion.csv"
OLD = {"preregister": False, "capture": 0.0, "min_significance": 0.0}
MARGIN_UM = 25.0


def _translation_case(shape, shift, psf=1.0, seed=0):
    vs = (1.0, 1.0, 1.0)
    fib = sy.fibre_network(shape, vs, seed=seed, margin_um=MARGIN_UM)
    ref = sy.render(fib, shape, vs, psf_sigma_um=psf, seed=1)
    dfm = sy.render(fib, shape, vs, psf_sigma_um=psf, seed=2,
                    displacement=sy.translation(shift))

    def truth(z, y, x):
        return tuple(np.full(np.shape(z), s) for s in shift)

    return ref, dfm, vs, truth


def _cell_case(drift_um):
    shape, vs, psf = (48, 128, 128), (2.0, 1.0, 1.0), (1.2, 0.6, 0.6)
    centre = tuple((s - 1) * d / 2 for s, d in zip(shape, vs, strict=True))
    fib = sy.fibre_network(shape, vs, seed=0, exclude=(centre, 5.0), margin_um=MARGIN_UM)
    cell = sy.contracting_cell(centre, 5.0, 2.4, 0.5)

    def truth(z, y, x):
        return tuple(c + d for c, d in zip(cell(z, y, x), drift_um, strict=True))

    ref = sy.render(fib, shape, vs, psf_sigma_um=psf, seed=1)
    dfm = sy.render(fib, shape, vs, psf_sigma_um=psf, seed=2, displacement=truth)
    return ref, dfm, vs, truth


def _unrelated_noise():
    rng = np.random.default_rng(0)
    shape = (64, 64, 64)
    a, b = (1000 + 100 * gaussian_filter(rng.normal(size=shape), 2.0)
            + rng.normal(size=shape) for _ in range(2))
    return a.astype(np.float32), b.astype(np.float32), (1.0, 1.0, 1.0), None


def _unrelated_fibres():
    shape, vs = (64, 64, 64), (1.0, 1.0, 1.0)
    a = sy.render(sy.fibre_network(shape, vs, seed=0), shape, vs, psf_sigma_um=1.0, seed=1)
    b = sy.render(sy.fibre_network(shape, vs, seed=7), shape, vs, psf_sigma_um=1.0, seed=2)
    return a, b, vs, None


# Options of both modes (the former fixed window of the `balanced` preset, 16 on an 8 grid).
EXTRA = {"large w16": {"window": 16, "spacing": 8}}
CASES = {
    "large": lambda: _translation_case((64, 64, 64), (3.2, -11.6, 14.3)),
    "large w16": lambda: _translation_case((64, 64, 64), (3.2, -11.6, 14.3)),
    "z20": lambda: _translation_case((84, 84, 84), (20.0, 0.3, -0.3)),
    "y20": lambda: _translation_case((84, 84, 84), (0.3, -20.0, 0.3)),
    "x20": lambda: _translation_case((84, 84, 84), (-0.3, 0.3, 20.0)),
    "quarter": lambda: _translation_case((40, 40, 40), (10.0, -10.0, 10.0)),
    "zero": lambda: _translation_case((64, 64, 64), (0.0, 0.0, 0.0)),
    "drift+cell": lambda: _cell_case((10.0, -15.0, 18.0)),
    "cell": lambda: _cell_case((0.0, 0.0, 0.0)),
    "unrelated noise": _unrelated_noise,
    "unrelated fibres": _unrelated_fibres,
}


def _score(res, vs, truth) -> dict:
    out = {"valid": float(res.valid.mean()), "converged": bool(res.converged)}
    pre = res.info.get("preregistration", {})
    out["pre_shift_vox"] = " ".join(f"{s:g}" for s in pre.get("shift_vox", [])) or "-"
    out["pre_significance"] = round(pre.get("significance", float("nan")), 1)
    if truth is None:
        out.update(rms_vox=float("nan"), rms_comp_vox=float("nan"),
                   max_err_vox=float("nan"), wrong_valid=int(res.valid.sum()))
        return out
    z, y, x = np.meshgrid(*res.grid, indexing="ij")
    true = np.stack([np.broadcast_to(c, z.shape) for c in truth(z, y, x)])
    err = ((res.u - true) / np.asarray(vs)[:, None, None, None])[:, res.valid]
    length = np.sqrt(np.sum(err.astype(np.float64) ** 2, axis=0))
    out.update(rms_vox=float(np.sqrt(np.mean(length ** 2))) if length.size else float("nan"),
               rms_comp_vox=float(np.sqrt(np.mean(err.astype(np.float64) ** 2)))
               if length.size else float("nan"),
               max_err_vox=float(np.abs(err).max()) if length.size else float("nan"),
               wrong_valid=int(np.sum(length > 0.5)))
    return out


def run(names, repeats: int) -> pd.DataFrame:
    correlate(*_translation_case((32, 32, 32), (0.5, 0.5, 0.5))[:2], voxel_size=(1.0, 1.0, 1.0),
              window=8, workers=1)
    rows = []
    for name in names:
        ref, dfm, vs, truth = CASES[name]()
        extra = EXTRA.get(name, {})
        times = {"new": [], "old": []}
        scores = {}
        for _ in range(repeats):
            for mode, opts in (("old", OLD), ("new", {})):
                t0 = time.perf_counter()
                res = correlate(ref, dfm, voxel_size=vs, workers=1, **opts, **extra)
                times[mode].append(time.perf_counter() - t0)
                scores[mode] = _score(res, vs, truth)
        t_old = float(np.median(times["old"]))
        for mode in ("old", "new"):
            t = float(np.median(times[mode]))
            rows.append({"case": name, "mode": mode, **scores[mode], "time_s": t,
                         "time_ratio_vs_old": t / t_old})
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", default=",".join(CASES),
                    help=f"comma-separated, from {', '.join(CASES)}")
    args = ap.parse_args()
    names = [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = sorted(set(names) - set(CASES))
    if unknown:
        ap.error(f"unknown case(s) {unknown}")
    table = run(names, args.repeats)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(OUT, index=False, float_format="%.4g")
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(table.to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"\nwritten {OUT}")


if __name__ == "__main__":
    main()
