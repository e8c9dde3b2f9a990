"""Synthetic confocal volumes of fibrous gels with a known displacement field.

The deformed volume is rendered by moving the fibres themselves (every sample point along a
fibre is displaced, then the fibres are imaged through a Gaussian PSF with Poisson and read
noise), never by interpolating the reference image, so a known field carries no interpolation
bias into a DVC test or benchmark.

Public surface
--------------
Fibres
    Sample points along a random fibre network (µm, axis order z, y, x).
fibre_network(shape, voxel_size, *, density, fibre_radius_um, seed, ...) -> Fibres
render(fibres, shape, voxel_size, *, displacement=None, ...) -> float32 ZYX volume
render_cell(shape, voxel_size, centre_zyx_um, radius_um, ...) -> float32 ZYX volume
image_gradients(fibres, shape, voxel_size, *, step, ...) -> the noise-free image's exact
    derivative along z, y and x per voxel of translation (for `dvc.cramer_rao_bound`)
translation(shift_um), uniform_strain(gradient, centre_um),
contracting_cell(centre_zyx_um, radius_um, u0_um, n) -> displacement callables
write_series(directory, *, shape, voxel_size, cell_radius_um, u0_um, n, ...) -> dict
    A whole time series of a contracting cell on disk (two-channel ImageJ TIFFs, a repeat
    scan of the reference, ``truth.json``): the test data of the experiment pipeline.
demo_sections(truth, prefix="") -> dict
    The experiment-file sections that analyse a `write_series` directory with the defaults
    (what ``dvcpipe demo`` writes as its experiment.toml).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import tifffile
from numba import njit, prange

from dvcpipe.atomic import atomic_path, write_json
from dvcpipe.errors import check_voxel_size

__all__ = [
    "Fibres",
    "contracting_cell",
    "demo_sections",
    "fibre_network",
    "image_gradients",
    "render",
    "render_cell",
    "translation",
    "uniform_strain",
    "write_series",
]

Displacement = Callable[[np.ndarray, np.ndarray, np.ndarray],
                        tuple[np.ndarray, np.ndarray, np.ndarray]]

# Gaussian footprints are cut at this many standard deviations (relative error < 1e-4).
_CUTOFF_SD = 4.3


@dataclass(frozen=True)
class Fibres:
    """Sample points along the fibres of a network.

    Attributes
    ----------
    points : ndarray, float64, shape (P, 3)
        Positions (z, y, x) in µm of points spaced `step_um` apart along each fibre, in the
        reference configuration, measured from the centre of voxel (0, 0, 0). Points extend
        beyond the imaged volume by a margin so that displaced fibres can enter it.
    fibre : ndarray, int32, shape (P,)
        Index of the fibre each point belongs to.
    radius_um : float
        Fibre radius in µm (widens the imaged profile).
    step_um : float
        Spacing of the points along a fibre in µm.
    """

    points: np.ndarray
    fibre: np.ndarray
    radius_um: float
    step_um: float


def _triple(value, name: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{name} must be finite and non-negative, got {value!r}")
    return arr


def fibre_network(
    shape: Sequence[int],
    voxel_size: Sequence[float],
    *,
    density: float = 0.05,
    fibre_radius_um: float = 0.2,
    seed: int = 0,
    length_um: float = 30.0,
    persistence_um: float = 60.0,
    margin_um: float = 15.0,
    exclude: tuple[Sequence[float], float] | None = None,
) -> Fibres:
    """Generate a random network of gently curved fibres.

    Parameters
    ----------
    shape : (nz, ny, nx)
        Volume shape in voxels.
    voxel_size : (dz, dy, dx)
        Voxel size in µm.
    density : float
        Fibre length per unit volume in µm⁻² (µm of fibre per µm³); 0.05 leaves pores of a few
        µm, like a 2-3 mg/ml fibrin gel at confocal resolution.
    fibre_radius_um : float
        Fibre radius in µm.
    seed : int
        Seed of the random generator (same seed, same network).
    length_um : float
        Mean fibre length in µm (lengths are exponential, at least 2 µm).
    persistence_um : float
        Bending persistence length in µm; fibres are straight for ``inf``.
    margin_um : float
        The network fills the volume plus this margin on every side, so that fibres moved
        inward by up to `margin_um` still fill the field of view.
    exclude : (centre_zyx_um, radius_um), optional
        A sphere (e.g. a cell) left free of fibres.

    Returns
    -------
    Fibres
    """
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise ValueError(f"shape must be three positive ints, got {shape}")
    vs = _triple(voxel_size, "voxel_size")
    if density <= 0 or length_um <= 0 or persistence_um <= 0:
        raise ValueError("density, length_um and persistence_um must be positive")
    rng = np.random.default_rng(seed)
    lo = -margin_um - 0.5 * vs
    hi = (np.array(shape) - 0.5) * vs + margin_um
    box = hi - lo
    n_fibres = max(1, round(density * np.prod(box) / length_um))
    # A quarter of the finest voxel between samples: even a PSF of half a voxel (the
    # narrowest worth imaging) shows no ripple along the fibre, exp(-2 pi^2 4) ~ 1e-34.
    step = 0.25 * float(vs.min())
    pieces, ids = [], []
    for k in range(n_fibres):
        n_steps = max(2, int(max(2.0, rng.exponential(length_um)) / step))
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        # Direction diffuses on the sphere (kicks accumulate, then renormalise): tangent
        # correlation decays over about `persistence_um`.
        kicks = rng.normal(scale=np.sqrt(2.0 * step / persistence_um / 3.0),
                           size=(n_steps, 3))
        tangents = direction + np.cumsum(kicks, axis=0)
        tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
        path = np.cumsum(tangents * step, axis=0)
        path += lo + rng.random(3) * box - path[n_steps // 2]
        pieces.append(path)
        ids.append(np.full(n_steps, k, dtype=np.int32))
    points = np.concatenate(pieces)
    fibre = np.concatenate(ids)
    if exclude is not None:
        centre, radius = exclude
        keep = np.sum((points - np.asarray(centre, float)) ** 2, axis=1) >= float(radius) ** 2
        points, fibre = points[keep], fibre[keep]
    return Fibres(points=points, fibre=fibre, radius_um=float(fibre_radius_um), step_um=step)


@njit(cache=True, parallel=True)
def _splat(points, weight, shape, inv_sigma, reach):  # pragma: no cover - compiled
    # points sorted by z (voxel units); each z-plane is written by one thread: no races.
    nz, ny, nx = shape
    out = np.zeros((nz, ny, nx), dtype=np.float64)
    pz = points[:, 0].copy()
    for iz in prange(nz):
        start = np.searchsorted(pz, iz - reach[0])
        stop = np.searchsorted(pz, iz + reach[0], side="right")
        for p in range(start, stop):
            wz = np.exp(-0.5 * ((iz - pz[p]) * inv_sigma[0]) ** 2) * weight
            y0 = max(0, int(np.ceil(points[p, 1] - reach[1])))
            y1 = min(ny - 1, int(np.floor(points[p, 1] + reach[1])))
            x0 = max(0, int(np.ceil(points[p, 2] - reach[2])))
            x1 = min(nx - 1, int(np.floor(points[p, 2] + reach[2])))
            for iy in range(y0, y1 + 1):
                wzy = wz * np.exp(-0.5 * ((iy - points[p, 1]) * inv_sigma[1]) ** 2)
                for ix in range(x0, x1 + 1):
                    out[iz, iy, ix] += wzy * np.exp(
                        -0.5 * ((ix - points[p, 2]) * inv_sigma[2]) ** 2)
    return out


def splat_reference(points_vox: np.ndarray, weight: float, shape: Sequence[int],
                    sigma_vox: Sequence[float]) -> np.ndarray:
    """Pure-numpy sum of anisotropic Gaussians at `points_vox` (the reference of `_splat`).

    Loops over points; meant for tests on a few hundred points.
    """
    grids = [np.arange(n, dtype=np.float64) for n in shape]
    out = np.zeros(tuple(shape))
    for p in points_vox:
        g = [np.exp(-0.5 * ((grids[a] - p[a]) / sigma_vox[a]) ** 2) for a in range(3)]
        g = [np.where(np.abs(grids[a] - p[a]) <= _CUTOFF_SD * sigma_vox[a], g[a], 0.0)
             for a in range(3)]
        out += weight * g[0][:, None, None] * g[1][None, :, None] * g[2][None, None, :]
    return out


def splat(points_vox: np.ndarray, weight: float, shape: Sequence[int],
          sigma_vox: Sequence[float]) -> np.ndarray:
    """Sum of anisotropic Gaussians (sd `sigma_vox`, voxels) centred at `points_vox`.

    Parameters
    ----------
    points_vox : ndarray, shape (P, 3)
        Centres in voxel coordinates (z, y, x).
    weight : float
        Peak value of each Gaussian.
    shape : (nz, ny, nx)
    sigma_vox : (sz, sy, sx)
        Standard deviations in voxels.

    Returns
    -------
    ndarray, float64, shape `shape`
    """
    sigma = np.asarray(sigma_vox, dtype=np.float64)
    reach = _CUTOFF_SD * sigma
    pts = np.asarray(points_vox, dtype=np.float64).reshape(-1, 3)
    lo, hi = -reach, np.asarray(shape) - 1 + reach
    pts = pts[np.all((pts >= lo) & (pts <= hi), axis=1)]
    pts = np.ascontiguousarray(pts[np.argsort(pts[:, 0], kind="stable")])
    return _splat(pts, float(weight), np.asarray(shape, dtype=np.int64), 1.0 / sigma, reach)


def render(
    fibres: Fibres,
    shape: Sequence[int],
    voxel_size: Sequence[float],
    *,
    displacement: Displacement | None = None,
    psf_sigma_um: float | Sequence[float] = (1.2, 0.4, 0.4),
    photons: float | None = 200.0,
    read_noise: float = 2.0,
    background: float = 0.05,
    bleach: float = 0.0,
    exclude: tuple[Sequence[float], float] | None = None,
    seed: int = 0,
) -> np.ndarray:
    """Image a fibre network through a confocal microscope.

    Parameters
    ----------
    fibres : Fibres
        From `fibre_network`.
    shape : (nz, ny, nx)
        Volume shape in voxels.
    voxel_size : (dz, dy, dx)
        Voxel size in µm.
    displacement : callable, optional
        ``displacement(z, y, x) -> (uz, uy, ux)``, all in µm, evaluated at the reference
        positions of the fibre points; the points are moved by it before imaging.
    psf_sigma_um : float or (sz, sy, sx)
        Standard deviation of the Gaussian point-spread function in µm (axial first).
    photons : float or None
        Expected photon count at the peak of an isolated fibre. None gives the noise-free
        expected image in units of that peak (no Poisson or read noise).
    read_noise : float
        Standard deviation of the Gaussian read noise, in photon counts.
    background : float
        Uniform background, as a fraction of the fibre peak.
    bleach : float
        Fraction of the fibre signal lost to photobleaching (0 = none).
    exclude : (centre_zyx_um, radius_um), optional
        Points inside this sphere (reference configuration) are dropped, e.g. a cell.
    seed : int
        Seed of the noise.

    Returns
    -------
    ndarray, float32, shape `shape`
        Intensity in photon counts (or relative units if `photons` is None).
    """
    shape = tuple(int(n) for n in shape)
    vs = np.asarray(check_voxel_size(voxel_size), dtype=np.float64)
    psf = _triple(psf_sigma_um, "psf_sigma_um")
    if not 0.0 <= bleach < 1.0:
        raise ValueError(f"bleach must be in [0, 1), got {bleach}")
    pts = fibres.points
    if exclude is not None:
        centre, radius = exclude
        pts = pts[np.sum((pts - np.asarray(centre, float)) ** 2, axis=1) >= float(radius) ** 2]
    if displacement is not None:
        uz, uy, ux = displacement(pts[:, 0], pts[:, 1], pts[:, 2])
        pts = pts + np.stack([np.broadcast_to(c, pts.shape[:1]) for c in (uz, uy, ux)], axis=1)
    # A solid fibre of radius R seen through the PSF: its cross-section's second moment adds
    # R^2/4 per axis to the PSF variance.
    sigma_um = np.sqrt(psf ** 2 + fibres.radius_um ** 2 / 4.0)
    sigma_vox = sigma_um / vs
    # Sample weight such that an isolated fibre along its finest axis peaks at 1.
    weight = fibres.step_um / (np.sqrt(2.0 * np.pi) * float(sigma_um.min()))
    signal = splat(pts / vs, weight, shape, sigma_vox)
    expected = background + (1.0 - bleach) * signal
    if photons is None:
        return expected.astype(np.float32)
    rng = np.random.default_rng(seed)
    counts = rng.poisson(expected * photons).astype(np.float64)
    counts += rng.normal(scale=read_noise, size=shape)
    return counts.astype(np.float32)


def render_cell(
    shape: Sequence[int],
    voxel_size: Sequence[float],
    centre_zyx_um: Sequence[float],
    radius_um: float,
    *,
    psf_sigma_um: float | Sequence[float] = (1.2, 0.4, 0.4),
    photons: float | None = 200.0,
    read_noise: float = 2.0,
    background: float = 0.05,
    seed: int = 0,
) -> np.ndarray:
    """Image a uniformly stained spherical cell body (the cell channel).

    Parameters
    ----------
    shape, voxel_size
        As in `render`.
    centre_zyx_um : (z, y, x)
        Cell centre in µm from the centre of voxel (0, 0, 0).
    radius_um : float
        Cell radius in µm.
    psf_sigma_um, photons, read_noise, background, seed
        As in `render`; the cell interior has intensity 1 (before `photons`).

    Returns
    -------
    ndarray, float32, shape `shape`
    """
    from scipy.ndimage import gaussian_filter  # slow to import; only the cell image needs it

    shape = tuple(int(n) for n in shape)
    vs = _triple(voxel_size, "voxel_size")
    psf = _triple(psf_sigma_um, "psf_sigma_um")
    # Supersample the sphere edge 4x per axis so its blurred boundary is smooth.
    sub = 4
    offsets = (np.arange(sub) + 0.5) / sub - 0.5
    inside = np.zeros(shape)
    axes = [np.arange(n, dtype=np.float64) for n in shape]
    for oz in offsets:
        for oy in offsets:
            for ox in offsets:
                z = (axes[0] + oz) * vs[0] - centre_zyx_um[0]
                y = (axes[1] + oy) * vs[1] - centre_zyx_um[1]
                x = (axes[2] + ox) * vs[2] - centre_zyx_um[2]
                r2 = z[:, None, None] ** 2 + y[None, :, None] ** 2 + x[None, None, :] ** 2
                inside += r2 <= radius_um ** 2
    inside /= sub ** 3
    expected = background + gaussian_filter(inside, psf / vs, mode="nearest")
    if photons is None:
        return expected.astype(np.float32)
    rng = np.random.default_rng(seed)
    counts = rng.poisson(expected * photons).astype(np.float64)
    counts += rng.normal(scale=read_noise, size=shape)
    return counts.astype(np.float32)


def image_gradients(fibres: Fibres, shape: Sequence[int], voxel_size: Sequence[float], *,
                    step: float = 0.05, **render_kwargs: Any) -> list[np.ndarray]:
    """Derivative of the noise-free image with respect to a translation of the fibres.

    The central difference of two renderings with the fibres moved by `step` voxels each
    way along each axis: exact for the model to O(step^2), where differences of the image
    itself read low wherever it varies within a few voxels.

    Parameters
    ----------
    fibres, shape, voxel_size
        As for `render`.
    step : float
        Half the difference step, voxels.
    **render_kwargs
        Passed to `render` (e.g. `psf_sigma_um`, `background`, `bleach`); `photons`,
        `displacement` and `seed` are set here.

    Returns
    -------
    list of three ndarrays, float64, shape `shape`
        d image / d u along z, y and x, per voxel of displacement, in units of the fibre
        peak (multiply by the photon count for counts).
    """
    if not step > 0:
        raise ValueError(f"step must be positive, got {step}")
    vs = _triple(voxel_size, "voxel_size")
    out = []
    for a in range(3):
        shift = np.zeros(3)
        shift[a] = step * vs[a]
        up, down = (render(fibres, shape, voxel_size, photons=None,
                           displacement=translation(sign * shift), **render_kwargs)
                    for sign in (1.0, -1.0))
        out.append((up.astype(np.float64) - down) / (2.0 * step))
    return out


def translation(shift_um: Sequence[float]) -> Displacement:
    """A rigid translation ``u = shift_um`` (uz, uy, ux) in µm."""
    s = np.asarray(shift_um, dtype=np.float64).reshape(3)

    def field(z, y, x):
        shape = np.broadcast(z, y, x).shape
        return tuple(np.full(shape, s[a]) for a in range(3))

    return field


def uniform_strain(gradient: np.ndarray, centre_um: Sequence[float]) -> Displacement:
    """A homogeneous deformation ``u = G (X - c)`` in µm.

    Parameters
    ----------
    gradient : (3, 3) array
        Displacement gradient du_i/dX_j (rows uz, uy, ux; columns z, y, x), dimensionless.
    centre_um : (z, y, x)
        The point that does not move, in µm.
    """
    g = np.asarray(gradient, dtype=np.float64).reshape(3, 3)
    c = np.asarray(centre_um, dtype=np.float64).reshape(3)

    def field(z, y, x):
        d = (np.asarray(z) - c[0], np.asarray(y) - c[1], np.asarray(x) - c[2])
        return tuple(g[i, 0] * d[0] + g[i, 1] * d[1] + g[i, 2] * d[2] for i in range(3))

    return field


def contracting_cell(centre_zyx_um: Sequence[float], radius_um: float, u0_um: float,
                     n: float) -> Displacement:
    """Radial inward field of a contracting cell: ``u = -u0 (a/r)^n r_hat`` for r >= a.

    Inside the cell (r < a) the field falls linearly to zero at the centre,
    ``u = -u0 (r/a) r_hat``, so it is continuous and finite everywhere.

    Parameters
    ----------
    centre_zyx_um : (z, y, x)
        Cell centre in µm.
    radius_um : float
        Cell radius a in µm.
    u0_um : float
        Inward displacement of the cell surface in µm (positive = contraction).
    n : float
        Decay power.
    """
    c = np.asarray(centre_zyx_um, dtype=np.float64).reshape(3)
    a = float(radius_um)
    if a <= 0:
        raise ValueError(f"radius_um must be positive, got {radius_um}")

    def field(z, y, x):
        d = np.stack(np.broadcast_arrays(np.asarray(z, float) - c[0],
                                         np.asarray(y, float) - c[1],
                                         np.asarray(x, float) - c[2]))
        r = np.sqrt(np.sum(d ** 2, axis=0))
        safe = np.maximum(r, 1e-12 * a)
        mag = np.where(r >= a, u0_um * (a / safe) ** n, u0_um * r / a)
        return tuple(-mag * d[i] / safe for i in range(3))

    return field


def write_series(
    directory: str | Path,
    *,
    shape: tuple[int, int, int] = (48, 128, 128),
    voxel_size: tuple[float, float, float] = (2.0, 1.0, 1.0),
    cell_radius_um: float = 5.0,
    u0_um: tuple[float, ...] = (0.8, 1.6, 2.4),
    n: float = 0.5,
    density: float = 0.05,
    psf_sigma_um: tuple[float, float, float] = (1.2, 0.6, 0.6),
    photons: float = 200.0,
    repeat: bool = True,
    seed: int = 0,
    stack_prefix: str = "stacks",
) -> dict[str, Any]:
    """Write a synthetic confocal time series of a contracting cell in a fibrous gel to disk.

    Stack 0 is the relaxed gel; stack t (t = 1..len(u0_um)) is the same fibre network
    displaced by ``u = -u0_um[t-1] (a/r)^n r_hat`` around a cell of radius a at the volume's
    centre (fibres themselves are moved, then imaged with fresh noise). Each stack is an
    ImageJ TIFF ``<stack_prefix>/t<t>.tif`` with two channels (0: gel, 1: cell) and its voxel
    size; ``repeat.tif`` (with `repeat`) is a second scan of stack 0's gel with new noise.
    ``truth.json`` records the field. Every file is written atomically.

    Returns
    -------
    dict
        The truth: centre (µm), radius, u0 per time point, n, voxel size, files.
    """
    directory = Path(directory)
    vs = tuple(float(v) for v in voxel_size)
    centre = tuple(float((s - 1) * d / 2.0) for s, d in zip(shape, vs, strict=True))
    fibres = fibre_network(shape, vs, density=density, seed=seed,
                                     exclude=(centre, cell_radius_um))
    amplitudes = (0.0, *map(float, u0_um))
    files = []

    def write(path: Path, channels: list[np.ndarray]) -> None:
        data = np.stack(channels, axis=1) if len(channels) > 1 else channels[0]
        with atomic_path(path) as tmp:
            tifffile.imwrite(tmp, data.astype(np.float32), imagej=True,
                             resolution=(1.0 / vs[2], 1.0 / vs[1]),
                             metadata={"axes": "ZCYX" if len(channels) > 1 else "ZYX",
                                       "spacing": vs[0], "unit": "um"})

    for t, u0 in enumerate(amplitudes):
        field_fn = contracting_cell(centre, cell_radius_um, u0, n) if u0 else None
        gel = render(fibres, shape, vs, displacement=field_fn,
                               psf_sigma_um=psf_sigma_um, photons=photons,
                               seed=seed * 1000 + t)
        # The contracting cell shrinks by u0; its centre stays.
        cell = render_cell(shape, vs, centre, cell_radius_um - u0,
                                     psf_sigma_um=psf_sigma_um, photons=photons,
                                     seed=seed * 1000 + 500 + t)
        path = directory / stack_prefix / f"t{t}.tif"
        write(path, [gel, cell])
        files.append(path)
    truth = {
        "field": "u = -u0 (a/r)^n r_hat for r >= a",
        "centre_um": list(centre), "cell_radius_um": cell_radius_um,
        "u0_um": list(amplitudes[1:]), "n": n, "voxel_size_um": list(vs),
        "shape": list(shape), "stacks": [str(p.relative_to(directory)) for p in files],
    }
    if repeat:
        gel = render(fibres, shape, vs, psf_sigma_um=psf_sigma_um, photons=photons,
                               seed=seed * 1000 + 999)
        write(directory / "repeat.tif", [gel])
        truth["repeat"] = "repeat.tif"
    write_json(directory / "truth.json", truth)
    return truth


def demo_sections(truth: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Experiment-file sections for a `dvcpipe.synthetic.write_series` directory.

    Only the files, the matrix channel and the cell channel (and the repeat scan for the
    noise) are given: every setting is the default a user gets. `prefix` is put before
    every file name (e.g. ``"../out/demo/"``).
    """
    return {
        "kind": "experiment",
        "input": {"stacks": [prefix + s for s in truth["stacks"]], "channel": 0,
                  "cell_channel": 1,
                  "repeat": prefix + truth["repeat"] if "repeat" in truth else None},
        "cells": [{"label": "demo"}],
        "noise": {"method": "repeat" if "repeat" in truth else "roughness"},
    }
