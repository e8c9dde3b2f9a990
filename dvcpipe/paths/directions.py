"""Path directions through well-correlated matrix, spread apart and clear of other cells.

Public surface
--------------
choose_directions(fields, centre_um, spec, *, body, n_candidates, min_angle_deg, avoid)
-> ndarray (n_paths, 3)
    Fibonacci-sphere candidates (`fibonacci_directions`) scored by the validity and quality
    of the matrix they cross and by the resolution along them, taken greedily at least
    `min_angle_deg` apart, none passing near a cell of `avoid`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.errors import InputError
from dvcpipe.paths.centre import CellBody
from dvcpipe.paths.clearance import _starts, _where, _window_margin_um, near_other_cells
from dvcpipe.paths.geometry import (
    _as_fields,
    _exit_radius,
    _grid_geometry,
    _radii,
    _voxel_size,
    fibonacci_directions,
)
from dvcpipe.paths.spec import PathSpec

__all__ = ["choose_directions"]


def _path_scores(fields, centre, dirs, r, lengths, body: CellBody | None,
                 voxel_size) -> np.ndarray:
    """Mean over samples and fields of validity x quality at the nearest grid point."""
    origin, spacing, _ = _grid_geometry(fields[0])
    pts = centre[None, None, :] + r[None, :, None] * dirs[:, None, :]
    on_path = r[None, :] <= lengths[:, None] + 1e-9
    n = np.asarray(fields[0].shape)
    idx = np.clip(np.rint((pts - origin) / spacing).astype(np.int64), 0, n - 1)
    good = np.zeros(pts.shape[:2])
    for f in fields:
        q = np.where(f.valid & np.isfinite(f.quality), np.clip(f.quality, 0.0, 1.0), 0.0)
        good += q[idx[..., 0], idx[..., 1], idx[..., 2]]
    good /= len(fields)
    if body is not None and body.mask is not None and voxel_size is not None:
        vs = np.asarray(voxel_size, dtype=np.float64)
        m = body.mask
        vidx = np.clip(np.rint(pts / vs).astype(np.int64), 0, np.asarray(m.shape) - 1)
        good[m[vidx[..., 0], vidx[..., 1], vidx[..., 2]]] = 0.0
    good[~on_path] = 0.0
    # Normalised by the requested number of samples: a truncated path scores lower.
    return good.sum(axis=1) / len(r)


def choose_directions(
    fields,
    centre_um,
    spec: PathSpec | None = None,
    *,
    body: CellBody | None = None,
    n_candidates: int = 256,
    min_angle_deg: float = 60.0,
    avoid: Sequence[CellBody] = (),
) -> np.ndarray:
    """Pick ``spec.n_paths`` path directions through well-correlated matrix, spread apart.

    Each of `n_candidates` Fibonacci-sphere directions is scored by the mean, over its
    samples and over `fields`, of ``valid * quality`` at the nearest grid point (0 inside
    the cell body when `body` has a mask). With the fields' voxel size (``voxel_size``)
    the score is also multiplied by ``min(voxel_size) / |voxel_size * d|``, the resolution
    along the direction relative to the finest, so paths along a coarse (z) axis are taken
    only where the in-plane matrix is poor. Directions are then taken greedily by score,
    skipping any closer than `min_angle_deg` to one already taken; if fewer than `n_paths`
    remain the angle is relaxed by steps of 0.8.

    Parameters
    ----------
    fields : DisplacementField or sequence of them
        Same grid and voxel size for all (e.g. the time points to be averaged). Their
        ``voxel_size`` (dz, dy, dx) µm weights directions by resolution and places the
        body's mask; fields without one (built by hand) get neither.
    centre_um : sequence of 3 floats
        Path origin (z, y, x), µm.
    spec : PathSpec, optional
        Number, start, length and step of the paths (its directions are ignored). Without
        a length, a longer path through valid matrix scores higher.
    body : CellBody, optional
        Its mask (if any, with the fields' voxel size) marks samples that lie in the cell.
    n_candidates : int
        Number of candidate directions.
    min_angle_deg : float
        Smallest angle between chosen directions before relaxing.
    avoid : sequence of CellBody
        Other cells: a candidate whose path passes within two of a body's radii plus the
        window's extent of its centre is never taken (`near_other_cells`). When fewer than
        `n_paths` candidates remain, fewer directions are returned, with a warning.

    Returns
    -------
    ndarray, shape (n_paths, 3), or fewer rows (see `avoid`)
        Unit vectors (z, y, x), best score first.

    Raises
    ------
    InputError
        Fewer than `n_paths` candidates fit a path of ``spec.length_um`` inside the grid
        (without ``spec.truncate``), too few meet any valid matrix, or every one that does
        passes near a cell of `avoid` (the message names those cells), or the fields
        carry different voxel sizes.
    """
    dirs, notes = _choose(fields, centre_um, spec, body=body, n_candidates=n_candidates,
                          min_angle_deg=min_angle_deg, avoid=avoid)
    for note in notes:
        warnings.warn(note, UserWarning, stacklevel=2)
    return dirs


def _choose(fields, centre_um, spec: PathSpec | None, *, body: CellBody | None,
            n_candidates: int, min_angle_deg: float,
            avoid: Sequence[CellBody]) -> tuple[np.ndarray, list[str]]:
    """`choose_directions`, with its notes returned instead of warned."""
    spec = PathSpec() if spec is None else spec
    fields = _as_fields(fields)
    voxel_size = _voxel_size(fields)
    centre = np.asarray(centre_um, dtype=np.float64)
    origin, spacing, last = _grid_geometry(fields[0])
    step = float(spacing.min()) if spec.step_um is None else float(spec.step_um)
    cand = fibonacci_directions(n_candidates)
    exits = np.array([_exit_radius(centre, d, origin, last) for d in cand])
    starts = _starts(fields[0], centre, cand, body, spec, float(exits.max()), step)
    r0 = float(np.min(starts))
    if spec.length_um is None:
        lengths = exits
        reach = float(exits.max())
        # Without a length a path must at least double its distance from the centre.
        fits = exits >= 2.0 * starts
    else:
        lengths = np.minimum(exits, spec.length_um)
        reach = float(spec.length_um)
        fits = (exits >= reach - 1e-9) & np.isfinite(starts)
    if spec.length_um is not None and not spec.truncate and fits.sum() < spec.n_paths:
        raise InputError(
            f"only {int(fits.sum())} of {n_candidates} directions fit a "
            f"{spec.length_um:g} µm path inside the displacement grid (the longest fits "
            f"{exits.max():.1f} µm); shorten --path-length, or leave it out to run each path "
            f"to the grid's edge"
        )
    if not np.isfinite(r0):
        raise InputError("no direction from the centre clears the cell by half a correlation "
                         "window inside the displacement grid: use a smaller window "
                         "(--window-um) or a larger volume")
    if spec.length_um is None and not spec.truncate and fits.sum() < spec.n_paths:
        raise InputError(
            f"only {int(fits.sum())} of {n_candidates} directions reach twice their first "
            f"radius clear of the cell (from {r0:.1f} µm) inside the displacement grid (the "
            f"longest reaches {exits.max():.1f} µm): the correlation window is too large for "
            f"this volume; use a smaller --window-um, fewer --paths, or give --path-start")
    r = _radii(min(r0, reach), reach, step)
    score = _path_scores(fields, centre, cand, r, lengths, body, voxel_size)
    if voxel_size is not None:
        # A path along a coarse axis samples a field measured at that axis's resolution
        # (confocal z is typically 2-5x coarser): weight by the finest voxel edge over the
        # voxel extent along the direction, so in-plane paths win unless their matrix is poor.
        vs = np.asarray(voxel_size, dtype=np.float64)
        score = score * vs.min() / np.sqrt(((cand * vs) ** 2).sum(axis=1))
    if not spec.truncate:
        score = np.where(fits, score, -1.0)
    order = np.argsort(-score, kind="stable")
    order = order[score[order] > 0]
    if len(order) < spec.n_paths:
        raise InputError(f"only {len(order)} directions from the centre cross valid matrix; "
                         f"{spec.n_paths} paths requested (--paths)")
    notes: list[str] = []
    wanted = spec.n_paths
    if len(avoid):
        near, notes = near_other_cells(centre, cand, np.where(np.isfinite(starts), starts,
                                                              lengths), lengths, avoid,
                                       _window_margin_um(fields[0]), voxel_size)
        blocking = near[order].any(axis=0)
        order = order[~near[order].any(axis=1)]
        names = ", ".join(_where(b) for b, hit in zip(avoid, blocking, strict=True) if hit)
        if not len(order):
            raise InputError(
                f"every direction from the centre through valid matrix passes within two "
                f"radii plus a correlation window of another cell (at {names}): no path "
                f"is clear of its field; give --direction, or leave the cell out")
        if len(order) < wanted:
            notes.append(f"{len(order)} paths instead of {wanted}: the other directions "
                         f"through valid matrix pass within two radii plus a correlation "
                         f"window of another cell (at {names})")
            wanted = len(order)
    angle = np.deg2rad(min_angle_deg)
    while True:
        chosen: list[int] = []
        for i in order:
            if all(cand[i] @ cand[j] <= np.cos(angle) for j in chosen):
                chosen.append(int(i))
                if len(chosen) == wanted:
                    return cand[chosen], notes
        angle *= 0.8


def _path_directions(fields: list[DisplacementField], centre: np.ndarray, spec: PathSpec, *,
                     body: CellBody | None,
                     avoid: Sequence[CellBody]) -> tuple[np.ndarray, list[str]]:
    """The paths' unit directions: ``spec.directions`` normalised, else chosen (`_choose`)."""
    if spec.directions is None:
        return _choose(fields, centre, spec, body=body, n_candidates=256, min_angle_deg=60.0,
                       avoid=avoid)
    dirs = np.asarray(spec.directions, dtype=np.float64)
    return dirs / np.linalg.norm(dirs, axis=1)[:, None], []


def _given_notes(field: DisplacementField, centre: np.ndarray, dirs: np.ndarray,
                 starts: np.ndarray, lengths: np.ndarray,
                 avoid: Sequence[CellBody]) -> list[str]:
    """Given directions that pass near a cell of `avoid` (they are kept), and bodies skipped."""
    near, notes = near_other_cells(centre, dirs, starts, lengths, avoid,
                                   _window_margin_um(field), field.voxel_size)
    for i in np.flatnonzero(near.any(axis=1)):
        cells = ", ".join(_where(b) for b, hit in zip(avoid, near[i], strict=True) if hit)
        notes.append("given path {} (direction z, y, x = {:.2f}, {:.2f}, {:.2f}) passes "
                     "within two radii plus a correlation window of another cell (at "
                     "{}): its u(r) carries that cell's field".format(i + 1, *dirs[i], cells))
    return notes
