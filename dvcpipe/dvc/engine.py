"""Iterative FFT digital volume correlation with symmetric image warping.

Public surface
--------------
PRESETS : dict name -> settings ("fast", "balanced", "accurate")
REFINEMENTS : the increment estimators after the first iterations ("fft", "hybrid",
    "gauss-newton"; the `refine` option)
correlate(reference, deformed, *, voxel_size, preset, ...) -> DisplacementField
make_grid(shape, window, spacing) -> Grid, the subset layout correlate uses (voxels)

The method (one pass per window size, coarse to fine):

1. interpolate the (smoothed) grid field to every voxel (trilinear, linear beyond the outer
   points);
2. warp both volumes symmetrically, reference at x - u/2 and deformed at x + u/2 (quintic or
   cubic B-spline, or trilinear; trilinear in the coarse passes, which only seed the final
   one), so each pair of subsets is centred on the same material;
3. batched FFT ZNCC of every subset pair; the integer peak plus a sub-voxel estimate is the
   increment of u (with ``refine="gauss-newton"`` or ``"hybrid"``, once the last increment
   was below half a voxel everywhere, a Gauss-Newton step of the zero-lag ZNCC per subset
   instead, `dvcpipe.dvc.refine`: no FFT);
4. subsets without texture (standard deviation below `texture` times the image noise),
   saturated, mostly masked or outside the volume, or with a peak below `min_quality` are
   invalid; valid points pass a normalised median test, outliers are replaced by their
   neighbours' median; invalid points are filled from their neighbours for the next warp;
5. repeat until the RMS change of the field over valid points is below `tolerance` voxels
   (converged) or `max_iterations` is reached (not converged). The predictor that warps the
   volumes is smoothed over about one window (binomial passes; linear fields pass
   unchanged), the reported field is predictor plus measured increment.

Because both volumes are warped, the field found is the displacement of the material point
that sits halfway, x - u/2; at the end it is mapped to the reference configuration,
u_ref(X) = u_mid(X + u_ref/2), to first order in the displacement gradient.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from dvcpipe.dvc import fft as _fft
from dvcpipe.dvc import outliers as _outliers
from dvcpipe.dvc import refine as _refine
from dvcpipe.dvc import subpixel as _subpixel
from dvcpipe.dvc import warp as _warp
from dvcpipe.dvc.field import DisplacementField
from dvcpipe.dvc.noise import estimate_noise
from dvcpipe.errors import InputError

__all__ = ["PRESETS", "REFINEMENTS", "Grid", "correlate", "make_grid"]


@dataclass(frozen=True)
class Settings:
    """Resolved correlation settings (windows and spacings in voxels, per axis z, y, x)."""

    window: tuple[int, int, int]
    spacing: tuple[int, int, int]
    passes: tuple[int, ...]
    coarse_iterations: int
    max_iterations: int
    tolerance: float
    interpolation: str
    subpixel: str
    min_quality: float
    texture: float
    min_coverage: float
    max_saturated: float
    median_eps: float
    median_threshold: float
    memory_mb: float
    refine: str
    presmooth: tuple[float, float, float]


_COMMON: dict[str, Any] = {
    "coarse_iterations": 3,
    "min_quality": 0.3,
    "texture": 1.5,
    "min_coverage": 0.5,
    "max_saturated": 0.25,
    "median_eps": 0.1,
    "median_threshold": 2.0,
    "memory_mb": 256.0,
    "refine": "fft",
    "presmooth": 0.0,
}

#: Increment estimators once the warp is within `_GN_CAPTURE` voxels: "gauss-newton", a step
#: of the zero-lag ZNCC per subset from image gradients (no FFT, `dvcpipe.dvc.refine`);
#: "fft" (the default), the FFT correlation in every iteration; "hybrid", Gauss-Newton until
#: converged, then one FFT iteration. The FFT's sub-voxel fit undershoots (about 0.7 of the
#: residual), so its result leans towards the smoothed predictor: that lowers the random
#: error of a smooth field (Gauss-Newton's is 1.2x higher on 32^3 subsets, 1.7x on 16^3,
#: measured) at the price of some spatial smoothing; Gauss-Newton costs a fraction of an
#: FFT iteration, so the iterations after the first cost about one warp.
REFINEMENTS = ("gauss-newton", "hybrid", "fft")

# Largest increment (voxels, any axis, any valid point) of an iteration after which the
# next one may use the Gauss-Newton step: its linearisation holds well within one voxel
# for confocal images blurred over a voxel or more.
_GN_CAPTURE = 0.5

#: Named settings. Windows and spacings in voxels; `passes` are the window multiples of
#: the coarse-to-fine passes (the last is 1, the final window); `tolerance` in voxels.
PRESETS: dict[str, dict[str, Any]] = {
    "fast": {**_COMMON, "window": 24, "spacing": 12, "passes": (2, 1), "max_iterations": 3,
             "tolerance": 0.02, "interpolation": "linear", "subpixel": "gaussian"},
    "balanced": {**_COMMON, "window": 32, "spacing": 16, "passes": (2, 1),
                 "max_iterations": 8, "tolerance": 0.005, "interpolation": "cubic",
                 "subpixel": "gaussian"},
    "accurate": {**_COMMON, "window": 32, "spacing": 8, "passes": (4, 2, 1),
                 "max_iterations": 15, "tolerance": 0.001, "interpolation": "quintic",
                 "subpixel": "quadratic"},
}


def _triple_int(value, name: str, minimum: int) -> tuple[int, int, int]:
    arr = np.broadcast_to(np.asarray(value), (3,)) if np.ndim(value) <= 1 else None
    if arr is None or arr.shape != (3,) or not np.all(np.isfinite(arr.astype(float))):
        raise InputError(f"{name} must be an int or three ints (z, y, x), got {value!r}")
    if np.any(arr.astype(float) != np.round(arr.astype(float))):
        raise InputError(f"{name} must be whole voxels, got {value!r}")
    out = tuple(int(v) for v in arr)
    if min(out) < minimum:
        raise InputError(f"{name} must be at least {minimum} voxel(s) on every axis, "
                         f"got {out}")
    return out


def _volume(x, name: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 3:
        raise InputError(f"{name} must be a 3D (z, y, x) array, got {arr.ndim}D shape "
                         f"{arr.shape}")
    if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
            or arr.dtype == bool):
        raise InputError(f"{name} must hold real numbers, got dtype {arr.dtype}")
    # float32 without a copy when it already is; nothing below writes into it.
    vol = np.asarray(arr, dtype=np.float32)
    bad = int(vol.size - np.count_nonzero(np.isfinite(vol)))
    if bad:
        raise InputError(f"{name} holds {bad} NaN/Inf voxel(s); mask or repair them first")
    return vol


def resolve_settings(shape: Sequence[int], preset: str, overrides: Mapping[str, Any]) -> Settings:
    """Merge a preset with explicit overrides and check them against the volume shape."""
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    merged = {**PRESETS[preset], **{k: v for k, v in overrides.items() if v is not None}}
    window = _triple_int(merged["window"], "window", 4)
    spacing = _triple_int(merged["spacing"], "spacing", 1)
    for axis, w, n in zip("zyx", window, shape, strict=True):
        if w > n:
            raise InputError(f"window {window} is larger than the volume {tuple(shape)} "
                             f"along {axis}; pass a smaller window")
    if merged["interpolation"] not in _warp.INTERPOLATIONS:
        raise InputError(f"interpolation must be one of {sorted(_warp.INTERPOLATIONS)}, "
                         f"got {merged['interpolation']!r}")
    if merged["subpixel"] not in _subpixel.ESTIMATORS:
        raise InputError(f"subpixel must be one of {_subpixel.ESTIMATORS}, "
                         f"got {merged['subpixel']!r}")
    if int(merged["max_iterations"]) < 1:
        raise InputError(f"max_iterations must be >= 1, got {merged['max_iterations']}")
    if not float(merged["tolerance"]) > 0:
        raise InputError(f"tolerance must be > 0 voxels, got {merged['tolerance']}")
    if not -1.0 <= float(merged["min_quality"]) <= 1.0:
        raise InputError(f"min_quality must be in [-1, 1], got {merged['min_quality']}")
    if merged["refine"] not in REFINEMENTS:
        raise InputError(f"refine must be one of {REFINEMENTS}, got {merged['refine']!r}")
    presmooth = np.broadcast_to(np.asarray(merged["presmooth"], dtype=float), (3,)) if (
        np.ndim(merged["presmooth"]) <= 1 and np.size(merged["presmooth"]) in (1, 3)) else None
    if presmooth is None or not np.all(np.isfinite(presmooth)) or np.any(presmooth < 0):
        raise InputError(f"presmooth must be one or three Gaussian sds >= 0 (voxels, z, y, x), "
                         f"got {merged['presmooth']!r}")
    passes = tuple(int(p) for p in merged["passes"])
    if not passes or min(passes) < 1 or passes[-1] != 1:
        raise InputError(f"passes must be window multiples ending with 1, got {passes}")
    return Settings(
        window=window, spacing=spacing, passes=passes,
        coarse_iterations=int(merged["coarse_iterations"]),
        max_iterations=int(merged["max_iterations"]), tolerance=float(merged["tolerance"]),
        interpolation=str(merged["interpolation"]), subpixel=str(merged["subpixel"]),
        min_quality=float(merged["min_quality"]), texture=float(merged["texture"]),
        min_coverage=float(merged["min_coverage"]),
        max_saturated=float(merged["max_saturated"]), median_eps=float(merged["median_eps"]),
        median_threshold=float(merged["median_threshold"]),
        memory_mb=float(merged["memory_mb"]), refine=str(merged["refine"]),
        presmooth=tuple(float(v) for v in presmooth))


@dataclass(frozen=True)
class Grid:
    """Subset layout of one pass: first voxel of the subsets and their centres (voxels)."""

    window: tuple[int, int, int]
    spacing: tuple[int, int, int]
    starts: tuple[np.ndarray, np.ndarray, np.ndarray]

    @property
    def centres(self) -> tuple[np.ndarray, ...]:
        # The geometric centre of an even window lies between two voxels.
        return tuple(s + (w - 1) / 2.0 for s, w in zip(self.starts, self.window, strict=True))

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(len(s) for s in self.starts)

    def all_starts(self) -> np.ndarray:
        z, y, x = np.meshgrid(*self.starts, indexing="ij")
        return np.stack([z.ravel(), y.ravel(), x.ravel()], axis=1).astype(np.int64)


def make_grid(shape: Sequence[int], window: Sequence[int], spacing: Sequence[int]) -> Grid:
    """Subsets of `window` every `spacing` voxels, inside the volume, centred in it."""
    starts = []
    for n, w, s in zip(shape, window, spacing, strict=True):
        span = n - w
        m = span // s + 1
        offset = (span - (m - 1) * s) // 2
        starts.append(offset + s * np.arange(m, dtype=np.int64))
    return Grid(tuple(int(w) for w in window), tuple(int(s) for s in spacing), tuple(starts))


def _passes(shape, settings: Settings) -> list[Grid]:
    grids: list[Grid] = []
    for f in settings.passes:
        window = tuple(min(f * w, n) for w, n in zip(settings.window, shape, strict=True))
        spacing = tuple(f * s for s in settings.spacing)
        grid = make_grid(shape, window, spacing)
        if grids and grids[-1].window == grid.window:
            grids[-1] = grid
        else:
            grids.append(grid)
    return grids


def _grid_geometry(grid: Grid):
    centres = grid.centres
    origin = [c[0] for c in centres]
    step = [float(s) for s in grid.spacing]
    return origin, step


def _resample(u: np.ndarray, src: Grid, dst: Grid) -> np.ndarray:
    origin, step = _grid_geometry(src)
    return _warp.grid_to_points(u, origin, step, dst.centres).astype(np.float64)


def _dense(u: np.ndarray, grid: Grid, shape) -> np.ndarray:
    origin, step = _grid_geometry(grid)
    return _warp.grid_to_points(u, origin, step, [np.arange(n, dtype=np.float64)
                                                  for n in shape])


def _midpoint_to_reference(u_mid: np.ndarray, grid: Grid) -> np.ndarray:
    # Solve u_ref = u_mid(X + u_ref / 2) to first order: (I - G/2) u_ref = u_mid, where G is
    # the gradient of u_mid (exact for a homogeneous deformation).
    g = np.zeros((*grid.shape, 3, 3))
    for j in range(3):
        if grid.shape[j] > 1:
            for i in range(3):
                g[..., i, j] = np.gradient(u_mid[i], float(grid.spacing[j]), axis=j)
    lhs = np.eye(3) - 0.5 * g
    rhs = np.moveaxis(u_mid, 0, -1)[..., None]
    return np.moveaxis(np.linalg.solve(lhs, rhs)[..., 0], -1, 0)


def _warm_up() -> float:
    """Load or compile every kernel on tiny inputs; returns the seconds it took."""
    t0 = time.perf_counter()
    z3 = np.zeros((2, 2, 2), dtype=np.float32)
    f3 = np.zeros((3, 2, 2, 2), dtype=np.float32)
    for name in _warp.INTERPOLATIONS:
        _warp.warp(z3, f3, 0.5, interpolation=name)
    _warp.grid_to_points(np.zeros((3, 1, 1, 1)), [0, 0, 0], [1, 1, 1],
                         [np.zeros(2)] * 3)
    _fft.zncc_peaks(z3, z3, np.zeros((1, 3), dtype=np.int64), (2, 2, 2))
    _refine.gauss_newton(z3, z3, [np.zeros(1, dtype=np.int64)] * 3, (2, 2, 2))
    _outliers.median_test(np.zeros((3, 1, 1, 1)), np.ones((1, 1, 1), dtype=bool))
    return time.perf_counter() - t0


def _initial_on(initial: DisplacementField, grid: Grid, voxel_size: np.ndarray) -> np.ndarray:
    coords = [np.asarray(g, dtype=np.float64) / voxel_size[a]
              for a, g in enumerate(initial.grid)]
    origin, step = [], []
    for a, c in enumerate(coords):
        d = np.diff(c)
        if len(c) > 1 and not np.allclose(d, d[0], rtol=1e-6, atol=1e-9):
            raise InputError(f"initial field's grid is not regular along {'zyx'[a]}")
        origin.append(c[0])
        step.append(d[0] if len(c) > 1 else 1.0)
    u = np.asarray(initial.u, dtype=np.float64) / voxel_size[:, None, None, None]
    valid = initial.valid & np.all(np.isfinite(u), axis=0)
    u = _outliers.fill_invalid(np.nan_to_num(u), valid)
    return _warp.grid_to_points(u, origin, step, grid.centres).astype(np.float64)


def correlate(
    reference: np.ndarray,
    deformed: np.ndarray,
    *,
    voxel_size: Sequence[float] = (1.0, 1.0, 1.0),
    preset: str = "balanced",
    window: int | Sequence[int] | None = None,
    spacing: int | Sequence[int] | None = None,
    subpixel: str | None = None,
    interpolation: str | None = None,
    max_iterations: int | None = None,
    tolerance: float | None = None,
    mask: np.ndarray | None = None,
    initial: DisplacementField | None = None,
    min_quality: float | None = None,
    progress: bool = False,
    **options: Any,
) -> DisplacementField:
    """Displacement field between two volumes by iterative, warped FFT correlation.

    Parameters
    ----------
    reference, deformed : array_like, shape (nz, ny, nx)
        The volumes, axis order (z, y, x), any real dtype (used as float32; never modified).
    voxel_size : (dz, dy, dx)
        Voxel size in µm.
    preset : {"fast", "balanced", "accurate"}
        Default settings (see `PRESETS`); the arguments below override them.
    window : int or (wz, wy, wx), optional
        Final subset edge in voxels (anisotropic voxels: choose wz smaller for cubic µm).
    spacing : int or (sz, sy, sx), optional
        Grid spacing in voxels.
    subpixel : {"gaussian", "quadratic"}, optional
        Sub-voxel peak estimator: 3-point Gaussian per axis, or least-squares quadric over
        the 27-neighbourhood.
    interpolation : {"quintic", "cubic", "linear"}, optional
        Image interpolation for warping: quintic or cubic B-spline, or trilinear.
    max_iterations : int, optional
        Iteration cap of the final pass.
    tolerance : float, optional
        Convergence threshold on the RMS change of the field between iterations over valid
        points, in voxels.
    mask : array_like of bool, shape (nz, ny, nx), optional
        True marks voxels of the reference (e.g. the cell) left out of every subset; grid
        points inside the mask are invalid.
    initial : DisplacementField, optional
        Starting guess (µm, any regular grid); replaces the coarse passes.
    min_quality : float, optional
        Smallest accepted ZNCC peak height.
    progress : bool
        Show a progress bar over iterations.
    **options
        Advanced settings of `PRESETS` entries: passes, coarse_iterations, texture,
        min_coverage, max_saturated, median_eps, median_threshold, memory_mb, refine
        (one of `REFINEMENTS`: "fft", the default, "hybrid" or "gauss-newton"), and
        presmooth (Gaussian sd in voxels, one or (z, y, x), applied to both volumes before
        correlating; for images sampled more coarsely than about one voxel per PSF sd).

    Returns
    -------
    DisplacementField
        `grid` in µm (grid_z = iz * dz, subset centres), `u` (3, nz, ny, nx) in µm (position
        in `deformed` minus position in `reference`; NaN where invalid), `quality` (ZNCC
        peak), `valid`, and `info` with "converged", "iterations", "history" (one dict per
        iteration, with the increment "method" it used), "settings", "noise", "timings"
        (seconds; "compile_s" is numba's load or compile time, kept apart from "total_s").

    Raises
    ------
    InputError
        Shapes differ, an input is not 3D or holds NaN/Inf, the window exceeds the volume,
        the spacing is below one voxel, or a setting is out of range.

    Examples
    --------
    >>> from dvcpipe import synthetic
    >>> shape, vs = (32, 48, 48), (1.0, 1.0, 1.0)
    >>> fib = synthetic.fibre_network(shape, vs, seed=0)
    >>> ref = synthetic.render(fib, shape, vs, psf_sigma_um=1.0, seed=1)
    >>> dfm = synthetic.render(fib, shape, vs, psf_sigma_um=1.0, seed=2,
    ...                        displacement=synthetic.translation((0.3, -1.2, 2.5)))
    >>> res = correlate(ref, dfm, voxel_size=vs, window=16, spacing=8)
    >>> [round(float(np.nanmedian(c)), 1) for c in res.u]
    [0.3, -1.2, 2.5]
    """
    t_start = time.perf_counter()
    ref = _volume(reference, "reference")
    dfm = _volume(deformed, "deformed")
    if ref.shape != dfm.shape:
        raise InputError(f"reference {ref.shape} and deformed {dfm.shape} shapes differ")
    vs = np.asarray(voxel_size, dtype=np.float64)
    if vs.shape != (3,) or not np.all(np.isfinite(vs)) or np.any(vs <= 0):
        raise InputError(f"voxel_size must be three positive numbers (dz, dy, dx) µm, "
                         f"got {voxel_size!r}")
    unknown = set(options) - set(_COMMON) - {"passes"}
    if unknown:
        raise InputError(f"unknown correlate option(s) {sorted(unknown)}")
    settings = resolve_settings(ref.shape, preset, {
        "window": window, "spacing": spacing, "subpixel": subpixel,
        "interpolation": interpolation, "max_iterations": max_iterations,
        "tolerance": tolerance, "min_quality": min_quality, **options})
    maskf = None
    if mask is not None:
        m = np.asarray(mask)
        if m.shape != ref.shape:
            raise InputError(f"mask shape {m.shape} differs from the volumes' {ref.shape}")
        if m.dtype != bool:
            raise InputError(f"mask must be boolean (True = excluded), got dtype {m.dtype}")
        maskf = m.astype(np.float32)
    if initial is not None and not isinstance(initial, DisplacementField):
        raise InputError("initial must be a DisplacementField or None")

    compile_s = _warm_up()
    t0 = time.perf_counter()
    timings = dict.fromkeys(("prefilter_s", "field_s", "warp_s", "extract_s", "fft_s",
                             "peak_s", "gn_s", "validate_s"), 0.0)
    if any(settings.presmooth):
        # Undersampled images (PSF sd below about one voxel) alias: a sub-voxel shift of the
        # fibres is not a shift of the sampled image, and interpolating it biases sub-voxel
        # displacements (the demo's 0.6-voxel PSF: 5 % high at 0.25 voxel). A Gaussian
        # low-pass of both volumes moves the weight of the match to well-sampled
        # frequencies, at some cost in random error. New arrays: the inputs stay untouched.
        from scipy.ndimage import gaussian_filter

        ref = gaussian_filter(ref, settings.presmooth, output=np.float32, mode="nearest")
        dfm = gaussian_filter(dfm, settings.presmooth, output=np.float32, mode="nearest")
    noise = (estimate_noise(ref), estimate_noise(dfm))
    lo, hi = float(min(ref.min(), dfm.min())), float(max(ref.max(), dfm.max()))
    floor = 1e-6 * (hi - lo)
    # A clipped detector piles voxels up at its maximum; only then is "saturated" defined.
    at_max = np.count_nonzero(ref == ref.max()) + np.count_nonzero(dfm == dfm.max())
    saturation = hi if at_max > 1e-3 * ref.size else np.inf
    order = _warp.INTERPOLATIONS[settings.interpolation]
    src_ref, src_dfm = _warp.prefilter(ref, order), _warp.prefilter(dfm, order)
    timings["prefilter_s"] = time.perf_counter() - t0

    grids = _passes(ref.shape, settings)
    if initial is not None:
        grids = grids[-1:]
        u = _initial_on(initial, grids[0], vs)
    else:
        u = np.zeros((3, *grids[0].shape))
    caps = [settings.coarse_iterations] * (len(grids) - 1) + [settings.max_iterations]
    history: list[dict[str, Any]] = []
    converged = False
    bar = tqdm(total=sum(caps), desc="correlate", unit="it", disable=not progress)
    prev_grid = grids[0]
    quality = valid = None
    # The Gauss-Newton step needs the warp within its capture range: an FFT iteration first,
    # and again after any iteration that moved a point by more than that.
    gn_possible = settings.refine != "fft"
    use_gn = polish = False
    try:
        for p, (grid, cap) in enumerate(zip(grids, caps, strict=True)):
            if grid is not prev_grid:
                u = _resample(u, prev_grid, grid)
            prev_grid = grid
            final = p == len(grids) - 1
            starts = grid.all_starts()
            smoothing = [max(1, round(w / sp))
                         for w, sp in zip(grid.window, grid.spacing, strict=True)]
            n_window = float(np.prod(grid.window))
            for it in range(cap):
                first = p == 0 and it == 0 and initial is None
                # Full search first; afterwards the increment is small and a narrow search
                # keeps noise peaks far from the current estimate out.
                max_lag = [max(1, min(w // 2, (f - 1) // 2)) if first else max(2, w // 4)
                           for w, f in zip(grid.window, _fft.fft_shape(grid.window),
                                           strict=True)]
                ti = time.perf_counter()
                # The warp uses a filtered predictor: overlapping subsets cannot see a
                # grid-Nyquist error, which would otherwise random-walk from iteration to
                # iteration (Schrijer & Scarano 2008), and noise varying inside one window
                # would distort the subset. Smoothing over about one window keeps the warp
                # of each subset close to its mean translation and gradient. The
                # measurement stays unfiltered: predictor plus the increment against it.
                predictor = _outliers.smooth(u, smoothing)
                dense = _dense(predictor, grid, ref.shape)
                tw = time.perf_counter()
                # Coarse passes only seed the final one: trilinear warping is enough there.
                if final:
                    interp, pair = settings.interpolation, (src_ref, src_dfm)
                else:
                    interp, pair = "linear", (ref, dfm)
                a = _warp.warp(pair[0], dense, -0.5, interpolation=interp)
                b = _warp.warp(pair[1], dense, 0.5, interpolation=interp)
                centre_masked = np.zeros(grid.shape, dtype=bool)
                if maskf is not None:
                    mw = _warp.warp(maskf, dense, -0.5, interpolation="linear")
                    # Any overlap with the mask excludes a voxel: the mask's edge blurs in
                    # the interpolated images. NaN (outside the volume) is excluded too.
                    excluded = ~(mw <= 0.0)
                    a[excluded] = np.nan
                    idx = np.ix_(*[np.clip(np.round(c).astype(int), 0, n - 1)
                                   for c, n in zip(grid.centres, ref.shape, strict=True)])
                    centre_masked = excluded[idx]
                tc = time.perf_counter()
                method = "gauss-newton" if use_gn else "fft"
                if use_gn:
                    res = _refine.gauss_newton(a, b, grid.starts, grid.window,
                                               saturation=saturation, max_step=1.0)
                    measured, sub_ok, peak = res.du, res.ok, res.peak
                    at_edge = np.zeros(len(starts), dtype=bool)
                else:
                    res = _fft.zncc_peaks(a, b, starts, grid.window, max_lag=max_lag,
                                          saturation=saturation,
                                          memory_mb=settings.memory_mb)
                    offset, sub_ok = _subpixel.subvoxel(res.neighbourhood, settings.subpixel)
                    measured, peak = res.lag + offset, res.peak
                    at_edge = np.any(np.abs(res.lag) >= np.asarray(max_lag), axis=1)
                tv = time.perf_counter()
                del a, b, dense
                st = res.stats
                n_used = st[:, _fft.N_USED]
                with np.errstate(invalid="ignore", divide="ignore"):
                    sat_frac = st[:, _fft.N_SATURATED] / np.maximum(n_used, 1)
                textured = ((st[:, _fft.STD_A] > max(settings.texture * noise[0], floor))
                            & (st[:, _fft.STD_B] > max(settings.texture * noise[1], floor)))
                ok = (textured & sub_ok & ~at_edge
                      & (n_used >= settings.min_coverage * n_window)
                      & (sat_frac <= settings.max_saturated)
                      & (peak >= settings.min_quality))
                ok = ok.reshape(grid.shape) & ~centre_masked
                du = np.where(ok[None], np.nan_to_num(measured).T.reshape(3, *grid.shape),
                              0.0)
                u_new = predictor + du
                # Far from convergence the measurements scatter more (peaks of partly
                # overlapping subsets): the accepted fluctuation grows with the increment.
                step = np.sqrt(np.sum(du[:, ok] ** 2, axis=0))
                eps = max(settings.median_eps, 0.1 * float(np.median(step)) if ok.any() else 0)
                outlier, med = _outliers.median_test(u_new, ok, eps=eps,
                                                     threshold=settings.median_threshold)
                u_new = np.where(outlier[None], med, u_new)
                valid = ok & ~outlier
                u_new = _outliers.fill_invalid(u_new, valid)
                change = u_new - u
                u = u_new
                quality = np.where(n_used > 0, peak, np.nan).reshape(grid.shape)
                # A subset the Gauss-Newton step could not serve (ill-posed, or a step beyond
                # its range) while textured asks for the FFT again.
                lost = (use_gn and bool(np.any(
                    (~sub_ok & textured & (n_used >= settings.min_coverage * n_window))
                    .reshape(grid.shape) & ~centre_masked)))
                use_gn = (gn_possible and not lost and bool(ok.any())
                          and float(np.max(np.abs(du[:, ok]))) < _GN_CAPTURE)
                n_valid = int(valid.sum())
                rms = (float(np.sqrt(np.mean(np.sum(change[:, valid] ** 2, axis=0))))
                       if n_valid else float("nan"))
                residual = (float(np.mean(1.0 - quality[valid])) if n_valid
                            else float("nan"))
                te = time.perf_counter()
                timings["field_s"] += tw - ti
                timings["warp_s"] += tc - tw
                for key, value in res.timings.items():
                    timings[key] += value
                timings["validate_s"] += te - tv
                history.append({
                    "pass": p, "iteration": it, "window": list(grid.window),
                    "spacing": list(grid.spacing), "rms_change_vox": rms,
                    "residual": residual, "n_valid": n_valid,
                    "n_outliers": int(outlier.sum()), "n_points": int(ok.size),
                    "method": method, "warp_s": tc - tw,
                    "fft_s": res.timings.get("fft_s", 0.0),
                    "gn_s": res.timings.get("gn_s", 0.0),
                })
                bar.update(1)
                if n_valid == 0:
                    break
                if rms < (settings.tolerance if final else 10 * settings.tolerance):
                    if final and method == "gauss-newton" and settings.refine == "hybrid":
                        # One FFT measurement against the converged warp to finish (see
                        # REFINEMENTS); its change is not held to the tolerance.
                        use_gn, polish = False, True
                        if it + 1 < cap:
                            continue
                    converged = final
                    break
                if polish:
                    converged = True
                    break
    finally:
        bar.close()

    grid = prev_grid
    u_ref = _midpoint_to_reference(u, grid)
    u_um = (u_ref * vs[:, None, None, None]).astype(np.float32)
    u_um[:, ~valid] = np.nan
    grid_um = tuple(c * vs[a] for a, c in enumerate(grid.centres))
    total = time.perf_counter() - t0
    final_iterations = sum(1 for h in history if h["pass"] == len(grids) - 1)
    info = {
        "converged": bool(converged),
        "iterations": final_iterations,
        "total_iterations": len(history),
        "history": history,
        "settings": {**asdict(settings), "preset": preset, "voxel_size": vs.tolist(),
                     "passes_windows": [list(g.window) for g in grids],
                     "initial": initial is not None, "masked": maskf is not None},
        "noise": {"reference": noise[0], "deformed": noise[1]},
        "n_valid": int(valid.sum()),
        "timings": {**timings, "compile_s": compile_s, "total_s": total,
                    "wall_s": time.perf_counter() - t_start},
    }
    return DisplacementField(grid=grid_um, u=u_um, quality=quality, valid=valid, info=info)
