"""Gauss-Newton (Lucas-Kanade) increments of warped subset pairs, without FFTs.

Once the warp has brought every subset pair to within a fraction of a voxel of each other,
the correlation peak sits next to zero lag and a full FFT of every window is wasted work.
The increment then follows from the stationarity of the ZNCC at zero lag. With
``a = R(x - u/2)`` and ``b = D(x + u/2)`` (the symmetrically warped volumes), moving both by
half an increment ``d`` changes the correlation of the centred, contrast-matched subsets
``a~, b~`` at the rate

    r = sum (grad a . b~ - grad b~ . a~) / 2  ~  -H d,      H = sum g g^T,
    g = (grad a + grad b~) / 2,

so ``d = -H^-1 r``: one Gauss-Newton (Lucas-Kanade) step of the ZNCC per subset, from
image gradients (fourth-order central differences). The right-hand side is the derivative
of the ZNCC itself, so the fixed point is the ZNCC maximum the FFT estimator finds;
gradient errors enter only H, i.e. the convergence rate, not the result. Every term is a
sum over the subset of a voxelwise product, so all subsets are served by separable running
sums of each product (the cost grows with the volume, not with the window or the number of
subsets). The same sums give the subset statistics and the zero-lag ZNCC, the quality
measure.

Public surface
--------------
PRODUCTS : names of the voxelwise products summed per subset
gauss_newton(a, b, starts, window, *, saturation, max_step) -> Increments
subset_sums(a, b, starts, window, saturation) -> (sums (nb, len(PRODUCTS)), scaling)

The compiled kernel has a pure-numpy reference (`subset_sums_reference`) used by the tests.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

__all__ = ["PRODUCTS", "Increments", "gauss_newton", "subset_sums"]

#: Voxelwise products summed per subset (g = mean gradient of a and b, z, y, x).
PRODUCTS = ("1", "a", "b", "aa", "bb", "ab", "sat",
            "gzgz", "gzgy", "gzgx", "gygy", "gygx", "gxgx",
            "az", "ay", "ax", "bz", "by", "bx",
            "azb", "ayb", "axb", "bza", "bya", "bxa")
_P = {name: i for i, name in enumerate(PRODUCTS)}
_NK = len(PRODUCTS)


def _scaling(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    # Centre on the volume means (the sums of squares then lose no digits to cancellation)
    # and bring b to a's contrast, so the mean gradient weighs both alike when the
    # deformed image is dimmer (bleaching); the per-subset gain absorbs what is left.
    ok = np.isfinite(a) & np.isfinite(b)
    if not ok.any():
        return 0.0, 0.0, 1.0
    av, bv = a[ok].astype(np.float64), b[ok].astype(np.float64)
    sa, sb = float(av.std()), float(bv.std())
    return float(av.mean()), float(bv.mean()), (sa / sb if sa > 0 and sb > 0 else 1.0)


@njit(cache=True, inline="always")
def _at(v, iz, iy, ix, axis, off):
    # v one step `off` along `axis`, NaN beyond the volume.
    i = (iz, iy, ix)[axis] + off
    if i < 0 or i >= v.shape[axis]:
        return np.nan
    if axis == 0:
        return v[i, iy, ix]
    if axis == 1:
        return v[iz, i, ix]
    return v[iz, iy, i]


@njit(cache=True, inline="always")
def _diff(a, b, iz, iy, ix, axis):
    # Derivatives of a and b along `axis` with one stencil for both: fourth-order central
    # difference, or near the volume's edge or a NaN in either (masked, or outside after
    # warping) the widest that fits, second-order central, then one-sided. The same stencil
    # matters: at alignment (b = a) the terms grad a . b - grad b . a then vanish voxel by
    # voxel, so stencil changes cannot bias the fixed point. NaN when no neighbour fits.
    p1a = _at(a, iz, iy, ix, axis, 1)
    p1b = _at(b, iz, iy, ix, axis, 1)
    m1a = _at(a, iz, iy, ix, axis, -1)
    m1b = _at(b, iz, iy, ix, axis, -1)
    up = np.isfinite(p1a) and np.isfinite(p1b)
    down = np.isfinite(m1a) and np.isfinite(m1b)
    if up and down:
        p2a = _at(a, iz, iy, ix, axis, 2)
        p2b = _at(b, iz, iy, ix, axis, 2)
        m2a = _at(a, iz, iy, ix, axis, -2)
        m2b = _at(b, iz, iy, ix, axis, -2)
        if (np.isfinite(p2a) and np.isfinite(p2b) and np.isfinite(m2a)
                and np.isfinite(m2b)):
            return ((8.0 * (p1a - m1a) - (p2a - m2a)) / 12.0,
                    (8.0 * (p1b - m1b) - (p2b - m2b)) / 12.0)
        return 0.5 * (p1a - m1a), 0.5 * (p1b - m1b)
    ca = a[iz, iy, ix]
    cb = b[iz, iy, ix]
    if up:
        return p1a - ca, p1b - cb
    if down:
        return ca - m1a, cb - m1b
    return np.nan, np.nan


@njit(cache=True, inline="always")
def _terms(a, b, iz, iy, ix, ma, mb, gain, saturation, t):
    # The products of PRODUCTS at one voxel into t; all zero when the voxel is left out.
    for k in range(t.shape[0]):
        t[k] = 0.0
    va = a[iz, iy, ix]
    vb = b[iz, iy, ix]
    if not (np.isfinite(va) and np.isfinite(vb)):
        return
    da0, db0 = _diff(a, b, iz, iy, ix, 0)
    da1, db1 = _diff(a, b, iz, iy, ix, 1)
    da2, db2 = _diff(a, b, iz, iy, ix, 2)
    db0 *= gain
    db1 *= gain
    db2 *= gain
    if not (np.isfinite(da0) and np.isfinite(da1) and np.isfinite(da2)
            and np.isfinite(db0) and np.isfinite(db1) and np.isfinite(db2)):
        return
    g0 = 0.5 * (da0 + db0)
    g1 = 0.5 * (da1 + db1)
    g2 = 0.5 * (da2 + db2)
    x = va - ma
    y = gain * (vb - mb)
    t[0] = 1.0
    t[1] = x
    t[2] = y
    t[3] = x * x
    t[4] = y * y
    t[5] = x * y
    t[6] = 1.0 if (va >= saturation or vb >= saturation) else 0.0
    t[7] = g0 * g0
    t[8] = g0 * g1
    t[9] = g0 * g2
    t[10] = g1 * g1
    t[11] = g1 * g2
    t[12] = g2 * g2
    t[13] = da0
    t[14] = da1
    t[15] = da2
    t[16] = db0
    t[17] = db1
    t[18] = db2
    t[19] = da0 * y
    t[20] = da1 * y
    t[21] = da2 * y
    t[22] = db0 * x
    t[23] = db1 * x
    t[24] = db2 * x


@njit(cache=True, parallel=True)
def _grid_sums(a, b, ma, mb, gain, saturation, sz, sy, sx, wz, wy, wx):  # pragma: no cover
    # Separable window sums, evaluated only at the subsets: running sums along x per row,
    # then along y, then along z, each cut at the grid's window edges.
    nz, ny, nx = a.shape
    nk = _NK
    gz, gy, gx = len(sz), len(sy), len(sx)
    tab_x = np.zeros((nz, ny, gx, nk))
    for iz in prange(nz):
        t = np.empty(nk)
        run = np.zeros((nx + 1, nk))
        for iy in range(ny):
            for ix in range(nx):
                _terms(a, b, iz, iy, ix, ma, mb, gain, saturation, t)
                for k in range(nk):
                    run[ix + 1, k] = run[ix, k] + t[k]
            for j in range(gx):
                x0 = min(max(sx[j], 0), nx)
                x1 = min(max(sx[j] + wx, 0), nx)
                for k in range(nk):
                    tab_x[iz, iy, j, k] = run[x1, k] - run[x0, k]
    tab_y = np.zeros((nz, gy, gx, nk))
    for iz in prange(nz):
        run = np.zeros((ny + 1, gx, nk))
        for iy in range(ny):
            for j in range(gx):
                for k in range(nk):
                    run[iy + 1, j, k] = run[iy, j, k] + tab_x[iz, iy, j, k]
        for i in range(gy):
            y0 = min(max(sy[i], 0), ny)
            y1 = min(max(sy[i] + wy, 0), ny)
            for j in range(gx):
                for k in range(nk):
                    tab_y[iz, i, j, k] = run[y1, j, k] - run[y0, j, k]
    out = np.zeros((gz, gy, gx, nk))
    for i in prange(gy):
        run = np.zeros((nz + 1, gx, nk))
        for iz in range(nz):
            for j in range(gx):
                for k in range(nk):
                    run[iz + 1, j, k] = run[iz, j, k] + tab_y[iz, i, j, k]
        for h in range(gz):
            z0 = min(max(sz[h], 0), nz)
            z1 = min(max(sz[h] + wz, 0), nz)
            for j in range(gx):
                for k in range(nk):
                    out[h, i, j, k] = run[z1, j, k] - run[z0, j, k]
    return out


def subset_sums(a: np.ndarray, b: np.ndarray, starts: Sequence[np.ndarray],
                window: Sequence[int], saturation: float = np.inf):
    """Per-subset sums of the voxelwise products in `PRODUCTS`, on a grid of subsets.

    Parameters
    ----------
    a, b : ndarray, float32, shape (nz, ny, nx)
        Warped reference-side and deformed-side volumes (NaN = left out).
    starts : three 1D int arrays
        First voxel of the subsets along z, y and x (the subsets are their tensor product,
        as in `dvcpipe.dvc.grid.Grid.starts`); subsets are clipped to the volume.
    window : (wz, wy, wx)
        Subset shape in voxels.
    saturation : float
        Voxels of a or b at or above this value count as saturated.

    Returns
    -------
    sums : ndarray, float64, shape (gz * gy * gx, len(PRODUCTS))
        Subsets in C order of (z, y, x) grid index; sums over the voxels where a, b and
        their gradients (see `_diff`) are finite; a and b centred on their volume means,
        b scaled by `gain`.
    scaling : (float, float, float)
        The means subtracted from a and b, and the gain (standard deviation of a over that
        of b) b was multiplied by.
    """
    a = np.ascontiguousarray(a, dtype=np.float32)
    b = np.ascontiguousarray(b, dtype=np.float32)
    ma, mb, gain = _scaling(a, b)
    st = [np.ascontiguousarray(s, dtype=np.int64) for s in starts]
    out = _grid_sums(a, b, ma, mb, gain, float(saturation), st[0], st[1], st[2],
                     *(int(w) for w in window))
    return out.reshape(-1, len(PRODUCTS)), (ma, mb, gain)


def _gradient_reference(a: np.ndarray, b: np.ndarray, axis: int):
    n = a.shape[axis]
    pad = [(0, 0)] * 3
    pad[axis] = (2, 2)
    wa = np.pad(a, pad, constant_values=np.nan)
    wb = np.pad(b, pad, constant_values=np.nan)

    def at(w, off):
        s = [slice(None)] * 3
        s[axis] = slice(2 + off, 2 + off + n)
        return w[tuple(s)]

    fin = {o: np.isfinite(at(wa, o)) & np.isfinite(at(wb, o)) for o in (-2, -1, 1, 2)}
    up, down = fin[1], fin[-1]
    wide = up & down & fin[2] & fin[-2]
    out = []
    for v, w in ((a, wa), (b, wb)):
        fourth = (8.0 * (at(w, 1) - at(w, -1)) - (at(w, 2) - at(w, -2))) / 12.0
        g = np.where(up, at(w, 1) - v, np.where(down, v - at(w, -1), np.nan))
        g = np.where(up & down, 0.5 * (at(w, 1) - at(w, -1)), g)
        out.append(np.where(wide, fourth, g))
    return out


def subset_sums_reference(a, b, starts, window, saturation=np.inf):
    """Pure-numpy reference of `subset_sums`: voxelwise product volumes, a slice sum each."""
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    ma, mb, gain = _scaling(a, b)
    pairs = [_gradient_reference(a64, b64, ax) for ax in range(3)]
    ga = [p[0] for p in pairs]
    gb = [gain * p[1] for p in pairs]
    ok = (np.isfinite(a64) & np.isfinite(b64) & np.all(np.isfinite(np.stack(ga)), axis=0)
          & np.all(np.isfinite(np.stack(gb)), axis=0))
    x = np.where(ok, a64 - ma, 0.0)
    y = np.where(ok, gain * (b64 - mb), 0.0)
    ga = [np.where(ok, c, 0.0) for c in ga]
    gb = [np.where(ok, c, 0.0) for c in gb]
    g = [0.5 * (p + q) for p, q in zip(ga, gb, strict=True)]
    terms = {"1": ok * 1.0, "a": x, "b": y, "aa": x * x, "bb": y * y, "ab": x * y,
             "sat": ok * ((a64 >= saturation) | (b64 >= saturation))}
    names = "zyx"
    for i in range(3):
        terms[f"a{names[i]}"] = ga[i]
        terms[f"b{names[i]}"] = gb[i]
        terms[f"a{names[i]}b"] = ga[i] * y
        terms[f"b{names[i]}a"] = gb[i] * x
        for j in range(i, 3):
            terms[f"g{names[i]}g{names[j]}"] = g[i] * g[j]
    corners = np.stack([c.ravel() for c in np.meshgrid(*starts, indexing="ij")], axis=1)
    sums = np.empty((len(corners), len(PRODUCTS)))
    for k, c in enumerate(corners):
        sl = tuple(slice(max(int(c[i]), 0), max(int(c[i]) + int(window[i]), 0))
                   for i in range(3))
        for name, p in _P.items():
            sums[k, p] = terms[name][sl].sum()
    return sums, (ma, mb, gain)


@dataclass
class Increments:
    """Gauss-Newton increments of a set of subsets.

    Attributes
    ----------
    du : (nb, 3) float64
        Increment (z, y, x) of the displacement, voxels (same sign as an FFT lag: positive
        when b's content sits at larger coordinates than a's).
    ok : (nb,) bool
        The system was well posed and the step stayed within `max_step`.
    peak : (nb,) float64
        ZNCC of the pair at zero lag (1 = perfect match); NaN without voxels.
    stats : (nb, 4) float64
        Voxels used, standard deviation of a and of b, saturated voxels (the columns of
        `dvcpipe.dvc.fft.extract_subsets`).
    timings : dict
        Seconds spent ("gn_s").
    """

    du: np.ndarray
    ok: np.ndarray
    peak: np.ndarray
    stats: np.ndarray
    timings: dict = field(default_factory=dict)


def gauss_newton(a: np.ndarray, b: np.ndarray, starts: np.ndarray, window: Sequence[int], *,
                 saturation: float = np.inf, max_step: float = 1.0) -> Increments:
    """One Gauss-Newton step of the zero-lag ZNCC per subset pair (see the module notes).

    Parameters
    ----------
    a, b : ndarray, float32, shape (nz, ny, nx)
        Reference warped to x - u/2 and deformed warped to x + u/2 (NaN = left out).
    starts : three 1D int arrays
        First voxel of the subsets along z, y and x (their tensor product, C order).
    window : (wz, wy, wx)
        Subset shape in voxels.
    saturation : float
        Voxels at or above this value count as saturated.
    max_step : float
        Largest increment per axis (voxels) the linearisation is trusted for; subsets
        asking for more are not ok (the caller measures them with the FFT instead).

    Returns
    -------
    Increments
    """
    t0 = time.perf_counter()
    s, (_, _, gain) = subset_sums(a, b, starts, window, saturation)
    nb = len(s)
    n = s[:, _P["1"]]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_a = s[:, _P["a"]] / n
        mean_b = s[:, _P["b"]] / n
        var_a = np.maximum(s[:, _P["aa"]] / n - mean_a ** 2, 0.0)
        var_b = np.maximum(s[:, _P["bb"]] / n - mean_b ** 2, 0.0)
        cov = s[:, _P["ab"]] / n - mean_a * mean_b
        peak = cov / np.sqrt(var_a * var_b)
    stats = np.stack([n, np.sqrt(var_a), np.sqrt(var_b) / gain, s[:, _P["sat"]]], axis=1)
    # Stationarity of the ZNCC at zero lag, both volumes moved by half the increment:
    # r = sum (grad a . b~ - grad b~ . a~) / 2 with a~, b~ centred on the subset and b~ at
    # a's contrast; to first order r = -H d, H = sum g g^T.
    k = np.sqrt(np.divide(var_a, var_b, out=np.zeros_like(var_a), where=var_b > 0))
    names = "zyx"
    h = np.empty((nb, 3, 3))
    r = np.empty((nb, 3))
    for i in range(3):
        for j in range(3):
            lo, hi = min(i, j), max(i, j)
            h[:, i, j] = s[:, _P[f"g{names[lo]}g{names[hi]}"]]
        ax = names[i]
        r[:, i] = 0.5 * k * ((s[:, _P[f"a{ax}b"]] - mean_b * s[:, _P[f"a{ax}"]])
                             - (s[:, _P[f"b{ax}a"]] - mean_a * s[:, _P[f"b{ax}"]]))
    # Jacobi scaling makes the conditioning test independent of the intensity units.
    d = np.sqrt(np.abs(np.einsum("kii->ki", h)))
    usable = np.all(d > 0, axis=1) & (n >= 5) & np.isfinite(k) & (k > 0)
    du = np.full((nb, 3), np.nan)
    ok = np.zeros(nb, dtype=bool)
    if usable.any():
        dk = d[usable]
        hs = h[usable] / (dk[:, :, None] * dk[:, None, :])
        cond = np.linalg.cond(hs)
        good = np.isfinite(cond) & (cond < 1e6)
        step = np.full((int(usable.sum()), 3), np.nan)
        if good.any():
            step[good] = -np.linalg.solve(hs[good], (r[usable][good] / dk[good])[..., None])[
                ..., 0] / dk[good]
        du[usable] = step
        ok[usable] = good & np.all(np.abs(step) <= max_step, axis=1)
    peak = np.where(n > 0, peak, np.nan)
    return Increments(du=du, ok=ok, peak=peak, stats=stats,
                      timings={"gn_s": time.perf_counter() - t0})
