"""The direct ZNCC next to zero lag against the FFT search, in one run.

Once a grid point's last measurement was kept, `dvcpipe.dvc.correlate` computes its ZNCC
at zero lag and the six face neighbours (all 26 for the quadric sub-voxel estimator)
straight from the warped volumes (`dvcpipe.dvc.fft.zncc_local`) and runs the FFT search
(`zncc_peaks`) only where zero lag is not the local maximum. The baseline is the FFT
search for every subset, as before: the engine with `zncc_local` replaced by a stand-in
that serves no subset. Both run here, alternating, on the same inputs with the same thread
count:

- ``measure``: the increment stage alone, `zncc_local` against `zncc_peaks` with the search
  radius of the iterations after the first (a quarter window), on the peer volumes
  (64 x 128 x 128) warped onto each other, so that the peak is at zero lag;
- ``correlate``: `dvcpipe.dvc.correlate` with its defaults on the demo's first and last
  stacks, and on the peer volumes (`dvc_vs_peers.py`) with the window spam is timed on
  (33, which the FFT pads to 36; `balanced` and `accurate`) and with 32 (which it does not
  pad: its lags -1 and +1 wrap around, the direct sums do not), spacing 8.

For ``correlate`` the table gives the largest difference between the two fields over the
points valid in both (voxels) and whether the valid points are the same.

    python benchmarks/dvc_local_lags.py [--threads 2] [--repeats 5]

Writes ``benchmarks/results/dvc_local_lags.csv`` and prints the table.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from dvc_fft_chunks import _demo_pair, _peer_pair, write_table

OUT = Path(__file__).resolve().parent / "results" / "dvc_local_lags.csv"


def _serve_none(a, b, starts, window, *, full=False, saturation=np.inf, workers=-1):
    """Stand-in for `zncc_local` that leaves every subset to the FFT search."""
    from dvcpipe.dvc.fft import SubsetPeaks

    nb = len(starts)
    return SubsetPeaks(lag=np.zeros((nb, 3), dtype=np.int64),
                       neighbourhood=np.full((nb, 27), np.nan), peak=np.full(nb, np.nan),
                       stats=np.zeros((nb, 4)), timings={},
                       settled=np.zeros(nb, dtype=bool))


def measure_row(threads: int, repeats: int) -> dict:
    from dvcpipe.dvc import fft, warp
    from dvcpipe.dvc.grid import make_grid

    ref, dfm, vs = _peer_pair()
    shift = np.array([0.3, 0.2, -0.4]) / np.asarray(vs)  # the pair's translation, voxels
    field = np.broadcast_to(shift.astype(np.float32)[:, None, None, None],
                            (3, *ref.shape)).copy()
    b = warp.warp(warp.prefilter(dfm, warp.OMOMS), field, 1.0, interpolation="omoms")
    window = (33, 33, 33)
    starts = make_grid(ref.shape, window, (8, 8, 8)).all_starts()
    lag = [w // 4 for w in window]
    runs = {"fft search": lambda: fft.zncc_peaks(ref, b, starts, window, max_lag=lag,
                                                 workers=threads),
            "direct": lambda: fft.zncc_local(ref, b, starts, window, workers=threads)}
    times = {k: [] for k in runs}
    for k in range(-1, repeats):
        for name, fn in runs.items():
            t0 = time.perf_counter()
            out = fn()
            if k >= 0:
                times[name].append(time.perf_counter() - t0)
            if name == "direct":
                settled = float(out.settled.mean())
    med = {k: float(np.median(v)) for k, v in times.items()}
    return {"case": "measure: peer volumes warped onto each other", "window": "33x33x33",
            "points": len(starts), "fft_ms_per_point": 1e3 * med["fft search"] / len(starts),
            "direct_ms_per_point": 1e3 * med["direct"] / len(starts),
            "speedup": med["fft search"] / med["direct"], "served": settled,
            "max_diff_vox": np.nan, "same_valid": True}


def correlate_row(case: str, pair, options: dict, threads: int, repeats: int) -> dict:
    from dvcpipe.dvc import correlate, engine

    ref, dfm, vs = pair
    direct = engine._fft.zncc_local
    times = {"fft search": [], "direct": []}
    fields = {}
    try:
        for k in range(-1, repeats):
            for name, fn in (("fft search", _serve_none), ("direct", direct)):
                engine._fft.zncc_local = fn
                t0 = time.perf_counter()
                res = correlate(ref, dfm, voxel_size=vs, workers=threads, **options)
                if k >= 0:
                    times[name].append(time.perf_counter() - t0)
                fields[name] = res
    finally:
        engine._fft.zncc_local = direct
    med = {k: float(np.median(v)) for k, v in times.items()}
    new, old = fields["direct"], fields["fft search"]
    both = new.valid & old.valid
    scale = np.asarray(vs)[:, None]
    diff = np.abs(new.u[:, both] - old.u[:, both]) / scale
    points = int(np.prod(new.u.shape[1:]))
    hist = new.info["history"]
    served = sum(h["n_local"] for h in hist) / sum(h["n_points"] for h in hist)
    return {"case": case, "window": "x".join(map(str, new.settings.window)),
            "points": points, "fft_ms_per_point": 1e3 * med["fft search"] / points,
            "direct_ms_per_point": 1e3 * med["direct"] / points,
            "speedup": med["fft search"] / med["direct"], "served": served,
            "max_diff_vox": float(diff.max()) if diff.size else np.nan,
            "same_valid": bool(np.array_equal(new.valid, old.valid))}


def main() -> None:
    import numba

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    numba.set_num_threads(args.threads)
    rows = [measure_row(args.threads, args.repeats)]
    rows.append(correlate_row("correlate: demo pair, defaults", _demo_pair(), {},
                              args.threads, args.repeats))
    peer = _peer_pair()
    for w, preset in ((33, "balanced"), (33, "accurate"), (32, "balanced")):
        rows.append(correlate_row(f"correlate: peer volumes, {preset}, window {w}, "
                                  "spacing 8", peer,
                                  {"window": w, "spacing": 8, "settings": preset},
                                  args.threads, args.repeats))
    write_table(rows, OUT, f"{args.threads} threads, median of {args.repeats} alternating "
                "repeats; 'served': share of all subset measurements the direct sums served")

if __name__ == "__main__":
    main()
