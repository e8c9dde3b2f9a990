"""A realistic pair at the default settings: time, peak memory, and how they grow.

A synthetic confocal series (`dvcpipe.synthetic.write_series`: a cell contracting in a fibre
network, 1.0 x 0.4 x 0.4 µm voxels, two channels) is correlated with the defaults, nothing
but the files and channels given, as `dvcpipe correlate` does (`dvcpipe.workflow.
correlate_to_store`). Each measurement runs in a fresh process, so its peak resident memory
(``ru_maxrss``) is its own:

- ``size``: one pair at 25 x 128 x 128, 50 x 256 x 256 and 100 x 512 x 512 voxels;
- ``grid``: the 50 x 256 x 256 pair with the default spacing (half the window) and with a
  quarter window;
- ``fanout``: a 50 x 256 x 256 series of 4 time points through a
  `distributed.LocalCluster` with 1 and with 2 single-threaded workers.

The numba kernels are compiled before any timing (the cache is warm).

    python benchmarks/dvc_large.py [--skip-largest]

Writes ``benchmarks/results/dvc_large.csv`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

OUT = Path(__file__).resolve().parent / "results" / "dvc_large.csv"
VOXEL = (1.0, 0.4, 0.4)
PSF = (1.2, 0.5, 0.5)


def _series(directory: Path, shape, times: int) -> list[str]:
    from dvcpipe.synthetic import write_series

    ext = [s * v for s, v in zip(shape, VOXEL, strict=True)]
    truth = write_series(directory, shape=shape, voxel_size=VOXEL, psf_sigma_um=PSF,
                         cell_radius_um=min(ext) / 6, u0_um=tuple(0.5 * (t + 1)
                                                                for t in range(times)),
                         repeat=False, seed=0)
    return [str(directory / s) for s in truth["stacks"]]


def measure(kind: str, shape, extra: dict) -> dict:
    """One measurement in this process (the child side)."""
    import resource

    from dvcpipe.dvc import Settings
    from dvcpipe.workflow import SeriesSource, cells_mask, locate_cells
    from dvcpipe.workflow.cells import CellSpec
    from dvcpipe.workflow.correlation import correlate_to_store

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        times = extra.get("times", 1)
        files = _series(tmp / "series", shape, times)
        source = SeriesSource(tuple(files), channel=0)
        stack = source.open()
        cell_src = SeriesSource((files[0],), channel=1)
        bodies = locate_cells([CellSpec()], voxel_size=stack.voxel_size,
                              shape=stack.shape[1:],
                              cell_volume=lambda: cell_src.open().data[0])
        mask = cells_mask(bodies, stack.shape[1:])
        settings = Settings.from_preset("balanced")
        if extra.get("quarter"):
            resolved, _ = settings.resolve(stack.data[0], stack.voxel_size, mask=mask)
            settings = settings.with_overrides(window=resolved.window, spacing=tuple(
                max(1, w // 4) for w in resolved.window))
        scheduler = cluster = client = None
        if extra.get("workers"):
            from distributed import Client, LocalCluster

            cluster = LocalCluster(n_workers=extra["workers"], threads_per_worker=1,
                                   processes=True, dashboard_address=None)
            client = Client(cluster)
            scheduler = cluster.scheduler_address
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        t0 = time.perf_counter()
        fields = correlate_to_store(source, tmp / "run.zarr", settings=settings, mask=mask,
                                    workers=1, threads=extra.get("threads"),
                                    scheduler=scheduler, progress=False, log=lambda s: None)
        seconds = time.perf_counter() - t0
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        if client is not None:
            client.close()
            cluster.close()
        f = fields[0]
        choice = f.info["settings"]["choice"]
        return {"kind": kind, "shape": "x".join(map(str, shape)), "time_points": times,
                "workers": extra.get("workers", 0), "window": "x".join(map(str,
                                                                        choice["window"])),
                "grid_points": int(f.valid.size), "seconds": round(seconds, 2),
                "ms_per_point": round(1e3 * seconds / (times * f.valid.size), 3),
                "peak_rss_gib": round(peak / 2 ** 20, 3),
                "rss_before_gib": round(before / 2 ** 20, 3),
                "valid": round(float(f.valid.mean()), 3),
                "converged": bool(all(x.converged for x in fields))}


def _child(kind: str, shape, extra: dict) -> dict:
    cmd = [sys.executable, __file__, "--child", json.dumps([kind, list(shape), extra])]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--skip-largest", action="store_true",
                    help="leave out the 100 x 512 x 512 pair")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        kind, shape, extra = json.loads(args.child)
        print(json.dumps(measure(kind, tuple(shape), extra)))
        return
    _child("warm-up", (25, 128, 128), {})
    plan = [("size", (25, 128, 128), {}), ("size", (50, 256, 256), {})]
    if not args.skip_largest:
        plan.append(("size", (100, 512, 512), {}))
    plan += [("grid", (50, 256, 256), {"quarter": True}),
             ("fanout", (50, 256, 256), {"times": 4, "workers": 1, "threads": 1}),
             ("fanout", (50, 256, 256), {"times": 4, "workers": 2, "threads": 1})]
    rows = []
    for kind, shape, extra in plan:
        row = _child(kind, shape, extra)
        rows.append(row)
        print(json.dumps(row), flush=True)
    table = pd.DataFrame(rows)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(OUT, index=False)
    with pd.option_context("display.width", 200):
        print(table.to_string(index=False))


if __name__ == "__main__":
    main()
