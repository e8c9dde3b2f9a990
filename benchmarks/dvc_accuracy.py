"""Accuracy and speed of `dvcpipe.dvc.correlate` on synthetic fibre volumes with known fields.

The deformed volumes are rendered by moving the fibres (`dvcpipe.synthetic`), never by
interpolating the reference, so the truth carries no interpolation bias. Confocal-like
imaging: anisotropic voxels (1.0, 0.5, 0.5) µm, Gaussian PSF sd (1.5, 0.5, 0.5) µm, Poisson
noise at 200 photons per fibre peak plus read noise 2, optional bleaching of the deformed.

Fields: sub-voxel translations sweeping the fractional part on every axis, a large
translation (> 10 voxels), a uniform strain of 2-5 %, and a contracting cell u0 (a/r)^n.
For each preset (also with the Gauss-Newton refinement, ``refine="gauss-newton"`` and
``"hybrid"``) and a grid of settings (window, spacing, iterations, interpolation,
sub-voxel estimator, and a one-pass FFT baseline without warping) it reports bias and RMS
error per axis in voxels, the random error against the Cramér–Rao bound computed from the
images (``random_over_crb``: the inverse Fisher information of each subset, with the exact
derivative of the noise-free rendering, from renderings moved 0.05 voxel each way, and the
noise variance photons * expected + read^2 of every voxel; the RMS over the points, which is
what the spread of their errors estimates; ``random_over_crb_pan``: the bound as it was
reported up to version 8cbb223, Pan's formula with the subset's mean noise variance and
central differences, median over the points),
run time (numba compile excluded), and the warp time per iteration against the FFT time
and against all the time spent measuring increments (``warp/measure``). Around the cell,
``rms_3d_clear`` is the error at points whose subset stays clear of the cell (elsewhere a
subset averages a field that turns around across the cell), and ``rms_3d_window_mean`` the
error against the true field averaged over the fibres inside each window (what a subset of
that size can resolve).

Writes ``results.csv`` and ``pareto.png`` (error against time) to ``--out``
(default ``benchmarks/results/dvc_accuracy/``) and prints the tables.

    python benchmarks/dvc_accuracy.py            # ~5 minutes on 2 cores
    python benchmarks/dvc_accuracy.py --quick    # smaller volume, fewer settings
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from dvcpipe import synthetic as sy
from dvcpipe.atomic import atomic_path
from dvcpipe.dvc import correlate, cramer_rao_bound
from dvcpipe.dvc.noise import subset_moments

VOXEL = (1.0, 0.5, 0.5)
PSF = (1.5, 0.5, 0.5)
PHOTONS = 200.0
READ_NOISE = 2.0

# The windows and spacings (voxels) the presets had before they became automatic: the
# figures in docs/dvc.md were measured with them, so every run keeps them unless it says
# otherwise ("automatic window" passes None: the window chosen from the data).
PINNED = {"fast": {"window": 24, "spacing": 12}, "balanced": {"window": 32, "spacing": 16},
          "accurate": {"window": 32, "spacing": 8}}
PRESET_RUNS = [
    ("fast", {"preset": "fast"}),
    ("balanced, automatic window", {"preset": "balanced", "window": None, "spacing": None}),
    ("balanced", {"preset": "balanced"}),
    ("accurate", {"preset": "accurate"}),
    ("one-pass FFT, no warp", {"preset": "balanced", "passes": (1,), "max_iterations": 1}),
    ("balanced + gauss-newton", {"preset": "balanced", "refine": "gauss-newton"}),
    ("accurate + hybrid", {"preset": "accurate", "refine": "hybrid"}),
    ("accurate + gauss-newton", {"preset": "accurate", "refine": "gauss-newton"}),
]
GRID_RUNS = [
    ("window 16", {"window": 16, "spacing": 8}),
    ("window 24", {"window": 24, "spacing": 12}),
    # 48 voxels along z too left 2 grid points of a 64-voxel volume, now refused.
    ("window 24x48x48", {"window": (24, 48, 48), "spacing": (12, 16, 16)}),
    ("spacing 8", {"spacing": 8}),
    ("1 iteration", {"max_iterations": 1}),
    ("2 iterations", {"max_iterations": 2, "tolerance": 1e-6}),
    ("4 iterations", {"max_iterations": 4, "tolerance": 1e-6}),
    ("linear interp.", {"interpolation": "linear"}),
    ("cubic B-spline interp.", {"interpolation": "cubic"}),
    ("quintic interp.", {"interpolation": "quintic"}),
    ("quadratic sub-voxel", {"subpixel": "quadratic"}),
]


def scene(shape, seed=0, exclude=None):
    fib = sy.fibre_network(shape, VOXEL, density=0.05, seed=seed, exclude=exclude)
    clean = sy.render(fib, shape, VOXEL, psf_sigma_um=PSF, photons=None)
    ref = sy.render(fib, shape, VOXEL, psf_sigma_um=PSF, photons=PHOTONS,
                    read_noise=READ_NOISE, seed=seed + 1)
    return fib, clean, ref


def cases(shape, fractions):
    vs = np.array(VOXEL)
    centre = (np.array(shape) - 1) / 2 * vs
    out = {}
    for f in fractions:
        shift = (np.array([0.0, 1.0, 2.0]) + f) * vs
        out[f"translation +{f:.2f}"] = ("subvoxel", sy.translation(shift), None)
    out["translation 12 vox"] = ("large", sy.translation(np.array([2.3, 12.4, -10.7]) * vs),
                                 None)
    out["strain 2-5 %"] = ("strain", sy.uniform_strain(np.diag([0.03, -0.02, 0.05]), centre),
                           None)
    cell = (tuple(centre), 8.0)
    out["cell u0 (a/r)^0.5"] = ("cell", sy.contracting_cell(centre, 8.0, 2.0, 0.5), cell)
    return out


def exact_gradients(fibres, shape):
    """Derivative of the noise-free image (photon counts) per voxel of translation, z, y, x."""
    return [PHOTONS * g for g in sy.image_gradients(fibres, shape, VOXEL, psf_sigma_um=PSF)]


def evaluate(res, truth, crb_ctx, label, case, kind, cell=None, fibres=None):
    vs = np.array(VOXEL)
    z, y, x = np.meshgrid(*res.grid, indexing="ij")
    true = np.stack(truth(z, y, x)).astype(np.float64)
    err = ((res.u - true) / vs[:, None, None, None])[:, res.valid]
    t = res.info["timings"]
    hist = res.info["history"]
    row = {"setting": label, "case": case, "kind": kind,
           "valid_fraction": float(res.valid.mean()), "n_points": int(res.valid.size),
           "converged": res.converged, "iterations": res.info["total_iterations"],
           "time_s": t["total_s"], "compile_s": t["compile_s"],
           "time_per_point_ms": 1e3 * t["total_s"] / res.valid.size,
           "warp_per_iter_s": t["warp_s"] / len(hist), "fft_per_iter_s": t["fft_s"] / len(hist),
           # Everything an iteration spends measuring the increment (FFT path: extraction,
           # FFTs and peaks; Gauss-Newton path: its sums and solves).
           "measure_per_iter_s": sum(t.get(k, 0.0) for k in ("extract_s", "fft_s", "peak_s",
                                                             "gn_s")) / len(hist),
           "gn_iterations": sum(h.get("method") == "gauss-newton" for h in hist),
           "window": "x".join(map(str, res.settings.window)),
           "spacing": "x".join(map(str, res.settings.spacing)),
           "interpolation": res.settings.interpolation,
           "subpixel": res.settings.subpixel,
           "refine": res.settings.refine}
    clean, var, grads = crb_ctx
    w = np.array(res.settings.window)
    centres = [np.round(g / v - (wa - 1) / 2).astype(np.int64)
               for g, v, wa in zip(res.grid, vs, w, strict=True)]
    sz, sy_, sx = np.meshgrid(*centres, indexing="ij")
    starts = np.stack([sz[res.valid], sy_[res.valid], sx[res.valid]], axis=1)
    bound, pan = np.full((2, 0, 3), np.nan)
    if len(starts):
        bound = cramer_rao_bound(clean, np.sqrt(var), starts, w, gradients=grads)
        m = subset_moments(clean, starts, w, variance=var)
        with np.errstate(divide="ignore"):
            pan = np.sqrt(2.0 * m[:, 5:6] / (np.prod(w) * m[:, 2:5]))
    for a, name in enumerate("zyx"):
        e = err[a]
        row[f"bias_{name}"] = float(np.mean(e)) if e.size else np.nan
        row[f"rms_{name}"] = float(np.sqrt(np.mean(e ** 2))) if e.size else np.nan
        row[f"random_{name}"] = float(np.std(e)) if e.size else np.nan
        row[f"crb_{name}"] = float(np.sqrt(np.mean(bound[:, a] ** 2))) if e.size else np.nan
        row[f"crb_pan_{name}"] = float(np.median(pan[:, a])) if e.size else np.nan
    row["rms_3d"] = float(np.sqrt(np.mean(np.sum(err ** 2, axis=0)))) if err.size else np.nan
    # Around a cell a subset averages a field that changes direction across it; the points
    # whose subset box stays clear of the cell are the fair test of the method itself.
    row["rms_3d_clear"], row["n_clear"], row["rms_3d_window_mean"] = np.nan, 0, np.nan
    if cell is not None and fibres is not None and err.size:
        # What a subset can resolve: the true field averaged over the fibre points inside
        # its window (the texture the correlation matches).
        pts_f = fibres.points
        true_f = np.stack(truth(pts_f[:, 0], pts_f[:, 1], pts_f[:, 2]), axis=1)
        h = (w - 1) / 2 * vs
        centres_um = np.stack([z[res.valid], y[res.valid], x[res.valid]], axis=1)
        mean_true = np.full_like(centres_um, np.nan)
        for k, c in enumerate(centres_um):
            inside = np.all(np.abs(pts_f - c) <= h, axis=1)
            if inside.any():
                mean_true[k] = true_f[inside].mean(axis=0)
        d = (res.u[:, res.valid].T - mean_true) / vs
        row["rms_3d_window_mean"] = float(np.sqrt(np.nanmean(np.sum(d ** 2, axis=1))))
    if cell is not None:
        c_um, a_um = np.asarray(cell[0]), cell[1]
        h = (w - 1) / 2 * vs
        pts = np.stack([z[res.valid], y[res.valid], x[res.valid]], axis=1)
        nearest = np.clip(c_um, pts - h, pts + h)
        clear = np.linalg.norm(nearest - c_um, axis=1) > a_um
        row["n_clear"] = int(clear.sum())
        if clear.any():
            row["rms_3d_clear"] = float(np.sqrt(np.mean(np.sum(err[:, clear] ** 2, axis=0))))
    for suffix in ("", "_pan"):
        row[f"random_over_crb{suffix}"] = float(np.mean(
            [row[f"random_{a}"] / row[f"crb{suffix}_{a}"] for a in "zyx"]))
    return row


def pareto_plot(table: pd.DataFrame, path: Path) -> None:
    sub = (table[table.kind == "subvoxel"].groupby("setting")
           .agg(rms_3d=("rms_3d", "mean"), time_s=("time_s", "mean")).reset_index())
    fig = Figure(figsize=(7.5, 5))
    ax = fig.subplots()
    ax.scatter(sub.time_s, sub.rms_3d, color="tab:blue")
    for r in sub.itertuples():
        ax.annotate(r.setting, (r.time_s, r.rms_3d), fontsize=7, xytext=(3, 3),
                    textcoords="offset points")
    front = sub.sort_values("time_s")
    front = front[front.rms_3d <= front.rms_3d.cummin()]
    ax.step(front.time_s, front.rms_3d, where="post", color="tab:red", lw=1,
            label="Pareto front")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("time per correlation (s, compile excluded)")
    ax.set_ylabel("RMS error |u - u_true| (voxels)")
    ax.set_title("Sub-voxel translations, 64x128x128 fibre volumes, 200 photons")
    ax.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/dvc_accuracy"))
    p.add_argument("--shape", type=int, nargs=3, default=(64, 128, 128))
    p.add_argument("--fractions", type=float, nargs="+", default=(0.0, 0.25, 0.5, 0.75))
    p.add_argument("--bleach", type=float, default=0.0,
                   help="fraction of fibre signal lost in the deformed volume")
    p.add_argument("--quick", action="store_true", help="64x64x64, two fractions, presets")
    args = p.parse_args(argv)
    shape = tuple(args.shape)
    fractions = args.fractions
    grid_runs = GRID_RUNS
    if args.quick:
        shape, fractions, grid_runs = (64, 64, 64), (0.25, 0.5), []
    args.out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    fib0, clean, ref = scene(shape)
    grads = exact_gradients(fib0, shape)
    rows = []
    # Compile (or load) the kernels once, outside every timed run.
    correlate(ref, ref, voxel_size=VOXEL, settings="fast")
    for case, (kind, disp, exclude) in cases(shape, fractions).items():
        if exclude is not None:
            fib, clean_c, ref_c = scene(shape, exclude=exclude)
            grads_c = exact_gradients(fib, shape)
        else:
            fib, clean_c, ref_c, grads_c = fib0, clean, ref, grads
        dfm = sy.render(fib, shape, VOXEL, psf_sigma_um=PSF, photons=PHOTONS,
                        read_noise=READ_NOISE, bleach=args.bleach, displacement=disp, seed=7)
        crb_ctx = (PHOTONS * clean_c.astype(np.float64),
                   PHOTONS * clean_c.astype(np.float64) + READ_NOISE ** 2,
                   grads_c)
        runs = PRESET_RUNS + (grid_runs if kind == "subvoxel" else [])
        for label, kw in runs:
            kw = dict(kw)
            preset = kw.pop("preset", "balanced")
            kw = {**PINNED[preset], **kw}
            res = correlate(ref_c, dfm, voxel_size=VOXEL, settings=preset, **kw)
            rows.append(evaluate(res, disp, crb_ctx, label, case, kind, cell=exclude,
                                 fibres=fib))
            r = rows[-1]
            print(f"{case:22s} {label:22s} bias(z,y,x)=({r['bias_z']:+.4f},{r['bias_y']:+.4f},"
                  f"{r['bias_x']:+.4f}) rms3d={r['rms_3d']:.4f} random/CRB="
                  f"{r['random_over_crb']:.2f} (Pan {r['random_over_crb_pan']:.2f}) "
                  f"valid={r['valid_fraction']:.2f} "
                  f"t={r['time_s']:.2f}s", flush=True)
    table = pd.DataFrame(rows)
    with atomic_path(args.out / "results.csv") as tmp:
        table.to_csv(tmp, index=False, float_format="%.6g")
    pareto_plot(table, args.out / "pareto.png")

    pd.set_option("display.width", 200)
    pd.set_option("display.max_columns", 30)
    sub = table[table.kind == "subvoxel"]
    summary = sub.groupby("setting", sort=False).agg(
        rms_3d=("rms_3d", "mean"),
        random_over_crb=("random_over_crb", "mean"),
        random_over_crb_pan=("random_over_crb_pan", "mean"), time_s=("time_s", "mean"),
        ms_per_point=("time_per_point_ms", "mean"), warp_iter_s=("warp_per_iter_s", "mean"),
        fft_iter_s=("fft_per_iter_s", "mean"), measure_iter_s=("measure_per_iter_s", "mean"),
        valid=("valid_fraction", "mean"))
    worst_bias = sub.assign(b=sub[["bias_z", "bias_y", "bias_x"]].abs().max(axis=1))
    summary.insert(0, "bias_max", worst_bias.groupby("setting", sort=False)["b"].max())
    summary["warp/fft"] = summary.warp_iter_s / summary.fft_iter_s
    summary["warp/measure"] = summary.warp_iter_s / summary.measure_iter_s
    print("\nSub-voxel translations (mean over fractions; bias_max = worst |mean error| of any "
          "axis and fraction, voxels):")
    print(summary.round(4).to_string())
    other = table[table.kind != "subvoxel"][["case", "setting", "bias_z", "bias_y", "bias_x",
                                            "rms_3d", "rms_3d_clear", "n_clear",
                                            "rms_3d_window_mean",
                                            "random_over_crb", "valid_fraction", "converged",
                                            "time_s"]]
    print("\nOther fields:")
    print(other.round(4).to_string(index=False))
    print(f"\nwrote {args.out / 'results.csv'} and {args.out / 'pareto.png'} "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
