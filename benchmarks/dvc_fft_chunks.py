"""The FFT measurement in cache-sized chunks against one batch, in one run.

`dvcpipe.dvc.fft.zncc_peaks` cuts, transforms and searches the subsets in chunks of
`CHUNK_BYTES`, each chunk on one thread (its FFTs single-threaded). The baseline is how it
ran before: every subset extracted at once (parallel kernel), one batched ``rfftn`` /
``irfftn`` with scipy.fft's own threads, then the peak search. Both run here, alternating,
on the same inputs with the same thread count:

- ``measure``: the increment stage alone (extraction, FFTs, peaks) for the presets' windows
  on a 64 x 256 x 256 volume, at spacing half the window (a quarter for the 32-voxel
  window, as in the peer benchmark);
- ``correlate``: `dvcpipe.dvc.correlate`, the baseline swapped in for the measurement (the
  fields must agree exactly), with its defaults on the demo's first and last stacks, and
  with the peer benchmark's window 32 on a spacing-8 grid on its 64 x 128 x 128 volumes
  (`dvc_vs_peers.py`, where spam's ``ldic`` runs the same grid).

The answers are checked to be identical (lags, neighbourhoods and peaks to the last bit).

    python benchmarks/dvc_fft_chunks.py [--threads 2] [--repeats 5]

Writes ``benchmarks/results/dvc_fft_chunks.csv`` and prints the table.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

OUT = Path(__file__).resolve().parent / "results" / "dvc_fft_chunks.csv"
WINDOWS = [((8, 16, 16), (4, 8, 8)), ((16, 32, 32), (8, 16, 16)),
           ((24, 32, 32), (12, 16, 16)), ((32, 32, 32), (8, 8, 8))]


def one_batch(a, b, starts, window, *, max_lag=None, saturation=np.inf, memory_mb=256.0,
              workers=-1):
    """The baseline: all subsets at once, scipy.fft's threads (same outputs)."""
    import numba
    import scipy.fft
    from numba import njit, prange

    from dvcpipe.dvc import fft

    global _parallel_extract, _parallel_peaks
    if "_parallel_extract" not in globals():
        # The chunked kernels are serial; the baseline ran the same loops in parallel.
        _parallel_extract = njit(parallel=True)(_loop_parallel(fft._extract, prange))
        _parallel_peaks = njit(parallel=True)(_loop_parallel(fft._peaks, prange))
    window = tuple(int(w) for w in window)
    fshape = fft.fft_shape(window)
    if max_lag is None:
        max_lag = [max(1, min(w // 2, (f - 1) // 2)) for w, f in zip(window, fshape,
                                                                      strict=True)]
    threads = numba.get_num_threads() if workers == -1 else workers
    t0 = time.perf_counter()
    sa, sb, stats = _parallel_extract(np.ascontiguousarray(a), np.ascontiguousarray(b),
                                      np.ascontiguousarray(starts, dtype=np.int64),
                                      np.asarray(window, dtype=np.int64),
                                      np.asarray(fshape, dtype=np.int64), float(saturation))
    t1 = time.perf_counter()
    axes = (1, 2, 3)
    fa = scipy.fft.rfftn(sa, s=fshape, axes=axes, workers=threads)
    fb = scipy.fft.rfftn(sb, s=fshape, axes=axes, workers=threads)
    np.conjugate(fa, out=fa)
    fa *= fb
    corr = scipy.fft.irfftn(fa, s=fshape, axes=axes, workers=threads)
    t2 = time.perf_counter()
    lag, nbhd, peak = _parallel_peaks(corr, np.asarray(max_lag, dtype=np.int64))
    t3 = time.perf_counter()
    return fft.SubsetPeaks(lag=lag, neighbourhood=nbhd, peak=peak, stats=stats,
                           timings={"extract_s": t1 - t0, "fft_s": t2 - t1,
                                    "peak_s": t3 - t2})


def _loop_parallel(kernel, prange):
    """The Python source of a serial kernel with its subset loop as a prange."""
    import inspect
    import textwrap

    src = textwrap.dedent(inspect.getsource(kernel.py_func))
    src = "\n".join(line for line in src.splitlines() if not line.startswith("@"))
    src = src.replace("for k in range(nb):", "for k in prange(nb):", 1)
    namespace = {"np": np, "prange": prange}
    exec(compile(src, f"<parallel {kernel.py_func.__name__}>", "exec"), namespace)
    return namespace[kernel.py_func.__name__]


def _same(x, y) -> bool:
    return (np.array_equal(x.lag, y.lag) and np.array_equal(x.neighbourhood, y.neighbourhood)
            and np.array_equal(x.peak, y.peak) and np.array_equal(x.stats, y.stats))


def measure_rows(threads: int, repeats: int) -> list[dict]:
    from dvcpipe.dvc import fft

    rng = np.random.default_rng(0)
    shape = (64, 256, 256)
    a = rng.random(shape, dtype=np.float32)
    b = rng.random(shape, dtype=np.float32)
    rows = []
    for window, spacing in WINDOWS:
        starts = np.stack(np.meshgrid(*[np.arange(0, n - w + 1, s) for n, w, s in
                                        zip(shape, window, spacing, strict=True)],
                                      indexing="ij"), -1).reshape(-1, 3)
        new = fft.zncc_peaks(a, b, starts, window, workers=threads)
        old = one_batch(a, b, starts, window, workers=threads)
        times = {"one batch": [], "chunked": []}
        for _ in range(repeats):
            for name, fn in (("one batch", one_batch), ("chunked", fft.zncc_peaks)):
                t0 = time.perf_counter()
                fn(a, b, starts, window, workers=threads)
                times[name].append(time.perf_counter() - t0)
        med = {k: float(np.median(v)) for k, v in times.items()}
        rows.append({"case": "measure", "window": "x".join(map(str, window)),
                     "subsets": len(starts),
                     "one_batch_ms_per_subset": 1e3 * med["one batch"] / len(starts),
                     "chunked_ms_per_subset": 1e3 * med["chunked"] / len(starts),
                     "speedup": med["one batch"] / med["chunked"],
                     "identical": _same(new, old)})
    return rows


def _demo_pair():
    import tifffile

    from dvcpipe.synthetic import write_series

    with tempfile.TemporaryDirectory() as tmp:
        truth = write_series(Path(tmp), seed=0)
        ref = tifffile.imread(Path(tmp) / truth["stacks"][0])[:, 0].astype(np.float32)
        dfm = tifffile.imread(Path(tmp) / truth["stacks"][-1])[:, 0].astype(np.float32)
    return ref, dfm, truth["voxel_size_um"]


def _peer_pair():
    """The peer benchmark's volumes (`dvc_vs_peers.py`): 64 x 128 x 128, a translation."""
    from dvcpipe import synthetic as sy

    shape, vs = (64, 128, 128), (1.0, 0.5, 0.5)
    fib = sy.fibre_network(shape, vs, density=0.05, seed=0)
    kw = {"psf_sigma_um": (1.5, 0.5, 0.5), "photons": 200.0, "read_noise": 2.0}
    ref = sy.render(fib, shape, vs, seed=1, **kw)
    dfm = sy.render(fib, shape, vs, seed=2, displacement=sy.translation((0.3, 0.2, -0.4)),
                    **kw)
    return ref, dfm, vs


def correlate_row(case: str, pair, options: dict, threads: int, repeats: int) -> dict:
    from dvcpipe.dvc import correlate, fft

    ref, dfm, vs = pair
    chunked = fft.zncc_peaks
    times = {"one batch": [], "chunked": []}
    fields = {}
    try:
        for k in range(-1, repeats):
            for name, fn in (("one batch", one_batch), ("chunked", chunked)):
                fft.zncc_peaks = fn
                t0 = time.perf_counter()
                res = correlate(ref, dfm, voxel_size=vs, workers=threads, **options)
                if k >= 0:
                    times[name].append(time.perf_counter() - t0)
                fields[name] = res
    finally:
        fft.zncc_peaks = chunked
    med = {k: float(np.median(v)) for k, v in times.items()}
    res = fields["chunked"]
    points = int(np.prod(res.u.shape[1:]))
    return {"case": case, "window": "x".join(map(str, res.settings.window)),
            "subsets": points,
            "one_batch_ms_per_subset": 1e3 * med["one batch"] / points,
            "chunked_ms_per_subset": 1e3 * med["chunked"] / points,
            "speedup": med["one batch"] / med["chunked"],
            "identical": bool(np.array_equal(res.u, fields["one batch"].u, equal_nan=True))}


def main() -> None:
    import numba

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    numba.set_num_threads(args.threads)
    rows = measure_rows(args.threads, args.repeats)
    rows.append(correlate_row("correlate: demo pair, defaults", _demo_pair(), {},
                              args.threads, args.repeats))
    rows.append(correlate_row("correlate: peer volumes, window 32, spacing 8", _peer_pair(),
                              {"window": 32, "spacing": 8}, args.threads, args.repeats))
    write_table(rows, OUT, f"{args.threads} threads, median of {args.repeats} alternating "
                "repeats")


def write_table(rows: list[dict], out: Path, note: str) -> None:
    """Write `rows` to the CSV `out` (atomically) and print them with `note`."""
    df = pd.DataFrame(rows)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".csv.tmp")
    df.to_csv(tmp, index=False, float_format="%.4g")
    tmp.replace(out)
    print(df.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    print(f"{note}; wrote {out}")


if __name__ == "__main__":
    main()
