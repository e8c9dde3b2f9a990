"""Where a sample's correlation windows miss the cell, and which paths pass near another.

Public surface
--------------
window_extent_um(field), clearance_box_um(field)
    The edge of a field's final correlation window, µm, and the half-edges of the box a
    sample's interpolated value depends on (half a window plus one grid spacing), from the
    field's resolved settings (`dvcpipe.dvc.DisplacementField.settings`).
clear_of_cell(points, body, centre, half), first_clear_radius(centre, directions, body, ...)
    Whether a sample's box misses the cell body; per direction, the radius beyond which it
    does (where a path starts by default: its value is the local displacement there).
room_for_paths(body, settings, *, volume_shape)
    How many directions have room for a path on the grid resolved settings (window,
    spacing, voxel size) would leave, before any correlation.
body_radius_um(body), near_other_cells(centre, directions, starts, ends, avoid, window_um)
    A body's radius (its own or its mask's equivalent sphere); which paths pass within two
    radii plus a window of another cell's centre.

Why a path starts where the windows clear the cell: a grid point's displacement is measured
from a whole correlation window, so where the window overlaps the cell (which has no matrix
texture, and is left out of the subsets) or the steep near field, the value is biased low.
Beyond half a window and one grid spacing from the cell the iterated, warped correlation
returns the local displacement (docs/experiment.md gives the measurement).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.dvc.grid import make_grid
from dvcpipe.dvc.settings import ResolvedSettings
from dvcpipe.paths.centre import CellBody
from dvcpipe.paths.geometry import _exit_radius, fibonacci_directions
from dvcpipe.paths.spec import PathSpec

__all__ = [
    "body_radius_um",
    "clear_of_cell",
    "clearance_box_um",
    "first_clear_radius",
    "near_other_cells",
    "room_for_paths",
    "window_extent_um",
]


def window_extent_um(field: DisplacementField) -> np.ndarray | None:
    """Edge (z, y, x) in µm of the final correlation window a field was measured with.

    ``field.settings.window_um`` (`dvcpipe.dvc.ResolvedSettings`); None for a field
    without resolved settings.
    """
    if field.settings is None:
        return None
    return np.asarray(field.settings.window_um, dtype=np.float64)


def clearance_box_um(field: DisplacementField) -> np.ndarray | None:
    """Half-edges (z, y, x) µm of the box a sample's measured value depends on.

    A sample is interpolated from the 8 grid points around it, and each of those is the
    displacement of a correlation window: the value depends on the image within half a
    window plus one grid spacing of the sample: ``field.settings.clearance_box_um``
    (`dvcpipe.dvc.ResolvedSettings`). None without resolved settings.
    """
    if field.settings is None:
        return None
    return np.asarray(field.settings.clearance_box_um, dtype=np.float64)


def clear_of_cell(points_um: np.ndarray, body: CellBody | None, centre_um: np.ndarray,
                  half_um: np.ndarray, voxel_size=None) -> np.ndarray:
    """Whether the box of half-edges `half_um` around each point misses the cell body.

    Parameters
    ----------
    points_um : ndarray, shape (..., 3)
        Positions (z, y, x) µm.
    body : CellBody or None
        With a mask (and `voxel_size`), the box must hold no mask voxel; with only a radius,
        it must lie outside the sphere of that radius; with neither (a bare centre), it must
        not contain the centre.
    centre_um : ndarray, shape (3,)
    half_um : ndarray, shape (3,)
        Half-edges of the box (z, y, x), µm.
    voxel_size : sequence of 3 floats, optional
        (dz, dy, dx) µm of the mask's voxels.

    Returns
    -------
    ndarray of bool, shape ``points_um.shape[:-1]``
    """
    pts = np.asarray(points_um, dtype=np.float64)
    if body is not None and body.mask is not None and voxel_size is not None:
        from scipy.ndimage import maximum_filter

        vs = np.asarray(voxel_size, dtype=np.float64)
        reach = np.ceil(half_um / vs).astype(int)
        grown = maximum_filter(body.mask.astype(np.uint8), size=tuple(2 * reach + 1),
                               mode="constant", cval=0).astype(bool)
        idx = np.rint(pts / vs).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(grown.shape)), axis=-1)
        hit = np.zeros(pts.shape[:-1], dtype=bool)
        ii = np.clip(idx, 0, np.asarray(grown.shape) - 1)
        hit[inside] = grown[ii[inside, 0], ii[inside, 1], ii[inside, 2]]
        return ~hit
    radius = body.radius_um if body is not None and body.radius_um else 0.0
    gap = np.maximum(np.abs(pts - centre_um) - half_um, 0.0)
    dist = np.sqrt(np.sum(gap * gap, axis=-1))
    return dist > radius if radius == 0.0 else dist >= radius


def body_radius_um(body: CellBody, voxel_size=None) -> float | None:
    """A body's radius, µm: its own, else its mask's equivalent sphere, else None.

    The equivalent radius is that of the sphere of the mask's volume,
    ``(3 V / 4π)^(1/3)`` with V the mask's voxel count times the voxel volume; it needs
    `voxel_size` (dz, dy, dx) µm.
    """
    if body.radius_um is not None and np.isfinite(body.radius_um) and body.radius_um > 0:
        return float(body.radius_um)
    if body.mask is not None and voxel_size is not None and body.mask.any():
        volume = float(np.count_nonzero(body.mask)) * float(np.prod(voxel_size))
        return float((3.0 * volume / (4.0 * np.pi)) ** (1.0 / 3.0))
    return None


def _where(body: CellBody) -> str:
    return "({:.1f}, {:.1f}, {:.1f}) µm".format(*np.asarray(body.centre_um, dtype=float))


def near_other_cells(centre_um, directions, starts_um, ends_um, avoid: Sequence[CellBody],
                     window_um: float, voxel_size=None) -> tuple[np.ndarray, list[str]]:
    """Which paths pass near another cell.

    A path along unit d from centre c, sampled from radius s to e, passes near a body of
    centre b and radius R when the segment's closest approach to b,
    ``|c + t d - b|`` with ``t = clip((b - c) · d, s, e)``, is below ``2 R + window_um``:
    there the other cell's own near field (its displacement falls as a power of the
    distance from it, and is steepest within a diameter) and the windows that overlap it
    enter this cell's u(r).

    Parameters
    ----------
    centre_um : (3,) floats
        Path origin (z, y, x), µm.
    directions : ndarray, shape (k, 3)
        Unit vectors (z, y, x).
    starts_um, ends_um : ndarray, shape (k,)
        First and last sampled radius of each path, µm.
    avoid : sequence of CellBody
        The other cells. A body without a radius takes its mask's equivalent radius
        (`body_radius_um`); one with neither is skipped, with a note.
    window_um : float
        Extent of the correlation window, µm (its largest edge; 0 when unknown).
    voxel_size : sequence of 3 floats, optional
        (dz, dy, dx) µm, for a mask's equivalent radius.

    Returns
    -------
    near : ndarray of bool, shape (k, len(avoid))
    notes : list of str
        The bodies skipped.
    """
    c = np.asarray(centre_um, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    s = np.asarray(starts_um, dtype=np.float64).reshape(-1)
    e = np.asarray(ends_um, dtype=np.float64).reshape(-1)
    near = np.zeros((len(d), len(avoid)), dtype=bool)
    notes = []
    for j, other in enumerate(avoid):
        radius = body_radius_um(other, voxel_size)
        if radius is None:
            notes.append(f"the cell at {_where(other)} has no radius or mask: the paths do "
                         f"not avoid it")
            continue
        b = np.asarray(other.centre_um, dtype=np.float64) - c
        t = np.clip(d @ b, np.minimum(s, e), e)
        closest = np.linalg.norm(t[:, None] * d - b[None, :], axis=1)
        near[:, j] = closest < 2.0 * radius + window_um
    return near, notes


def _window_margin_um(field: DisplacementField) -> float:
    """The largest edge of the field's correlation window, µm (0 without a record)."""
    window = window_extent_um(field)
    return 0.0 if window is None else float(np.max(window))


def first_clear_radius(centre_um, directions, body: CellBody | None, half_um,
                       voxel_size=None, *, reach_um: float, resolution_um: float) -> np.ndarray:
    """Per direction, the radius beyond which samples stay clear of the cell (`clear_of_cell`).

    Parameters
    ----------
    centre_um : (3,) floats
    directions : ndarray, shape (k, 3)
        Unit vectors (z, y, x).
    body, half_um, voxel_size
        As in `clear_of_cell`.
    reach_um : float
        How far to look, µm.
    resolution_um : float
        Radial resolution of the search, µm.

    Returns
    -------
    ndarray, shape (k,)
        µm, a multiple of `resolution_um`; inf where the direction is not clear within
        `reach_um`.
    """
    c = np.asarray(centre_um, dtype=np.float64)
    r = np.arange(0.0, reach_um + resolution_um, resolution_um)
    pts = c[None, None, :] + r[None, :, None] * np.asarray(directions)[:, None, :]
    blocked = ~clear_of_cell(pts, body, c, half_um, voxel_size)
    last = np.where(blocked.any(axis=1),
                    blocked.shape[1] - 1 - np.argmax(blocked[:, ::-1], axis=1), -1)
    out = np.where(last + 1 < len(r), r[np.minimum(last + 1, len(r) - 1)], np.inf)
    return np.where(last < 0, 0.0, out)


def room_for_paths(body: CellBody, settings: ResolvedSettings, *, volume_shape,
                   n_candidates: int = 256) -> int:
    """How many directions have room for a path on the grid resolved settings would leave.

    A path without a given length must reach at least twice the radius at which its samples
    clear the cell (`choose_directions`); this counts the `n_candidates` Fibonacci directions
    that do, on the grid `dvcpipe.dvc.correlate` would lay out, before any correlation. It
    lets the automatic window be chosen small enough for the paths (the window decides both
    where the paths start, half a window and a spacing from the cell, and how far the grid
    reaches): `dvcpipe.dvc.Settings.resolve` takes it as its ``room`` test.

    Parameters
    ----------
    body : CellBody
        The cell (its mask, else its radius, else its centre alone).
    settings : dvcpipe.dvc.ResolvedSettings
        The window and spacing (voxels) and the voxel size (µm) of the correlation;
        its ``clearance_box_um`` is the box a sample depends on.
    volume_shape : (nz, ny, nx)
        Voxels of the volume.
    n_candidates : int
        Candidate directions, as in `choose_directions`.

    Returns
    -------
    int
        0 when the centre lies outside the grid.
    """
    vs = np.asarray(settings.voxel_size, dtype=np.float64)
    grid = make_grid(tuple(volume_shape), settings.window, settings.spacing)
    origin = np.array([c[0] for c in grid.centres]) * vs
    last = np.array([c[-1] for c in grid.centres]) * vs
    centre = np.asarray(body.centre_um, dtype=np.float64)
    if np.any(centre < origin - 1e-9) or np.any(centre > last + 1e-9):
        return 0
    half = np.asarray(settings.clearance_box_um, dtype=np.float64)
    cand = fibonacci_directions(n_candidates)
    exits = np.array([_exit_radius(centre, d, origin, last) for d in cand])
    local, shifted = _cropped(body, centre, half, vs)
    starts = first_clear_radius(shifted, cand, local, half, vs, reach_um=float(exits.max()),
                                resolution_um=min(settings.spacing_um) / 4.0)
    return int(np.sum(exits >= 2.0 * starts))


def _cropped(body: CellBody | None, centre: np.ndarray, half: np.ndarray,
             voxel_size) -> tuple[CellBody | None, np.ndarray]:
    """The body with its mask cropped to the cell plus the box's reach, and the centre in it.

    Only the mask near the cell matters: the box filter in `clear_of_cell` then costs the
    cell's size, not the volume's.
    """
    if body is None or body.mask is None or voxel_size is None or not body.mask.any():
        return body, centre
    vs = np.asarray(voxel_size, dtype=np.float64)
    reach = np.ceil(half / vs).astype(int) + 1
    hits = np.nonzero(body.mask)
    lo = np.maximum(np.array([h.min() for h in hits]) - reach, 0)
    # An even offset: positions on a half voxel then round (half to even) to the same
    # voxel as in the whole mask.
    lo -= lo % 2
    hi = np.minimum(np.array([h.max() for h in hits]) + reach + 1, body.mask.shape)
    shifted = centre - lo * vs
    return (replace(body, centre_um=shifted,
                    mask=body.mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]), shifted)


def _starts(field, centre, dirs, body, spec: PathSpec, reach: float,
            step: float) -> np.ndarray:
    """Where paths along `dirs` start: given, clear of the cell, or the body's radius.

    The body's mask is placed with the field's voxel size (without one, as for a body
    without a mask).
    """
    half = clearance_box_um(field)
    if spec.start_um is not None:
        return np.full(len(dirs), float(spec.start_um))
    if half is not None:
        local, shifted = _cropped(body, centre, half, field.voxel_size)
        return first_clear_radius(shifted, dirs, local, half, field.voxel_size,
                                  reach_um=reach, resolution_um=step / 4.0)
    return np.full(len(dirs), body.radius_um if body is not None and body.radius_um
                   else step)


def _clear_along(field: DisplacementField, centre: np.ndarray, dirs: np.ndarray,
                 r: np.ndarray, body: CellBody | None) -> np.ndarray | None:
    """Whether each sample of the paths along `dirs` at radii `r` is clear of the cell.

    Bool, shape (n_paths, n_r) (`clear_of_cell` with `clearance_box_um` and the field's
    voxel size); None for a field without a window record.
    """
    half = clearance_box_um(field)
    if half is None:
        return None
    local, shifted = _cropped(body, centre, half, field.voxel_size)
    pts = shifted[None, None, :] + r[None, :, None] * dirs[:, None, :]
    return clear_of_cell(pts, local, shifted, half, field.voxel_size)


def _start_notes(field, centre, dirs, body, spec: PathSpec, starts, lengths,
                 step: float, *, unknown: bool = False) -> list[str]:
    """Why the paths' first samples may not be the local displacement, if they may not.

    With `unknown`, only the note for an automatic start on fields without a window
    record, else only the others.
    """
    half = clearance_box_um(field)
    if unknown or half is None:
        if unknown and half is None and spec.start_um is None:
            at = (f"the cell's radius ({body.radius_um:.1f} µm)"
                  if body is not None and body.radius_um else f"one step ({step:.2f} µm)")
            return [f"the fields record no correlation window, so the paths start at {at}, "
                    f"where the windows may still overlap the cell and read it low; give "
                    f"--path-start"]
        return []
    if spec.start_um is None:
        return []
    # A start the user fixed is kept; say where the windows first clear the cell.
    local, shifted = _cropped(body, centre, half, field.voxel_size)
    clear = first_clear_radius(shifted, dirs, local, half, field.voxel_size,
                               reach_um=float(lengths.max()), resolution_um=step / 4.0)
    inside = np.flatnonzero(starts < clear - 1e-9)
    if not len(inside):
        return []
    need = clear[inside]
    need = need[np.isfinite(need)]
    where = ("nowhere on them" if not len(need) else f"from {need.min():.1f} µm"
             if np.ptp(need) < 0.05 else f"from {need.min():.1f} to {need.max():.1f} µm")
    return [f"path start {float(spec.start_um):g} µm lies where the correlation windows "
            f"overlap the cell on {len(inside)} of {len(dirs)} paths (they clear it {where}): "
            f"the first samples read the cell's inside and its steep near field, not the "
            f"local displacement"]
