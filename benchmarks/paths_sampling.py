"""Path sampling: interpolation kernel speed, and what averaging buys on the demo series.

    python benchmarks/paths_sampling.py [--demo out/demo] [--out DIR]

1. ``interpolate_field`` (numba) against its numpy twin on 10^4..10^6 query points of a
   41 x 51 x 51 grid with 10 % invalid points: best of 3 runs each, the ratio measured in
   the same run (numba's compile/load time is reported apart).
2. With a finished ``dvcpipe demo --out DIR`` (default out/demo): the decay power n and the
   RMS relative error of u(r) about the truth for 1, 3, 6, 10 automatic paths and 1, 2, 3
   time points (the averaging the pipeline does). Skipped, with a note, without a demo.

Writes ``interpolation.csv`` and ``averaging.csv`` to ``--out`` (default
``benchmarks/results/paths_sampling/``) and prints both tables.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pandas as pd


def bench_interpolation() -> pd.DataFrame:
    from dvcpipe.dvc import interpolate_field, interpolate_field_reference

    rng = np.random.default_rng(0)
    shape = (41, 51, 51)
    u = rng.normal(size=(3, *shape)).astype(np.float32)
    valid = rng.random(shape) > 0.1
    spacing = np.array([4.0, 4.0, 4.0])
    extent = (np.asarray(shape) - 1) * spacing
    t0 = time.perf_counter()
    interpolate_field(u, valid, (0, 0, 0), spacing, np.zeros((1, 3)))
    compile_s = time.perf_counter() - t0
    rows = []
    for n in (10_000, 100_000, 1_000_000):
        pts = rng.uniform(0, extent, (n, 3))
        times = {}
        for name, fn in (("numba", interpolate_field), ("numpy", interpolate_field_reference)):
            best = np.inf
            for _ in range(3):
                t0 = time.perf_counter()
                fn(u, valid, (0, 0, 0), spacing, pts)
                best = min(best, time.perf_counter() - t0)
            times[name] = best
        rows.append({"points": n, "numba_s": times["numba"], "numpy_s": times["numpy"],
                     "speedup": times["numpy"] / times["numba"], "compile_s": compile_s})
    return pd.DataFrame(rows)


def bench_averaging(demo: Path) -> pd.DataFrame | None:
    from dvcpipe.fit import FitOptions, fit_cells
    from dvcpipe.io import read_displacements
    from dvcpipe.paths import PathSpec, radial_profile
    from dvcpipe.pipelines.experiment import STORE

    store = demo / "results" / STORE
    truths = sorted(demo.rglob("truth.json"))
    if not store.exists() or not truths:
        return None
    truth = json.loads(truths[0].read_text())
    centre = np.array(truth["centre_um"])
    fields = read_displacements(store)
    a, n_true, u0 = truth["cell_radius_um"], truth["n"], np.array(truth["u0_um"])
    rows = []
    for times in ([len(fields) - 1], list(range(len(fields) - 2, len(fields))),
                  list(range(len(fields)))):
        for n_paths in (1, 3, 6, 10):
            # Paths from 24 to 54 µm from the centre; time points are numbered from 1.
            spec = PathSpec(n_paths=n_paths, start_um=24.0, length_um=54.0,
                            times=[t + 1 for t in times])
            t = radial_profile(fields, centre, spec).table
            expect = u0[times].mean() * (a / t["r_um"]) ** n_true
            fit = fit_cells(t, FitOptions(method="log", n_boot=10)).fits.iloc[0]
            rows.append({"time_points": len(times), "paths": n_paths,
                         "n": fit["n"], "n_error": fit["n"] - n_true,
                         "rms_rel_error_u": float(np.sqrt(np.mean((t["u_um"] / expect - 1)
                                                                  ** 2)))})
    return pd.DataFrame(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo", type=Path, default=Path("out/demo"))
    parser.add_argument("--out", type=Path,
                        default=Path("benchmarks/results/paths_sampling"))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    interp = bench_interpolation()
    interp.to_csv(args.out / "interpolation.csv", index=False)
    print("interpolate_field (numba) vs interpolate_field_reference (numpy), best of 3:")
    print(interp.to_string(index=False, float_format="%.4g"))

    avg = bench_averaging(args.demo)
    if avg is None:
        print(f"\nno demo results in {args.demo}: run `dvcpipe demo --out {args.demo}` "
              "for the averaging table")
        return
    avg.to_csv(args.out / "averaging.csv", index=False)
    print(f"\naveraging on {args.demo} (truth n = 0.5; paths from 24 to 54 µm):")
    print(avg.to_string(index=False, float_format="%.4f"))


if __name__ == "__main__":
    main()
