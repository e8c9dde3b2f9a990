"""Contracting-circle studies behind docs/network.md: resolution, jitter, geometric
nonlinearity, weak stiffness, ρ, and the fit range.

Each study is a small simulate-pipeline sweep stored under ``--out/<study>/`` (so an
interrupted study resumes), followed by a printed table of the decay powers (mean ± SD over
seeds) and the solve time per run. The ``fitrange`` study solves nothing: it refits the
profiles stored by the ``resolution`` study over several r ranges.

    python benchmarks/network_circle.py resolution jitter geometric weak rho fitrange
    python benchmarks/network_circle.py sweep --resolution 1 --seeds 3   # the full Fig. 3 sweep

Default output: benchmarks/results/network_circle/.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from dvcpipe.errors import InputError
from dvcpipe.io.scenes import load_scene
from dvcpipe.network.analysis import RingProfile
from dvcpipe.network.scenes._common import fit_profile
from dvcpipe.pipelines import simulate as pipeline
from dvcpipe.pipelines.config import from_mapping

FIG3_C = [2.5, 3.0, 3.5, 4.0, 5.0, 6.0, 7.0, 8.0]


def studies(resolution: float, seeds: int) -> dict[str, dict]:
    """Study name -> simulate-pipeline mapping (params + sweep)."""
    s = list(range(seeds))
    r = resolution
    return {
        "resolution": {"params": {}, "sweep": {"resolution": [1.0, 2.0, 3.0],
                                               "connectivity": [5.0, 8.0],
                                               "rho": [0.1, 1.0], "seed": s}},
        "jitter": {"params": {"resolution": r},
                   "sweep": {"jitter": [0.0, 0.1, 0.2, 0.4], "connectivity": [5.0, 8.0],
                             "rho": [0.1, 1.0], "seed": s}},
        "geometric": {"params": {"resolution": r},
                      "sweep": {"geometric": [True, False], "connectivity": [3.0, 5.0, 8.0],
                                "rho": [0.1, 1.0], "seed": s}},
        "weak": {"params": {"resolution": r},
                 "sweep": {"weak": [1e-4, 1e-6, 1e-8], "connectivity": [3.0, 5.0],
                           "rho": [0.1], "seed": s}},
        "rho": {"params": {"resolution": r},
                "sweep": {"rho": [0.01, 0.05, 0.1, 0.2, 0.5, 1.0],
                          "connectivity": [5.0, 8.0], "seed": s}},
        "sweep": {"params": {"resolution": r},
                  "sweep": {"connectivity": FIG3_C, "rho": [0.1, 1.0],
                            "law": ["bilinear", "wlc"], "seed": s}},
    }


PLOT_X = {"resolution": "resolution", "jitter": "jitter", "geometric": "connectivity",
          "weak": "weak", "rho": "rho", "sweep": "connectivity"}


def run_study(name: str, mapping: dict, out: Path, workers: int) -> pd.DataFrame:
    cfg = from_mapping(pipeline.Config, {"kind": "simulate", "scene": "circle",
                                         "plot": {"x": PLOT_X[name]}, **mapping})
    t0 = time.perf_counter()
    summary = pipeline.run(cfg, out / name, workers=workers, progress=True)
    wall = time.perf_counter() - t0
    runs = pd.read_csv(out / name / "runs.csv")
    groups = [k for k in mapping["sweep"] if k != "seed"]
    table = runs.groupby(groups).agg(
        n_power=("n_power", "mean"), n_power_sd=("n_power", "std"),
        n_finite=("n_finite", "mean"), n_finite_sd=("n_finite", "std"),
        n_radial=("n_radial", "mean"), solve_s=("solve_s", "mean"),
        iterations=("iterations", "mean"), dof=("dof", "mean"),
        converged=("converged", "mean"), runs=("key", "count")).reset_index()
    print(f"\n== {name}: {summary['runs']} runs ({summary['computed']} computed now, "
          f"{wall:.0f} s wall, {workers} workers) ==")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    table.to_csv(out / f"{name}.csv", index=False)
    return table


def fit_range_study(out: Path) -> pd.DataFrame:
    """Refit the resolution study's stored profiles over several r ranges (units of a)."""
    ranges = [(1.5, 5.0), (2.0, 10.0), (2.0, 20.0), (3.0, 30.0), (5.0, 45.0)]
    rows = []
    for path in sorted((out / "resolution" / "runs").glob("*.json")):
        res = load_scene(path.with_suffix(""))
        if not res.scalars["converged"]:
            continue
        a = res.arrays
        prof = RingProfile(r=a["r"], u=a["u"], u_sd=a["u_sd"], u_radial=a["u_radial"],
                           count=a["count"], edges=np.array([]))
        for lo, hi in ranges:
            try:
                fits = fit_profile(prof, (lo, hi), (lo, min(hi, 45.0)))
            except InputError:  # too few rings at a/h = 1
                continue
            rows.append({"resolution": res.params["resolution"],
                         "connectivity": res.params["connectivity"],
                         "rho": res.params["rho"], "seed": res.params["seed"],
                         "range": f"{lo:g}-{hi:g}", "n_power": fits["n_power"],
                         "n_finite": fits["n_finite"]})
    df = pd.DataFrame(rows)
    table = (df.groupby(["resolution", "connectivity", "rho", "range"], sort=False)
             .agg(n_power=("n_power", "mean"), n_power_sd=("n_power", "std"),
                  n_finite=("n_finite", "mean"), n_finite_sd=("n_finite", "std"))
             .reset_index())
    print("\n== fitrange (refits of the resolution study) ==")
    print(table.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    table.to_csv(out / "fitrange.csv", index=False)
    return table


def main() -> None:
    names = [*studies(1.0, 1), "fitrange"]
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("study", nargs="+", choices=names)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/network_circle"))
    ap.add_argument("--resolution", type=float, default=2.0,
                    help="a/h of every study but 'resolution' (default 2)")
    ap.add_argument("--seeds", type=int, default=2, help="seeds per setting (default 2)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    table = studies(args.resolution, args.seeds)
    for name in args.study:
        if name == "fitrange":
            fit_range_study(args.out)
        else:
            run_study(name, table[name], args.out, args.workers)


if __name__ == "__main__":
    main()
