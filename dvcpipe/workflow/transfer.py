"""What the correlation returns for a known cell field, measured on the data's own images.

A subset measures a texture-weighted average of the field over its window, and the grid's
interpolation and the predictor's smoothing shape it further, so next to a cell, where u(r)
is steep, the field reads low; with coarsely sampled images the whole field also reads a few
per cent high (peak locking). Both depend on the images' texture, the window and the field's
own shape, so no closed-form model matches them. They are measured instead: the reference
stack's content is moved by minus and plus half the model field that the first fit gives
(`calibration_pair`, `move_volume`), the two images are correlated with the run's settings
and cell mask, and the ratio of the model to what came back, sampled along the cells' paths
as the data are, is the gain of every sample (`sample_gain`): it holds the transfer and the
paths' interpolation together. The data's
samples times the gain are refitted, and the calibration repeats with the new fit until the
power stops changing (`calibrate`).

Public surface
--------------
CellModel
    One cell's fitted field ``u = sign · A r^-n r̂`` (r ≥ the cell radius, linear inside).
model_displacement(models, points_um) -> ndarray
    The summed model field at points, µm.
move_volume(volume, models, voxel_size) -> (ndarray, int)
    The volume as imaged after its content moved by the model field.
calibration_pair(reference, models, voxel_size) -> (ndarray, ndarray)
    The reference's content moved by -u/2 and +u/2: a pair whose displacement is u.
sample_gain(calibration, paths, models, voxel_size) -> ndarray
    Gain |model · d| / |measured · d| of every path sample (d: the path's direction).
Transfer
    The record of a calibration: rounds, the powers per round, convergence, time.
calibrate(profiles, reference, models_of, rescale, *, settings, mask, voxel_size, ...)
    -> (profiles, Transfer)
calibrate_profiles(profiles, reference, fields, *, fit, point_sd, snr, ...)
    -> (profiles, Transfer): `calibrate` with the models the profiles' own fits give
run_settings(field) -> Settings : the settings a stored field was correlated with
field_signs(field, bodies) -> list of ±1 : whether each cell's field points at it
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd
from numba import njit, prange

from dvcpipe.dvc import Settings, correlate
from dvcpipe.dvc.warp import prefilter, warp
from dvcpipe.errors import InputError
from dvcpipe.fit import fit_cells
from dvcpipe.paths import profile_noise, sample_paths
from dvcpipe.workflow.profiles import rescaled

__all__ = ["CellModel", "Transfer", "calibrate", "calibrate_profiles", "calibration_pair",
           "field_signs", "model_displacement", "move_volume", "run_settings", "sample_gain"]

#: Gains outside this range mean the calibration did not see the model field: the point is
#: left out rather than scaled.
GAIN_RANGE = (0.5, 2.0)
#: Below this model amplitude (voxels) the calibration's own error is comparable to the
#: field, so the gain fades to 1 (the far field, where the transfer is nearly flat).
MIN_AMPLITUDE_VOX = 0.05


@dataclass(frozen=True)
class CellModel:
    """A fitted cell field ``u(r) = sign · A r^-n r̂`` (µm; r in µm from the centre).

    Inside ``radius_um`` the magnitude falls linearly to zero at the centre, so the field is
    continuous and finite everywhere. ``sign`` is -1 for a field pointing at the cell
    (contraction), +1 for one pointing away.
    """

    centre_um: tuple[float, float, float]
    radius_um: float
    A: float
    n: float
    sign: float = -1.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.A) and np.isfinite(self.n)):
            raise InputError(f"cell model needs a finite fit, got A={self.A}, n={self.n}")
        if not self.radius_um > 0:
            raise InputError(f"cell model radius must be > 0 µm, got {self.radius_um}")


def model_displacement(models: Sequence[CellModel], points_um: np.ndarray) -> np.ndarray:
    """The summed model field of `models` at `points_um`.

    Parameters
    ----------
    models : sequence of CellModel
    points_um : ndarray, shape (3, ...)
        Positions (z, y, x), µm.

    Returns
    -------
    ndarray, float64, shape (3, ...)
        Displacement (uz, uy, ux), µm.
    """
    p = np.asarray(points_um, dtype=np.float64)
    flat = np.ascontiguousarray(p.reshape(3, -1))
    out = np.empty_like(flat)
    _field_at_points(flat, *_model_arrays(models), out)
    return out.reshape(p.shape)


def _model_arrays(models: Sequence[CellModel]) -> tuple[np.ndarray, ...]:
    """The models as arrays for the compiled kernels: centres (K, 3), radius, A, n, sign."""
    return (np.array([m.centre_um for m in models], dtype=np.float64).reshape(-1, 3),
            np.array([m.radius_um for m in models], dtype=np.float64),
            np.array([m.A for m in models], dtype=np.float64),
            np.array([m.n for m in models], dtype=np.float64),
            np.array([m.sign for m in models], dtype=np.float64))


@njit(cache=True, inline="always")
def _field(z, y, x, centres, radius, amp, power, sign):  # pragma: no cover - compiled
    """The summed model field at one point (µm)."""
    uz = uy = ux = 0.0
    for k in range(radius.size):
        dz, dy, dx = z - centres[k, 0], y - centres[k, 1], x - centres[k, 2]
        r = np.sqrt(dz * dz + dy * dy + dx * dx)
        a = radius[k]
        safe = max(r, 1e-9 * a)
        if r >= a:
            mag = amp[k] * safe ** -power[k]
        else:
            mag = amp[k] * a ** -power[k] * r / a
        f = sign[k] * mag / safe
        uz += f * dz
        uy += f * dy
        ux += f * dx
    return uz, uy, ux


@njit(cache=True, parallel=True)
def _field_at_points(points, centres, radius, amp, power, sign, out):  # pragma: no cover
    for i in prange(points.shape[1]):
        out[0, i], out[1, i], out[2, i] = _field(points[0, i], points[1, i], points[2, i],
                                                 centres, radius, amp, power, sign)


@njit(cache=True, parallel=True)
def _inverse_offsets(shape, vs, centres, radius, amp, power, sign, tol_vox, max_iterations,
                     offset, iterations):  # pragma: no cover - compiled
    """Per voxel x, the X solving X = x - u(X) (fixed point), stored as (X - x) / vs.

    ``iterations[z]`` gets the most any voxel of plane z needed, max_iterations + 1 where
    one did not converge.
    """
    nz, ny, nx = shape[0], shape[1], shape[2]
    for iz in prange(nz):
        worst = 0
        for iy in range(ny):
            for ix in range(nx):
                z, y, x = iz * vs[0], iy * vs[1], ix * vs[2]
                Z, Y, X = z, y, x
                used = max_iterations + 1
                for k in range(1, max_iterations + 1):
                    uz, uy, ux = _field(Z, Y, X, centres, radius, amp, power, sign)
                    nZ, nY, nX = z - uz, y - uy, x - ux
                    change = max(abs(nZ - Z) / vs[0], abs(nY - Y) / vs[1],
                                 abs(nX - X) / vs[2])
                    Z, Y, X = nZ, nY, nX
                    if change < tol_vox:
                        used = k
                        break
                worst = max(worst, used)
                offset[0, iz, iy, ix] = (Z - z) / vs[0]
                offset[1, iz, iy, ix] = (Y - y) / vs[1]
                offset[2, iz, iy, ix] = (X - x) / vs[2]
        iterations[iz] = worst


def move_volume(volume: np.ndarray, models: Sequence[CellModel],
                voxel_size: Sequence[float], *, tolerance_vox: float = 1e-3,
                max_iterations: int = 50,
                coefficients: np.ndarray | None = None) -> tuple[np.ndarray, int]:
    """The volume as imaged after its content moved by the model field.

    Content at reference position X appears at ``X + u(X)``: every output voxel x samples
    the input at the X that solves ``X = x - u(X)`` (fixed-point iteration), by quintic
    B-spline. Output voxels whose X lies outside keep their input value.

    Parameters
    ----------
    volume : ndarray, shape (nz, ny, nx)
        Never modified.
    models : sequence of CellModel
    voxel_size : (dz, dy, dx)
        µm.
    tolerance_vox, max_iterations
        Convergence of the inversion: the largest change of X below `tolerance_vox` voxels.
    coefficients : ndarray, float32, shape (nz, ny, nx), optional
        The volume's quintic B-spline coefficients (``dvcpipe.dvc.warp.prefilter(volume,
        5)``) when already computed; by default computed here.

    Returns
    -------
    moved : ndarray, float32, shape (nz, ny, nx)
    iterations : int
        The most fixed-point iterations any slab needed.

    Raises
    ------
    InputError
        The inversion does not converge: the field folds the volume (|∇u| ≥ 1).
    """
    vol = np.asarray(volume, dtype=np.float32)
    offset = np.empty((3, *vol.shape), dtype=np.float32)
    per_plane = np.zeros(vol.shape[0], dtype=np.int64)
    _inverse_offsets(np.array(vol.shape, dtype=np.int64),
                     np.asarray(voxel_size, dtype=np.float64), *_model_arrays(models),
                     float(tolerance_vox), int(max_iterations), offset, per_plane)
    it = int(per_plane.max(initial=0))
    if it > max_iterations:
        raise InputError("the fitted cell field folds the volume (its gradient reaches "
                         "1): no calibration of the correlation is possible")
    if coefficients is None:
        coefficients = prefilter(vol, 5)
    moved = warp(coefficients, offset, 1.0, interpolation="quintic")
    return np.where(np.isfinite(moved), moved, vol).astype(np.float32), it


def calibration_pair(reference: np.ndarray, models: Sequence[CellModel],
                     voxel_size: Sequence[float], *,
                     coefficients: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Two images of the reference's content, moved by -u/2 and by +u/2 of the model field.

    Their displacement is the model field, as between the reference and a stack of the
    series. Both images are interpolated once (`move_volume`), as both stacks of a data pair
    are sampled alike; moving the reference alone would smooth only one image of the pair,
    and with coarsely sampled images that alone shifts the correlation's sub-voxel bias
    (docs/experiment.md, "The correlation's transfer").

    Parameters
    ----------
    reference : ndarray, shape (nz, ny, nx)
        Never modified.
    models : sequence of CellModel
    voxel_size : (dz, dy, dx)
        µm.
    coefficients : ndarray, optional
        The reference's quintic B-spline coefficients, when already computed
        (`move_volume`).

    Returns
    -------
    first, second : ndarray, float32, shape (nz, ny, nx)
    """
    def half(sign: float) -> list[CellModel]:
        return [dataclasses.replace(m, A=0.5 * m.A, sign=sign * m.sign) for m in models]

    if coefficients is None:
        coefficients = prefilter(np.asarray(reference, dtype=np.float32), 5)
    first, _ = move_volume(reference, half(-1.0), voxel_size, coefficients=coefficients)
    second, _ = move_volume(reference, half(1.0), voxel_size, coefficients=coefficients)
    return first, second


def sample_gain(calibration, paths, models: Sequence[CellModel],
                voxel_size: Sequence[float]) -> np.ndarray:
    """Gain ``|model · d| / |measured · d|`` of every path sample of a calibration field.

    The calibration field is sampled along `paths` exactly as the data are
    (`dvcpipe.paths.sample_paths`), so the gain holds the correlation's transfer and the
    sampling's interpolation together; the model is evaluated at the sample points.

    Parameters
    ----------
    calibration : DisplacementField
        The correlation of the two images of `calibration_pair`.
    paths : dvcpipe.paths.RadialPaths
    models : sequence of CellModel
    voxel_size : (dz, dy, dx)
        µm.

    Returns
    -------
    ndarray, float64, shape (n_paths, n_r)
        Fades to 1 where the model is below `MIN_AMPLITUDE_VOX`; NaN where the calibration
        has no sample or its gain is outside `GAIN_RANGE` (the sample is then dropped).
    """
    measured = sample_paths(calibration, paths)
    # The pair's first image holds at a path point the content of the reference position
    # half a displacement further on; the displacement measured there is the model's at it.
    pts = _half_way_source(models, np.moveaxis(paths.points(), -1, 0))
    # The same quantity as the samples: the model's component along each path.
    model = np.abs(np.sum(model_displacement(models, pts)
                          * np.moveaxis(paths.directions, -1, 0)[:, :, None], axis=0))
    with np.errstate(divide="ignore", invalid="ignore"):
        raw = model / measured
    weight = np.clip(model / (MIN_AMPLITUDE_VOX * float(np.min(voxel_size))), 0.0, 1.0)
    gain = 1.0 + weight * (raw - 1.0)
    bad = ~np.isfinite(gain) | (gain < GAIN_RANGE[0]) | (gain > GAIN_RANGE[1])
    return np.where(bad, np.nan, gain)


def _half_way_source(models: Sequence[CellModel], points_um: np.ndarray,
                     iterations: int = 30) -> np.ndarray:
    """The reference positions X whose content the half-way-back image holds at `points_um`.

    The first image of `calibration_pair` is the content moved by -u/2, so its position x
    holds what was at ``X = x + u(X)/2`` (fixed-point iteration; |∇u| < 1 where
    `move_volume` succeeded), and the pair's displacement there is u(X).
    """
    x = np.asarray(points_um, dtype=np.float64)
    X = x.copy()
    for _ in range(iterations):
        X = x + 0.5 * model_displacement(models, X)
    return X


@dataclass
class Transfer:
    """How the transfer calibration went.

    Attributes
    ----------
    rounds : int
        Calibration correlations run.
    powers : list of dict
        The fitted n of every cell: before any correction, then after each round.
    converged : bool
        The last round changed no cell's n by more than the tolerance.
    seconds : float
    tolerance : float
    uncorrected : set of str
        Cells left as measured: the calibration lost most of their profile.
    """

    rounds: int = 0
    powers: list[dict[str, float]] = field(default_factory=list)
    converged: bool = False
    seconds: float = 0.0
    tolerance: float = 0.01
    uncorrected: set[str] = field(default_factory=set)

    def record(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return {"method": "calibrate", "rounds": self.rounds, "powers": self.powers,
                "converged": self.converged, "seconds": round(self.seconds, 2),
                "tolerance": self.tolerance, "uncorrected": sorted(self.uncorrected)}


def calibrate(
    profiles: Sequence,
    reference: np.ndarray,
    models_of: Callable[[Sequence], dict[str, CellModel]],
    rescale: Callable[[Any, np.ndarray], Any],
    *,
    settings,
    mask: np.ndarray | None,
    voxel_size: Sequence[float],
    tolerance: float = 0.01,
    max_rounds: int = 3,
    workers: int | None = None,
    log: Callable[[str], None] | None = None,
) -> tuple[list, Transfer]:
    """Correct the cells' u(r) for the correlation's transfer of their fields.

    Parameters
    ----------
    profiles : sequence of dvcpipe.workflow.CellProfile
        The measured profiles (all fields against `reference`); not modified.
    reference : ndarray, shape (nz, ny, nx)
        The reference stack's matrix channel.
    models_of : callable
        ``models_of(profiles) -> {label: CellModel}``: the cells' fits (a cell whose fit
        fails is left out, and left uncorrected).
    rescale : callable
        ``rescale(profile, gain) -> profile`` (`dvcpipe.workflow.rescaled`).
    settings : dvcpipe.dvc.Settings
        The run's settings with its window and spacing fixed.
    mask : ndarray of bool, optional
        The cell bodies the run left out of its subsets.
    voxel_size : (dz, dy, dx)
        µm.
    tolerance : float
        Convergence: no cell's n changes by more than this in a round.
    max_rounds : int
        Cap on the calibration correlations.
    workers : int, optional
        Compute threads.
    log : callable, optional
        Receives one line per round.

    Returns
    -------
    corrected : list of CellProfile
    transfer : Transfer
    """
    t0 = time.perf_counter()
    out = Transfer(tolerance=tolerance)
    coefficients = None
    corrected = list(profiles)
    models = models_of(corrected)
    out.powers.append({k: float(m.n) for k, m in models.items()})
    for _ in range(max_rounds):
        if not models:
            break
        if coefficients is None:
            coefficients = prefilter(np.asarray(reference, dtype=np.float32), 5)
        first, second = calibration_pair(reference, list(models.values()), voxel_size,
                                         coefficients=coefficients)
        cal = correlate(first, second, voxel_size=voxel_size, settings=settings,
                        mask=mask, workers=workers)
        corrected = []
        for cp in profiles:
            fixed = cp
            if cp.label in models:
                fixed = rescale(cp, sample_gain(cal, cp.profile.paths,
                                                list(models.values()), voxel_size))
                # A calibration that lost most of a profile did not see the model field
                # there: the cell stays as measured, and the record says so.
                if len(fixed.table) < max(1, len(cp.table) // 2):
                    fixed = cp
                    out.uncorrected.add(cp.label)
                else:
                    out.uncorrected.discard(cp.label)
            corrected.append(fixed)
        out.rounds += 1
        new = models_of(corrected)
        out.powers.append({k: float(m.n) for k, m in new.items()})
        change = max((abs(new[k].n - models[k].n) for k in new if k in models),
                     default=np.inf)
        if log is not None:
            powers = ", ".join(f"cell {k}: {m.n:.3f}" for k, m in new.items())
            log(f"transfer calibration, round {out.rounds}: n = {powers} "
                f"(change {change:.3f})")
        models = new
        if change <= tolerance:
            out.converged = True
            break
    out.seconds = time.perf_counter() - t0
    return corrected, out


def calibrate_profiles(profiles: Sequence, reference: np.ndarray, fields: Sequence, *,
                       fit: Any, point_sd: float, snr: float, mask: np.ndarray | None,
                       voxel_size: Sequence[float], tolerance: float, max_rounds: int,
                       workers: int | None = None,
                       log: Callable[[str], None] | None = None) -> tuple[list, Transfer]:
    """`calibrate` the cells' profiles with the models their own fits give.

    Each round fits every cell's profile (``fit``, a `dvcpipe.fit.FitOptions`, with 10
    resamples: only A and n are used) into a `CellModel` whose sign is that of the cell's
    field in the last time point (`field_signs`), and rescales the profiles by the gain
    (`dvcpipe.workflow.rescaled`, ending each where |u| meets `snr` noise SDs). The
    correlation uses the settings the first stored field was correlated with.

    Parameters
    ----------
    profiles : sequence of CellProfile
    reference : ndarray, shape (nz, ny, nx)
        The reference stack's matrix channel.
    fields : sequence of DisplacementField
        The run's fields (time point k + 1 at index k).
    fit : FitOptions
    point_sd : float
        Noise SD of one component at one grid point, µm.
    snr : float
    mask : ndarray of bool, optional
        The cells left out of the subsets, as in the run.
    voxel_size : (dz, dy, dx)
        µm.
    tolerance, max_rounds, workers, log
        As `calibrate`.

    Returns
    -------
    (list of CellProfile, Transfer)
    """
    signs = dict(zip([p.label for p in profiles],
                     field_signs(fields[-1], [p.body for p in profiles]), strict=True))

    def models_of(profs) -> dict:
        profs = [p for p in profs if len(p.table)]
        if not profs:
            return {}
        table = pd.concat([p.table for p in profs], ignore_index=True)
        opts = dataclasses.replace(fit, n_boot=10, noise_sd=profile_noise(point_sd, table))
        fits = fit_cells(table, opts).fits.set_index("cell")
        out = {}
        for p in profs:
            A, n = float(fits.loc[p.label, "A"]), float(fits.loc[p.label, "n"])
            radius = p.body.radius_um or 0.5 * float(p.profile.paths.r_um[0])
            if np.isfinite(A) and np.isfinite(n) and A > 0:
                out[p.label] = CellModel(tuple(map(float, p.body.centre_um)), radius, A, n,
                                         signs[p.label])
        return out

    return calibrate(
        profiles, reference, models_of,
        lambda cp, gain: rescaled(cp, gain, point_sd=point_sd, snr=snr),
        settings=run_settings(fields[0]), mask=mask, voxel_size=voxel_size,
        tolerance=tolerance, max_rounds=max_rounds, workers=workers, log=log)


def run_settings(fld) -> Settings:
    """The settings a stored field was correlated with, its window and spacing fixed."""
    return Settings.from_preset() if fld.settings is None else fld.settings.as_settings()


def field_signs(fld, bodies: Sequence) -> list[float]:
    """-1 where a cell's field points at it (contraction), +1 where it points away."""
    grid = np.stack(np.meshgrid(*fld.grid, indexing="ij"))
    u = np.asarray(fld.u, dtype=np.float64)
    out = []
    for body in bodies:
        d = grid - np.asarray(body.centre_um, dtype=np.float64).reshape(3, 1, 1, 1)
        r = np.sqrt(np.sum(d ** 2, axis=0))
        radial = np.sum(u * d, axis=0) / np.maximum(r, 1e-9)
        near = np.asarray(fld.valid, dtype=bool) & (r > 0)
        out.append(-1.0 if float(np.sum(radial[near] / np.maximum(r[near], 1e-9))) < 0
                   else 1.0)
    return out
