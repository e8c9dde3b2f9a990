"""Time of the default analysis against the old `balanced` run, on the demo's stacks.

The demo's series (`dvcpipe.synthetic.write_series` with its defaults: four stacks of
48 x 128 x 128 voxels of 2 x 1 x 1 µm, matrix and cell channels) is analysed in-process
through the command line, as a lab would run it:

- ``balanced (old)``: ``dvcpipe correlate`` with the window the old `balanced` preset
  used, 32 voxels on a 16-voxel grid. That leaves two grid points along z here, which is
  now refused, so its nearest accepted form is timed: window 24 x 32 x 32 on a
  12 x 16 x 16 grid. Its 3 x 7 x 7 grid holds too few points along any path for a decay
  fit, so the old run's fitting step is timed as ``dvcpipe decay --transfer none`` on the
  defaults' correlation: the same sampling, noise estimate, fits, bootstrap and figures,
  without the transfer calibration that the old version did not have.
- ``defaults``: ``dvcpipe correlate`` with nothing but the files and channels, then
  ``dvcpipe decay`` (the fit, with the transfer calibration's correlations).

Each is run `--repeats` times, alternating, in one process (numba kernels compiled before
the first timing). The table gives the median of each step and two ratios of the default
analysis: to the old run (correlation plus fit), and to the old correlation alone.

    python benchmarks/default_time.py [--repeats 3] [--threads 2]

Writes ``benchmarks/results/default_time.csv``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import shutil
import tempfile
import time
from pathlib import Path

import pandas as pd

OUT = Path(__file__).resolve().parent / "results" / "default_time.csv"
OLD_BALANCED = ["--window", "24", "32", "32", "--spacing", "12", "16", "16"]


def _timed(argv: list[str]) -> float:
    from dvcpipe.cli import main

    log = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        status = main(argv)
    if status:
        raise RuntimeError(f"dvcpipe {' '.join(argv[:1])} failed: "
                           f"{log.getvalue().strip().splitlines()[-1]}")
    return time.perf_counter() - t0


def run(work: Path, repeats: int, threads: int) -> pd.DataFrame:
    from dvcpipe.synthetic import write_series

    truth = write_series(work / "series", seed=0)
    stacks = [str(work / "series" / s) for s in truth["stacks"]]
    common = ["--channel", "0", "--cell-channel", "1", "--workers", "1",
              "--threads", str(threads), "--no-progress", "--overwrite"]
    rows = []
    for k in range(-1, repeats):          # k = -1: compile and warm the caches, not kept
        old = _timed(["correlate", *stacks, *common, *OLD_BALANCED,
                      "--out", str(work / "old.zarr")])
        corr = _timed(["correlate", *stacks, *common, "--out", str(work / "new.zarr")])
        fit = _timed(["decay", str(work / "new.zarr"), "--out", str(work / "plain"),
                      "--overwrite", "--transfer", "none"])
        decay = _timed(["decay", str(work / "new.zarr"), "--out", str(work / "fits"),
                        "--overwrite"])
        if k >= 0:
            rows.append({"repeat": k, "balanced_old_s": old, "fit_plain_s": fit,
                         "balanced_old_run_s": old + fit, "defaults_correlate_s": corr,
                         "defaults_decay_s": decay, "defaults_total_s": corr + decay})
    return pd.DataFrame(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="dvcpipe-time-"))
    try:
        table = run(work, args.repeats, args.threads)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(OUT, index=False, float_format="%.3f")
    med = table.median()
    print(table.to_string(index=False, float_format=lambda v: f"{v:.2f}"))
    print(f"median: old balanced correlation {med['balanced_old_s']:.2f} s + fit without "
          f"calibration {med['fit_plain_s']:.2f} s = {med['balanced_old_run_s']:.2f} s; "
          f"defaults correlate {med['defaults_correlate_s']:.2f} s + decay "
          f"{med['defaults_decay_s']:.2f} s = {med['defaults_total_s']:.2f} s")
    for base, what in (("balanced_old_run_s", "the old run"),
                       ("balanced_old_s", "the old correlation alone")):
        per = table["defaults_total_s"] / table[base]
        print(f"defaults: {med['defaults_total_s'] / med[base]:.2f}x {what} (ratio of "
              f"medians; per repeat " + ", ".join(f"{r:.2f}" for r in per) + ")")


if __name__ == "__main__":
    main()
