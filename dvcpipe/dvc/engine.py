"""Iterative FFT digital volume correlation with symmetric image warping.

Public surface
--------------
correlate(reference, deformed, *, voxel_size, settings=None, mask=None, initial=None,
          workers=None, progress=False, **overrides) -> DisplacementField
    `settings` a `Settings` or a preset name; any other setting as an override keyword
make_grid(shape, window, spacing) -> Grid, the subset layout correlate uses (voxels)
PRESETS, REFINEMENTS : re-exported from `dvcpipe.dvc.settings`

The method (one pass per window size, coarse to fine, `_pass`; each iteration, `_iteration`,
is `_predict`, `_warp_pair`, `_measure`, `_validate`, `_update`, then the convergence test):

0. without an `initial` field, the dominant translation s of the whole volumes by phase
   correlation (`dvcpipe.dvc.register.preregister`); when it stands out of the noise it
   starts every point, and the deformed volume alone is shifted by it in every warp. The
   first pass's window is sized to find what remains (`capture`: 20 voxels or a quarter of
   the extent without a confident s, a few voxels with one), the passes halve from there;

1. interpolate the (smoothed) grid field to every voxel (trilinear, linear beyond the outer
   points);
2. warp both volumes symmetrically, reference at x - u/2 and deformed at x + u/2 (quintic or
   cubic B-spline, cubic O-MOMS, or trilinear; trilinear in the coarse passes, which only
   seed the final one), so each pair of subsets is centred on the same material;
3. batched FFT ZNCC of every subset pair; the integer peak plus a sub-voxel estimate is the
   increment of u. A point whose last measurement was kept (at the start of a pass: every
   point, when the previous pass ended with increments below half a voxel) has its peak
   next to zero lag: its ZNCC is computed directly at the lags the sub-voxel estimator
   reads (7 for the three-point one, 27 for the quadric; `dvcpipe.dvc.fft.zncc_local`),
   and only where zero lag is not the local maximum does the FFT search run (with
   ``refine="gauss-newton"`` or ``"hybrid"``, once the last increment was below half a
   voxel everywhere, a Gauss-Newton step of the zero-lag ZNCC per subset instead,
   `dvcpipe.dvc.refine`: no FFT);
4. subsets without texture (standard deviation below `texture` times the image noise),
   saturated, mostly masked or outside the volume, or with a peak below `min_quality` or
   below `min_significance` standard deviations (in Fisher's z = atanh ZNCC) of the ZNCC
   two unrelated subsets of these textures reach by chance
   (`dvcpipe.dvc.register.chance_correlation`) are invalid; valid points pass a
   normalised median test, outliers are replaced by their neighbours' median; invalid
   points are filled from their neighbours for the next warp;
5. repeat until the estimated distance from the fixed point (`_remaining_error`: the RMS
   change over the points valid in both iterations, scaled up for a slow contraction) is
   below `tolerance` voxels (converged) or `max_iterations` is reached (not converged).
   The predictor that warps the volumes is smoothed over about one window (binomial
   passes; linear fields pass unchanged), the reported field is predictor plus measured
   increment.

Because both volumes are warped, the field found is the displacement of the material point
that sits halfway, x - (u - s)/2; at the end it is mapped to the reference configuration,
u_ref(X) = u_mid(X + (u_ref - s)/2), to first order in the displacement gradient. Shifting
the deformed volume alone by the drift s keeps that mapping short: split symmetrically, a
drift of 18 voxels moved it by 9, and the first-order mapping of a cell's steep field over
that distance left points next to the cell wrong by up to a voxel.
"""

from __future__ import annotations

import sys
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
from tqdm.auto import tqdm

from dvcpipe.batch import thread_limit
from dvcpipe.dvc import fft as _fft
from dvcpipe.dvc import noise as _noise
from dvcpipe.dvc import outliers as _outliers
from dvcpipe.dvc import refine as _refine
from dvcpipe.dvc import register as _register
from dvcpipe.dvc import subpixel as _subpixel
from dvcpipe.dvc import warp as _warp
from dvcpipe.dvc.field import DisplacementField
from dvcpipe.dvc.grid import Grid, make_grid
from dvcpipe.dvc.settings import (
    PRESETS,
    REFINEMENTS,
    ResolvedSettings,
    Settings,
    resolve_for,
)
from dvcpipe.errors import InputError, check_voxel_size

__all__ = ["PRESETS", "REFINEMENTS", "Grid", "correlate", "make_grid"]

# Largest increment (voxels, any axis, any valid point) of an iteration after which the
# next one may use the Gauss-Newton step: its linearisation holds well within one voxel
# for confocal images blurred over a voxel or more.
_GN_CAPTURE = 0.5
# Largest contraction per iteration used to estimate the remaining error from the last two
# changes: a plateau of the change (noise, a limit cycle) reads as this slow a convergence.
_MAX_CONTRACTION = 0.8
# Voxels beyond a subset that the Gauss-Newton gradients read (`refine._diff`). The warps
# sample the subsets' bounding box (grown by this much where the step may run) and nothing
# else: the FFT and the direct sums read only the subsets.
_GRADIENT_REACH = 2
# First-pass window over the displacement it must find (per axis): the first iteration
# searches half the window, and a subset moved by a third of its edge still shares two
# thirds of its voxels with its partner.
_CAPTURE_WINDOWS = 3.0
# Largest lag (voxels) of the autocorrelations behind the chance ZNCC: fibre and noise
# textures decorrelate within a few voxels, and the triangle weight of a lag d in a window
# w is 1 - d / w.
_CHANCE_LAGS = 16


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


def _passes(shape, settings: ResolvedSettings,
            find: Sequence[float] = (0.0, 0.0, 0.0)) -> list[Grid]:
    """The grids of the coarse-to-fine passes; the first one finds `find` voxels per axis.

    The `passes` multiples of the final window, preceded by doublings of the first one until
    its window is `_CAPTURE_WINDOWS` times `find` along every axis (or the volume's extent):
    the first iteration searches half a window, and a subset shifted by a third of its edge
    still overlaps its partner by two thirds.
    """
    factors = list(settings.passes)
    need = [_CAPTURE_WINDOWS * float(d) for d in find]
    while any(factors[0] * w < r and factors[0] * w < n
              for w, r, n in zip(settings.window, need, shape, strict=True)):
        factors.insert(0, 2 * factors[0])
    grids: list[Grid] = []
    for f in factors:
        window = tuple(min(f * w, n) for w, n in zip(settings.window, shape, strict=True))
        spacing = tuple(f * s for s in settings.spacing)
        grid = make_grid(shape, window, spacing)
        if grids and grids[-1].window == grid.window:
            grids[-1] = grid
        else:
            grids.append(grid)
    return grids


def _to_find(shape, settings: ResolvedSettings, pre: _register.Preregistration | None
             ) -> np.ndarray:
    """Displacement (voxels, per axis) the passes must find around their starting field.

    `capture` voxels, at most a quarter of the extent; after a confident pre-registration
    only what it leaves: its own reading error (a block) and a local field around the drift,
    taken as a quarter of the capture, at least two blocks.
    """
    full = np.minimum(settings.capture, np.asarray(shape, dtype=np.float64) / 4.0)
    if pre is None or not pre.confident:
        return full
    return np.minimum(full, np.maximum(2.0 * np.asarray(pre.factor, float), full / 4.0))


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


def _midpoint_to_reference(u_mid: np.ndarray, grid: Grid,
                           offset: np.ndarray | None = None) -> np.ndarray:
    # Solve u_ref = u_mid(X + (u_ref - s) / 2) to first order: (I - G/2) (u_ref - s) =
    # u_mid - s, where G is the gradient of u_mid (exact for a homogeneous deformation) and
    # s the drift the deformed volume alone was shifted by (`_warp_pair`).
    if offset is not None and np.any(offset):
        s = np.asarray(offset, dtype=np.float64)[:, None, None, None]
        return _midpoint_to_reference(u_mid - s, grid) + s
    g = np.zeros((*grid.shape, 3, 3))
    for j in range(3):
        if grid.shape[j] > 1:
            for i in range(3):
                g[..., i, j] = np.gradient(u_mid[i], float(grid.spacing[j]), axis=j)
    lhs = np.eye(3) - 0.5 * g
    rhs = np.moveaxis(u_mid, 0, -1)[..., None]
    return np.moveaxis(np.linalg.solve(lhs, rhs)[..., 0], -1, 0)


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


# --------------------------------------------------------------------- the numba kernels

_KERNEL_MODULES = (_warp, _fft, _refine, _outliers, _noise)
# Compile time of every kernel on an empty cache, rounded up (docs/dvc.md, section "Speed").
_COMPILE_ESTIMATE_S = 120
_compile_notice_given = False


def _kernels_cached() -> bool:
    """Whether every kernel is compiled in this process or cached on disk for its source."""
    for module in _KERNEL_MODULES:
        for obj in vars(module).values():
            if not isinstance(obj, numba.core.registry.CPUDispatcher) or obj.signatures:
                continue
            # Inlined helpers compile inside their callers and have no cache of their own.
            if obj.targetoptions.get("inline", "never") != "never":
                continue
            try:
                # numba keeps no public query for this; an index that is missing or stale
                # (the source changed) loads empty.
                if not obj._cache._cache_file._load_index():
                    return False
            except Exception:
                continue
    return True


def _warm_up() -> float:
    """Load or compile every kernel on tiny inputs; returns the seconds it took."""
    global _compile_notice_given
    if not _compile_notice_given and not _kernels_cached():
        _compile_notice_given = True
        print(f"compiling DVC kernels (first run only, about {_COMPILE_ESTIMATE_S} s)",
              file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    z3 = np.zeros((2, 2, 2), dtype=np.float32)
    f3 = np.zeros((3, 2, 2, 2), dtype=np.float32)
    for name, order in _warp.INTERPOLATIONS.items():
        _warp.prefilter(z3, order)
        _warp.warp(z3, f3, 0.5, interpolation=name)
    _warp.grid_to_points(np.zeros((3, 1, 1, 1)), [0, 0, 0], [1, 1, 1],
                         [np.zeros(2)] * 3)
    _fft.zncc_peaks(z3, z3, np.zeros((1, 3), dtype=np.int64), (2, 2, 2), workers=1)
    _fft.zncc_local(z3, z3, np.zeros((1, 3), dtype=np.int64), (2, 2, 2), workers=1)
    _noise.subset_moments(z3, np.zeros((1, 3), dtype=np.int64), (2, 2, 2))
    _noise.residual_sd(z3, z3, np.zeros((1, 3), dtype=np.int64), (2, 2, 2))
    _refine.gauss_newton(z3, z3, [np.zeros(1, dtype=np.int64)] * 3, (2, 2, 2))
    _outliers.median_test(np.zeros((3, 1, 1, 1)), np.ones((1, 1, 1), dtype=bool))
    return time.perf_counter() - t0


# ------------------------------------------------------------------- one iteration's steps

@dataclass
class _Volumes:
    """The prepared volumes of one correlation and what validation needs of them."""

    ref: np.ndarray
    dfm: np.ndarray
    src_ref: np.ndarray  # interpolation coefficients of ref (the final pass)
    src_dfm: np.ndarray
    maskf: np.ndarray | None
    noise: tuple[float, float]
    floor: float  # smallest meaningful subset standard deviation
    saturation: float  # detector maximum, inf when nothing is clipped
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # drift s, voxels
    rho: tuple[np.ndarray, np.ndarray] | None = None  # autocorrelations (chance ZNCC)


@dataclass
class _Measurement:
    """Increments measured in one iteration, per subset (nb = subsets of the grid)."""

    method: str  # "fft" or "gauss-newton"
    measured: np.ndarray  # (nb, 3) voxels
    sub_ok: np.ndarray  # (nb,) a sub-voxel estimate (or a Gauss-Newton step) exists
    peak: np.ndarray  # (nb,) ZNCC
    at_edge: np.ndarray  # (nb,) integer peak on the edge of the search region
    stats: np.ndarray  # (nb, 4) see `dvcpipe.dvc.fft.extract_subsets`
    timings: dict[str, float] = field(default_factory=dict)
    n_local: int = 0  # subsets served by the direct ZNCC next to zero lag (`zncc_local`)


def _prepare(ref: np.ndarray, dfm: np.ndarray, maskf: np.ndarray | None,
             settings: ResolvedSettings, noise: tuple[float, float]) -> _Volumes:
    lo, hi = float(min(ref.min(), dfm.min())), float(max(ref.max(), dfm.max()))
    # A clipped detector piles voxels up at its maximum; only then is "saturated" defined.
    at_max = np.count_nonzero(ref == ref.max()) + np.count_nonzero(dfm == dfm.max())
    order = _warp.INTERPOLATIONS[settings.interpolation]
    return _Volumes(ref=ref, dfm=dfm, src_ref=_warp.prefilter(ref, order),
                    src_dfm=_warp.prefilter(dfm, order), maskf=maskf, noise=noise,
                    floor=1e-6 * (hi - lo),
                    saturation=hi if at_max > 1e-3 * ref.size else np.inf)


def _predict(u: np.ndarray, grid: Grid, smoothing: Sequence[int], shape) -> tuple:
    """The smoothed grid field that warps the volumes, and its value at every voxel."""
    # Overlapping subsets cannot see a grid-Nyquist error, which would otherwise random-walk
    # from iteration to iteration (Schrijer & Scarano 2008, Exp. Fluids 45, 927,
    # doi:10.1007/s00348-008-0511-7): one binomial pass removes it.
    # Smoothing over a whole window would also keep noise out of the warp, but the steep
    # field next to a cell would then be smoothed too, and the measurement (predictor plus
    # the increment against it) inherits that: `predictor_passes` sets it.
    predictor = _outliers.smooth(u, smoothing)
    return predictor, _dense(predictor, grid, shape)


def _read_region(grid: Grid, reach: int) -> list[tuple[int, int]]:
    """The box of voxels the subsets of `grid` read, grown by `reach` voxels."""
    return [(int(st[0]) - reach, int(st[-1]) + w + reach)
            for st, w in zip(grid.starts, grid.window, strict=True)]


def _warp_pair(vols: _Volumes, dense: np.ndarray, grid: Grid, final: bool,
               interpolation: str, reach: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both volumes warped halfway, masked voxels NaN, and which grid centres are masked."""
    # Coarse passes only seed the final one: trilinear warping is enough there.
    if final:
        interp, pair = interpolation, (vols.src_ref, vols.src_dfm)
    else:
        interp, pair = "linear", (vols.ref, vols.dfm)
    region = _read_region(grid, reach)
    # The pre-registration's drift s is taken by the deformed volume alone: the reference
    # is sampled at x - (u - s)/2 and the deformed at x + s + (u - s)/2, so each subset pair
    # stays centred near its grid point (the midpoint mapping then spans only u - s).
    off = vols.offset[:, None, None, None]
    shifted = bool(np.any(off))
    if shifted:
        dense -= off
    a = _warp.warp(pair[0], dense, -0.5, interpolation=interp, region=region)
    mw = None
    if vols.maskf is not None:
        mw = _warp.warp(vols.maskf, dense, -0.5, interpolation="linear", region=region)
    if shifted:
        dense += 2.0 * off
    b = _warp.warp(pair[1], dense, 0.5, interpolation=interp, region=region)
    if shifted:
        dense -= off
    centre_masked = np.zeros(grid.shape, dtype=bool)
    if mw is not None:
        # Any overlap with the mask excludes a voxel: the mask's edge blurs in the
        # interpolated images. NaN (outside the volume) is excluded too.
        excluded = ~(mw <= 0.0)
        a[excluded] = np.nan
        idx = np.ix_(*[np.clip(np.round(c).astype(int), 0, n - 1)
                       for c, n in zip(grid.centres, vols.ref.shape, strict=True)])
        centre_masked = excluded[idx]
    return a, b, centre_masked


def _search_radius(grid: Grid, first: bool) -> list[int]:
    # Full search first; afterwards the increment is small and a narrow search keeps noise
    # peaks far from the current estimate out.
    return [max(1, min(w // 2, (f - 1) // 2)) if first else max(2, w // 4)
            for w, f in zip(grid.window, _fft.fft_shape(grid.window), strict=True)]


def _measure(a: np.ndarray, b: np.ndarray, grid: Grid, starts: np.ndarray, *,
             use_gn: bool, max_lag: Sequence[int], saturation: float,
             settings: ResolvedSettings, workers: int,
             near: np.ndarray | None = None) -> _Measurement:
    """Increment of every subset pair: ZNCC peak plus sub-voxel, or a Gauss-Newton step.

    `near` (nb,) marks the subsets whose peak is expected next to zero lag (`zncc_local`
    serves those where zero lag is the local maximum); the others, and all of them when
    `near` is None, get the FFT search over `max_lag`.
    """
    if use_gn:
        res = _refine.gauss_newton(a, b, grid.starts, grid.window, saturation=saturation,
                                   max_step=1.0)
        return _Measurement("gauss-newton", res.du, res.ok, res.peak,
                            np.zeros(len(starts), dtype=bool), res.stats, res.timings)
    nb = len(starts)
    lag = np.zeros((nb, 3), dtype=np.int64)
    nbhd = np.zeros((nb, 27))
    peak = np.zeros(nb)
    stats = np.zeros((nb, 4))
    timings: dict[str, float] = {}
    search = np.ones(nb, dtype=bool)
    if near is not None and near.any():
        # Next to zero lag the lags the sub-voxel estimator reads are enough (7 for the
        # three-point one, 27 for the quadric), and cost a fraction of the FFTs. Where zero
        # lag is not a local maximum, the search below decides.
        idx = np.flatnonzero(near)
        loc = _fft.zncc_local(a, b, starts[idx], grid.window,
                              full=settings.subpixel != "gaussian", saturation=saturation,
                              workers=workers)
        kept = idx[loc.settled]
        nbhd[kept] = loc.neighbourhood[loc.settled]
        peak[kept] = loc.peak[loc.settled]
        stats[kept] = loc.stats[loc.settled]
        search[kept] = False
        timings.update(loc.timings)
    n_local = nb - int(search.sum())
    if search.any():
        idx = np.flatnonzero(search)
        res = _fft.zncc_peaks(a, b, starts[idx], grid.window, max_lag=max_lag,
                              saturation=saturation, memory_mb=settings.memory_mb,
                              workers=workers)
        lag[idx], nbhd[idx], peak[idx], stats[idx] = (res.lag, res.neighbourhood, res.peak,
                                                      res.stats)
        for key, value in res.timings.items():
            timings[key] = timings.get(key, 0.0) + value
    offset, sub_ok = _subpixel.subvoxel(nbhd, settings.subpixel)
    at_edge = np.any(np.abs(lag) >= np.asarray(max_lag), axis=1)
    return _Measurement("fft", lag + offset, sub_ok, peak, at_edge, stats, timings,
                        n_local=n_local)


def _rms_change(change: np.ndarray, valid: np.ndarray, prev_valid: np.ndarray | None) -> float:
    """RMS length (voxels) of `change` (3, ...) over the points valid now and before.

    A point on the edge of the quality or outlier tests can flip between measured and filled
    in without end; its jump is not a change of a measurement, and counting it would hold
    the iteration at its cap. NaN when no point was valid in both iterations.
    """
    steady = valid if prev_valid is None else valid & prev_valid
    if not steady.any():
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(change[:, steady] ** 2, axis=0))))


def _remaining_error(change: float, previous: float | None) -> float:
    """Estimated RMS distance (voxels) of the field from the iteration's fixed point.

    An iteration that contracts by a factor rho per step is within
    ``rho / (1 - rho) * change`` of its fixed point; rho is the ratio of the last two
    changes, at most `_MAX_CONTRACTION`. The estimate is never below the change itself, and
    is the change alone at a pass's first iteration. The FFT increment of a small window on
    blurred images recovers only part of the residual per iteration (rho about 0.7 for 8
    voxels along a PSF of 1.5 voxels), where stopping on the change alone left about twice
    the tolerance as bias.
    """
    if previous is None or not (np.isfinite(change) and np.isfinite(previous)
                                and previous > 0):
        return change
    rho = min(change / previous, _MAX_CONTRACTION)
    return change * max(1.0, rho / (1.0 - rho))


def _validate(m: _Measurement, grid: Grid, vols: _Volumes, settings: ResolvedSettings,
              centre_masked: np.ndarray, min_peak: float | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """Measured grid points (grid shape), and the subsets usable by texture and coverage.

    `min_peak` is the smallest accepted ZNCC peak of this grid's subsets (`min_quality`
    when None).
    """
    st = m.stats
    n_used = st[:, _fft.N_USED]
    with np.errstate(invalid="ignore", divide="ignore"):
        sat_frac = st[:, _fft.N_SATURATED] / np.maximum(n_used, 1)
    textured = ((st[:, _fft.STD_A] > max(settings.texture * vols.noise[0], vols.floor))
                & (st[:, _fft.STD_B] > max(settings.texture * vols.noise[1], vols.floor)))
    covered = n_used >= settings.min_coverage * float(np.prod(grid.window))
    ok = (textured & m.sub_ok & ~m.at_edge & covered
          & (sat_frac <= settings.max_saturated)
          & (m.peak >= (settings.min_quality if min_peak is None else min_peak)))
    usable = (textured & covered).reshape(grid.shape) & ~centre_masked
    return ok.reshape(grid.shape) & ~centre_masked, usable


def _update(predictor: np.ndarray, m: _Measurement, ok: np.ndarray, grid: Grid,
            settings: ResolvedSettings) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                 np.ndarray]:
    """Predictor plus increment, outliers replaced, gaps filled: (u, du, valid, outlier)."""
    du = np.where(ok[None], np.nan_to_num(m.measured).T.reshape(3, *grid.shape), 0.0)
    u_new = predictor + du
    # Far from convergence the measurements scatter more (peaks of partly overlapping
    # subsets): the accepted fluctuation grows with the increment.
    step = np.sqrt(np.sum(du[:, ok] ** 2, axis=0))
    eps = max(settings.median_eps, 0.1 * float(np.median(step)) if ok.any() else 0)
    outlier, med = _outliers.median_test(u_new, ok, eps=eps,
                                         threshold=settings.median_threshold)
    u_new = np.where(outlier[None], med, u_new)
    valid = ok & ~outlier
    return _outliers.fill_invalid(u_new, valid), du, valid, outlier


# ------------------------------------------------------------------------------ correlate

def correlate(
    reference: np.ndarray,
    deformed: np.ndarray,
    *,
    voxel_size: Sequence[float],
    settings: Settings | str | None = None,
    mask: np.ndarray | None = None,
    initial: DisplacementField | None = None,
    workers: int | None = None,
    progress: bool = False,
    **overrides: Any,
) -> DisplacementField:
    """Displacement field between two volumes by iterative, warped FFT correlation.

    Parameters
    ----------
    reference, deformed : array_like, shape (nz, ny, nx)
        The volumes, axis order (z, y, x), any real dtype (used as float32; never modified).
    voxel_size : (dz, dy, dx)
        Voxel size in µm.
    settings : Settings or {"fast", "balanced", "accurate"}, optional
        All settings at once (`Settings.from_preset`), or the name of a preset (see
        `PRESETS`); default "balanced". The `overrides` replace its values
        (`Settings.with_overrides`).
    mask : array_like of bool, shape (nz, ny, nx), optional
        True marks voxels of the reference (e.g. the cell) left out of every subset; grid
        points inside the mask are invalid.
    initial : DisplacementField, optional
        Starting guess (µm, any regular grid); replaces the coarse passes. Where the
        pre-registration finds a drift that the guess's median misses by more than two
        blocks (a series' new drift), the guess is moved by the difference and the coarse
        passes run (``info["preregistration"]["guess_corrected_vox"]``).
    workers : int, optional
        Threads of the compiled kernels and of scipy.fft together; None: numba's current
        thread count (all cores unless the caller limited it).
    progress : bool
        Show a progress bar over iterations.
    **overrides
        Any other field of `Settings` (None keeps the value of `settings`), among them:
        window (int or (wz, wy, wx): final subset edge in voxels; default automatic, or
        window_um), spacing (int or (sz, sy, sx) voxels; default half the window, or
        spacing_um), window_um and spacing_um (the same in µm), subpixel ("gaussian": a
        3-point Gaussian per axis, "quadratic": a least-squares quadric over the
        27-neighbourhood), interpolation (of the warp: "quintic" or "cubic" B-spline,
        "omoms" cubic O-MOMS, "linear" trilinear), max_iterations (of the final pass),
        tolerance (convergence threshold, voxels: on the RMS change of the field between
        iterations over the points valid in both, times max(1, rho / (1 - rho)) for the
        observed contraction rho, the estimated distance from the fixed point),
        min_quality (smallest accepted ZNCC peak), target_error, passes,
        coarse_iterations, texture, min_coverage, max_saturated, median_eps,
        median_threshold, memory_mb, refine (one of `REFINEMENTS`), presmooth (Gaussian sd
        in voxels, one or (z, y, x), applied to both volumes before correlating; for images
        sampled more coarsely than about one voxel per PSF sd), predictor_passes (binomial
        passes smoothing the field that warps the volumes; default 1), preregister
        (default True: the phase-correlation translation starts every point), capture
        (voxels per axis the passes are sized to find without a guess, at most a quarter
        of the extent; default 20, 0 for passes from the window alone), min_significance
        (default 4: a peak must also exceed this many standard deviations of the chance
        ZNCC of unrelated subsets). ``preregister=False, capture=0,
        min_significance=0`` are the defaults before these options.

    Returns
    -------
    DisplacementField
        `grid` in µm (grid_z = iz * dz, subset centres), `u` (3, nz, ny, nx) in µm (position
        in `deformed` minus position in `reference`; NaN where invalid), `quality` (ZNCC
        peak), `valid`, `sd` (3, nz, ny, nx) in µm (predicted standard deviation of each
        component, `dvcpipe.dvc.noise.residual_sd` from each final subset's residual;
        NaN where invalid), `voxel_size`, `volume_shape`, `settings` (the `ResolvedSettings`:
        window and spacing in voxels, every other setting used), and `info` with
        "converged", "iterations", "history" (one dict per iteration, with the increment
        "method" it used and the "min_peak" it accepted), "settings" (how the window was
        chosen: "choice" is the `WindowChoice`, "window_um" and "spacing_um" what was
        asked for, "passes_windows" the windows of the passes, "initial", "masked",
        "workers"), "preregistration" ("used"; when it ran, "shift_vox" (z, y, x) voxels,
        "significance", "confident", "factor" the block size, "threshold"), "noise",
        "timings" (seconds; "sd_s" the predicted SD's; "compile_s" is numba's load or
        compile time, kept apart from "total_s").

    Raises
    ------
    InputError
        Shapes differ, an input is not 3D or holds NaN/Inf, the volume is too small for the
        window and spacing (the message names the option to change), an unknown setting,
        or a setting out of range.

    Warns
    -----
    UserWarning
        An automatic window missed its error target (capped by the volume, or no texture).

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
    >>> res.settings.window, res.settings.spacing_um
    ((16, 16, 16), (8.0, 8.0, 8.0))
    """
    t_start = time.perf_counter()
    ref, dfm, vs = _checked_volumes(reference, deformed, voxel_size, workers)
    requested = _requested(settings, overrides)
    mask_bool, maskf = _checked_mask(mask, ref.shape)
    if initial is not None and not isinstance(initial, DisplacementField):
        raise InputError("initial must be a DisplacementField or None")

    with thread_limit(workers):
        n_threads = numba.get_num_threads()
        compile_s = _warm_up()
        t0 = time.perf_counter()
        ref, dfm = _presmoothed(ref, dfm, requested.presmooth)
        t_noise = time.perf_counter()
        # The two medians release the GIL: side by side when a second thread is allowed.
        with ThreadPoolExecutor(min(2, n_threads)) as pool:
            noise = tuple(pool.map(_noise.estimate_noise, (ref, dfm)))
        t_choose0 = time.perf_counter()
        resolved, choice = resolve_for(requested, ref, vs, mask=mask_bool, noise=noise[0])
        if choice.source == "automatic" and not choice.met:
            warnings.warn(f"automatic DVC window: {choice}", UserWarning, stacklevel=2)
        t_choose = time.perf_counter()
        vols = _prepare(ref, dfm, maskf, resolved, noise)
        timings = dict.fromkeys(("prefilter_s", "field_s", "warp_s", "extract_s", "fft_s",
                                 "peak_s", "local_s", "gn_s", "validate_s"), 0.0)
        timings["prefilter_s"] = time.perf_counter() - t_choose
        t_pre = time.perf_counter()
        pre = _preregistration(vols, resolved, mask_bool, n_threads)
        timings["preregister_s"] = time.perf_counter() - t_pre
        timings["presmooth_s"] = t_noise - t0
        timings["noise_s"] = t_choose0 - t_noise
        timings["choose_s"] = t_choose - t_choose0
        notes: dict[str, Any] = {}
        result = _iterate(vols, resolved, initial, vs, progress, n_threads, pre, notes)
        grid, u, valid, quality, converged, history, grids, loop_timings = result
        t_sd = time.perf_counter()
        sd_um = _point_sd(vols, grid, u, valid, vs, resolved.interpolation)
        timings["sd_s"] = time.perf_counter() - t_sd
    for key, value in loop_timings.items():
        timings[key] += value

    u_ref = _midpoint_to_reference(u, grid, vols.offset)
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
        "settings": {"window_um": requested.window_um, "spacing_um": requested.spacing_um,
                     "passes_windows": [list(g.window) for g in grids],
                     "initial": initial is not None, "masked": maskf is not None,
                     "workers": n_threads, "choice": choice},
        "noise": {"reference": vols.noise[0], "deformed": vols.noise[1]},
        "preregistration": ({"used": False} if pre is None else
                            {**pre.as_dict(), **notes}),
        "n_valid": int(valid.sum()),
        "timings": {**timings, "compile_s": compile_s, "total_s": total,
                    "wall_s": time.perf_counter() - t_start},
    }
    return DisplacementField(grid=grid_um, u=u_um, quality=quality, valid=valid, info=info,
                             volume_shape=tuple(int(n) for n in ref.shape), settings=resolved,
                             sd=sd_um)


def _point_sd(vols: _Volumes, grid: Grid, u: np.ndarray, valid: np.ndarray, vs: np.ndarray,
              interpolation: str) -> np.ndarray:
    """Predicted SD of every grid point's displacement, (3, *grid.shape) µm, float32.

    From each final subset's own residual, the two volumes warped by the field `u`
    (voxels, midpoint; `dvcpipe.dvc.noise.residual_sd`); NaN where the point is invalid.
    """
    a, b, _ = _warp_pair(vols, _dense(u, grid, vols.ref.shape), grid, True, interpolation, 1)
    sd = _noise.residual_sd(a, b, grid.all_starts(), grid.window)
    sd_um = (sd.T.reshape(3, *grid.shape) * vs[:, None, None, None]).astype(np.float32)
    sd_um[:, ~valid] = np.nan
    return sd_um


def _checked_volumes(reference, deformed, voxel_size, workers
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both volumes as float32 and the voxel size as float64, after the input checks."""
    ref = _volume(reference, "reference")
    dfm = _volume(deformed, "deformed")
    if ref.shape != dfm.shape:
        raise InputError(f"reference {ref.shape} and deformed {dfm.shape} shapes differ")
    vs = np.asarray(check_voxel_size(voxel_size), dtype=np.float64)
    if workers is not None and (isinstance(workers, bool) or int(workers) != workers
                                or workers < 1):
        raise InputError(f"workers must be a positive integer or None, got {workers!r}")
    return ref, dfm, vs


def _requested(settings: Settings | str | None, overrides: dict[str, Any]) -> Settings:
    """The settings asked for: `settings` (an object or a preset name) with `overrides`."""
    if settings is None or isinstance(settings, str):
        return Settings.from_preset(settings or "balanced", **overrides)
    if not isinstance(settings, Settings):
        raise InputError(f"settings must be a dvcpipe.dvc.Settings or a preset name, got "
                         f"{type(settings).__name__}")
    return settings.with_overrides(overrides)


def _checked_mask(mask, shape) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The mask as given (bool) and as float32 (1 = excluded), or None twice."""
    if mask is None:
        return None, None
    mask_bool = np.asarray(mask)
    if mask_bool.shape != shape:
        raise InputError(f"mask shape {mask_bool.shape} differs from the volumes' {shape}")
    if mask_bool.dtype != bool:
        raise InputError(f"mask must be boolean (True = excluded), got dtype "
                         f"{mask_bool.dtype}")
    return mask_bool, mask_bool.astype(np.float32)


def _presmoothed(ref: np.ndarray, dfm: np.ndarray, presmooth: Sequence[float]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Both volumes low-passed by a Gaussian of sd `presmooth` (voxels), when any is > 0."""
    if not any(presmooth):
        return ref, dfm
    # Undersampled images (PSF sd below about one voxel) alias: a sub-voxel shift of the
    # fibres is not a shift of the sampled image, and interpolating it biases sub-voxel
    # displacements (docs/dvc.md). A Gaussian low-pass of both volumes moves the weight of
    # the match to well-sampled frequencies, at some cost in random error. New arrays: the
    # inputs stay untouched.
    from scipy.ndimage import gaussian_filter

    return (gaussian_filter(ref, presmooth, output=np.float32, mode="nearest"),
            gaussian_filter(dfm, presmooth, output=np.float32, mode="nearest"))


def _preregistration(vols: _Volumes, settings: ResolvedSettings, mask: np.ndarray | None,
                     workers: int) -> _register.Preregistration | None:
    """The whole volumes' translation (when asked for) and the chance-ZNCC textures."""
    pre = None
    if settings.preregister:
        pre = _register.preregister(vols.ref, vols.dfm, mask=mask, workers=workers)
    if settings.min_significance > 0:
        lags = [min(_CHANCE_LAGS, n - 1) for n in vols.ref.shape]
        vols.rho = (_register.autocorrelation(vols.ref, lags),
                    _register.autocorrelation(vols.dfm, lags))
    return pre


def _min_peak(vols: _Volumes, grid: Grid, settings: ResolvedSettings) -> float:
    """Smallest accepted ZNCC peak on `grid`: `min_quality`, or the chance level's multiple."""
    if vols.rho is None or not settings.min_significance > 0:
        return settings.min_quality
    chance = _register.chance_correlation(*vols.rho, grid.window)
    # The multiple is taken in Fisher's z = atanh(ZNCC), where the chance correlation is
    # about normal with that SD: a ZNCC is bounded by 1, and for smooth (blurred) textures
    # a plain multiple of the chance SD exceeds the peaks of correctly matched subsets.
    return max(settings.min_quality, float(np.tanh(settings.min_significance * chance)))


def _iterate(vols: _Volumes, settings: ResolvedSettings, initial: DisplacementField | None,
             vs: np.ndarray, progress: bool, workers: int,
             pre: _register.Preregistration | None = None,
             notes: dict[str, Any] | None = None):
    """The coarse-to-fine passes: the field on the last grid (voxels, midpoint) and a log.

    With a confident `pre`, the deformed volume is shifted by its drift in every warp
    (``vols.offset``). `notes` receives "used" (whether `pre` moved the starting field)
    and, with an `initial` field, "guess_corrected_vox" (the translation added to it).
    """
    notes = {} if notes is None else notes
    grids, u, search_all = _start(vols, settings, initial, vs, pre, notes)
    caps = [settings.coarse_iterations] * (len(grids) - 1) + [settings.max_iterations]
    loop = _Loop(u=u, timings=dict.fromkeys(("field_s", "warp_s", "extract_s", "fft_s",
                                             "peak_s", "local_s", "gn_s", "validate_s"), 0.0))
    converged = False
    bar = tqdm(total=sum(caps), desc="correlate", unit="it", disable=not progress)
    prev_grid = grids[0]
    try:
        for p, (grid, cap) in enumerate(zip(grids, caps, strict=True)):
            if grid is not prev_grid:
                loop.u = _resample(loop.u, prev_grid, grid)
                # The previous pass's increments lived on its own grid: whether it ended
                # within the capture range is all that carries over.
                loop.near = np.ones(grid.shape, dtype=bool) if loop.captured else None
            prev_grid = grid
            converged = _pass(vols, settings, grid, cap, p, loop, final=p == len(grids) - 1,
                              search=search_all and p == 0, workers=workers, bar=bar)
    finally:
        bar.close()
    return (prev_grid, loop.u, loop.valid, loop.quality, converged, loop.history, grids,
            loop.timings)


def _start(vols: _Volumes, settings: ResolvedSettings, initial: DisplacementField | None,
           vs: np.ndarray, pre: _register.Preregistration | None, notes: dict[str, Any]
           ) -> tuple[list[Grid], np.ndarray, bool]:
    """The grids of the passes, the starting field on the first, and whether to search it.

    The first iteration searches half a window; with a guess only once the guess was
    corrected (it is otherwise trusted to within the narrow search).
    """
    shape = vols.ref.shape
    confident = pre is not None and pre.confident
    to_find = (_to_find(shape, settings, pre) if settings.capture > 0 else (0.0, 0.0, 0.0))
    if initial is None:
        grids = _passes(shape, settings, to_find)
        u = np.zeros((3, *grids[0].shape))
        notes["used"] = confident
        if confident:
            # The drift is the starting field of every point; the passes find the rest.
            u += pre.shift[:, None, None, None]
            vols.offset = np.asarray(pre.shift, dtype=np.float64)
        return grids, u, True
    grids = _passes(shape, settings)[-1:]
    u = _initial_on(initial, grids[0], vs)
    notes["used"] = False
    notes["guess_corrected_vox"] = None
    if confident:
        # A guess from the previous time point misses the drift since: where the drift
        # differs from the guess's median by more than the reading error (two blocks),
        # the guess is moved by the difference, its local field kept.
        drift = pre.shift - np.median(u.reshape(3, -1), axis=1)
        if np.any(np.abs(drift) > 2.0 * np.asarray(pre.factor, dtype=np.float64)):
            # Then as without a guess: the coarse passes find what the drift leaves.
            grids = _passes(shape, settings, to_find)
            u = _initial_on(initial, grids[0], vs) + drift[:, None, None, None]
            vols.offset = np.asarray(pre.shift, dtype=np.float64)
            notes["used"] = True
            notes["guess_corrected_vox"] = [float(d) for d in drift]
            return grids, u, True
    return grids, u, False


@dataclass
class _Loop:
    """What one iteration of `_iterate` leaves to the next (fields on the current grid)."""

    u: np.ndarray  # (3, *grid) voxels, the midpoint field
    timings: dict[str, float]
    history: list[dict[str, Any]] = field(default_factory=list)
    valid: np.ndarray | None = None
    quality: np.ndarray | None = None
    # The Gauss-Newton step needs the warp within its capture range: an FFT iteration
    # first, and again after any iteration that moved a point by more than that.
    use_gn: bool = False
    captured: bool = False  # the last increments were all below `_GN_CAPTURE`
    polish: bool = False  # the hybrid's last FFT iteration is running
    near: np.ndarray | None = None  # points whose next peak is next to zero lag
    prev_valid: np.ndarray | None = None  # within this pass
    prev_rms: float | None = None


def _pass(vols: _Volumes, settings: ResolvedSettings, grid: Grid, cap: int, p: int,
          loop: _Loop, *, final: bool, search: bool, workers: int, bar) -> bool:
    """Iterate on one grid until its tolerance or `cap` iterations: whether it converged.

    A coarse pass stops at ten times the tolerance and never counts as converged; `search`
    makes the first iteration search half a window.
    """
    starts = grid.all_starts()
    smoothing = ([settings.predictor_passes] * 3 if settings.predictor_passes
                 else [max(1, round(w / sp))
                       for w, sp in zip(grid.window, grid.spacing, strict=True)])
    loop.prev_valid = loop.prev_rms = None
    min_peak = _min_peak(vols, grid, settings)
    for it in range(cap):
        method = _iteration(vols, settings, grid, loop, p, it, starts=starts,
                            smoothing=smoothing, min_peak=min_peak, first=search and it == 0,
                            final=final, workers=workers)
        record = loop.history[-1]
        bar.update(1)
        if record["n_valid"] == 0:
            return False
        remaining = _remaining_error(record["rms_change_vox"], loop.prev_rms)
        loop.prev_rms = record["rms_change_vox"]
        record["remaining_vox"] = remaining
        if remaining < (settings.tolerance if final else 10 * settings.tolerance):
            if final and method == "gauss-newton" and settings.refine == "hybrid":
                # One FFT measurement against the converged warp to finish (see
                # REFINEMENTS); its change is not held to the tolerance.
                loop.use_gn, loop.polish = False, True
                if it + 1 < cap:
                    continue
            return final
        if loop.polish:
            return True
    return False


def _iteration(vols: _Volumes, settings: ResolvedSettings, grid: Grid, loop: _Loop, p: int,
               it: int, *, starts: np.ndarray, smoothing: Sequence[int], min_peak: float,
               first: bool, final: bool, workers: int) -> str:
    """One iteration: warp, measure, validate, update `loop`; the method it measured with.

    Appends the iteration's record to ``loop.history``.
    """
    gn_possible = settings.refine != "fft"
    max_lag = _search_radius(grid, first)
    ti = time.perf_counter()
    predictor, dense = _predict(loop.u, grid, smoothing, vols.ref.shape)
    tw = time.perf_counter()
    a, b, centre_masked = _warp_pair(vols, dense, grid, final, settings.interpolation,
                                     _GRADIENT_REACH if gn_possible else 0)
    tc = time.perf_counter()
    m = _measure(a, b, grid, starts, use_gn=loop.use_gn, max_lag=max_lag,
                 saturation=vols.saturation, settings=settings, workers=workers,
                 near=None if loop.near is None else loop.near.ravel())
    tv = time.perf_counter()
    del a, b, dense
    ok, usable = _validate(m, grid, vols, settings, centre_masked, min_peak)
    u_new, du, valid, outlier = _update(predictor, m, ok, grid, settings)
    change = u_new - loop.u
    loop.u = u_new
    n_used = m.stats[:, _fft.N_USED]
    loop.quality = np.where(n_used > 0, m.peak, np.nan).reshape(grid.shape)
    # A subset the Gauss-Newton step could not serve (ill-posed, or a step beyond its
    # range) while textured asks for the FFT again.
    lost = loop.use_gn and bool(np.any(~m.sub_ok.reshape(grid.shape) & usable))
    loop.captured = bool(ok.any()) and float(np.max(np.abs(du[:, ok]))) < _GN_CAPTURE
    loop.use_gn = gn_possible and not lost and loop.captured
    # The warp has just moved a point measured and kept by its increment: its next peak
    # is next to zero lag (`_measure` checks it).
    loop.near = valid.copy()
    n_valid = int(valid.sum())
    rms = _rms_change(change, valid, loop.prev_valid)
    n_flipped = 0 if loop.prev_valid is None else int(np.sum(valid != loop.prev_valid))
    loop.prev_valid = loop.valid = valid
    residual = float(np.mean(1.0 - loop.quality[valid])) if n_valid else float("nan")
    te = time.perf_counter()
    loop.timings["field_s"] += tw - ti
    loop.timings["warp_s"] += tc - tw
    for key, value in m.timings.items():
        loop.timings[key] += value
    loop.timings["validate_s"] += te - tv
    loop.history.append({
        "pass": p, "iteration": it, "window": list(grid.window),
        "spacing": list(grid.spacing), "min_peak": min_peak, "rms_change_vox": rms,
        "residual": residual, "n_valid": n_valid, "n_flipped": n_flipped,
        "n_outliers": int(outlier.sum()), "n_points": int(ok.size), "method": m.method,
        "n_local": m.n_local, "warp_s": tc - tw, "fft_s": m.timings.get("fft_s", 0.0),
        "gn_s": m.timings.get("gn_s", 0.0),
    })
    return m.method
