"""Radial paths from a cell centre, |u| sampled along them, averaged into u(r).

Public surface
--------------
RadialPaths
    Centre, unit directions, radii, per-path lengths and whether each sample is clear of
    the cell; ``.points()`` gives positions.
make_paths(fields, centre, spec, *, avoid)
    Validated paths from a `PathSpec`: given or automatic directions, start, length, step.
sample_paths(field, paths, *, radial, component)
    |u · d| (or |u|) along each path, shape (n_paths, n_r).
path_scales(samples), balanced(samples) -> ndarray
    Each path's amplitude factor; the samples rescaled at radii only some paths reach, so
    that every radius of the average keeps the amplitude of the whole set of paths.
RadialProfile, radial_profile(fields, centre, spec, *, cell, paths, avoid)
    The averaged u(r) table (``cell, r_um, u_um, u_sd, n_samples[, model_valid]``) of one
    cell, with its per-path samples.

Conventions: positions and directions are (z, y, x), in µm, measured from the centre of voxel
(0, 0, 0) like `DisplacementField.grid`. A path given a length that would leave the
displacement grid is an error unless ``truncate``, which ends it at the grid's edge (its
samples beyond are NaN and the table's ``n_samples`` drops there); without a length every path
runs to the grid's edge. By default a path starts where its samples' correlation windows clear
the cell (`dvcpipe.paths.clearance`).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.dvc.interp import interpolate_field
from dvcpipe.errors import InputError
from dvcpipe.paths.centre import CellBody
from dvcpipe.paths.clearance import _clear_along, _start_notes, _starts
from dvcpipe.paths.directions import _given_notes, _path_directions
from dvcpipe.paths.geometry import _as_fields, _exit_radius, _grid_geometry, _radii, _voxel_size
from dvcpipe.paths.spec import PathSpec

__all__ = [
    "TABLE_COLUMNS",
    "RadialPaths",
    "RadialProfile",
    "balanced",
    "make_paths",
    "path_scales",
    "radial_profile",
    "sample_paths",
]

TABLE_COLUMNS = ("cell", "r_um", "u_um", "u_sd", "n_samples")


@dataclass(frozen=True)
class RadialPaths:
    """Straight paths from a centre.

    Attributes
    ----------
    centre_um : ndarray, shape (3,)
        Start point (z, y, x), µm.
    directions : ndarray, shape (n_paths, 3)
        Unit vectors (z, y, x).
    r_um : ndarray, shape (n_r,)
        Sampled distances from the centre, µm, shared by all paths.
    lengths_um : ndarray, shape (n_paths,)
        Where each path ends (the requested length, or less where truncated at the grid).
    clear : ndarray of bool, shape (n_paths, n_r), or None
        Whether each sample's correlation windows miss the cell (`clear_of_cell`); None when
        the fields record no window.
    starts_um : ndarray, shape (n_paths,), or None
        Where each path starts (its first radius clear of the cell, when the start is
        automatic); None: at ``r_um[0]``.
    notes : tuple of str
        What a reader of the profile must know about how the paths were placed: fewer paths
        than asked for (the others would pass near another cell), given directions that
        pass near one, starts where the windows overlap the cell (each also a warning).
    """

    centre_um: np.ndarray
    directions: np.ndarray
    r_um: np.ndarray
    lengths_um: np.ndarray
    clear: np.ndarray | None = None
    starts_um: np.ndarray | None = None
    notes: tuple[str, ...] = ()

    def points(self) -> np.ndarray:
        """Sample positions (z, y, x) µm, shape (n_paths, n_r, 3)."""
        return (self.centre_um[None, None, :]
                + self.r_um[None, :, None] * self.directions[:, None, :])

    def active(self) -> np.ndarray:
        """Bool (n_paths, n_r): the sample lies on its (possibly truncated) path."""
        on = self.r_um[None, :] <= self.lengths_um[:, None] + 1e-9
        if self.starts_um is not None:
            on &= self.r_um[None, :] >= self.starts_um[:, None] - 1e-9
        return on


@dataclass(frozen=True)
class RadialProfile:
    """u(r) of one cell, averaged over paths and time points.

    Attributes
    ----------
    table : pandas.DataFrame
        Columns ``cell, r_um, u_um, u_sd, n_samples``: |u · d| (µm: the displacement
        along the path d, `sample_paths`) at distance r (µm), rescaled where only some
        paths reach r (`balanced`), averaged over the time points of each path with a
        sample there and then over those paths (each path weighs the same, also where it
        misses some time points: ``u_um`` is the mean of `units`); the standard deviation
        of all those samples (ddof=1; NaN for a single sample), and their number; with a
        window record also ``model_valid`` (every sampled path is clear of the cell
        there). Radii without any sample are left out.
    paths : RadialPaths
    samples : ndarray, shape (n_times, n_paths, n_r)
        The individual |u · d| samples as measured, µm (NaN where none).
    times : tuple of int
        The time points averaged (stack numbering, 1 = first after the reference).
    radial : ndarray, shape (n_times, n_paths, n_r), optional
        The radial fraction of each sample (`sample_paths`).
    """

    table: pd.DataFrame
    paths: RadialPaths
    samples: np.ndarray
    times: tuple[int, ...]
    radial: np.ndarray | None = None

    @property
    def notes(self) -> tuple[str, ...]:
        """How the paths were placed, where it matters (`RadialPaths.notes`)."""
        return self.paths.notes

    def scaled(self, gain: np.ndarray) -> RadialProfile:
        """The profile with each path's samples times `gain`, shape (n_paths, n_r)."""
        gain = np.asarray(gain, dtype=np.float64)
        if gain.shape != self.samples.shape[1:]:
            raise ValueError(f"gain has shape {gain.shape}, the paths "
                             f"{self.samples.shape[1:]}")
        samples = self.samples * gain[None]
        cell = self.table["cell"].iloc[0] if len(self.table) else None
        return replace(self, samples=samples,
                       table=_table(samples, self.paths, cell, self.radial))

    def units(self) -> pd.DataFrame:
        """u(r) of each path, averaged over the time points: the resampling units.

        Each radius is rescaled for the paths that reach it (`balanced`), as in `table`,
        whose ``u_um`` is their mean over the paths at each r.

        All time points of a cumulative series share the reference scan's noise, so the
        samples of one path at different times are not independent; paths are.

        Returns
        -------
        pandas.DataFrame
            Columns ``cell, unit, r_um, u_um`` (``unit`` = path index), radii of the table
            only, NaN-free.
        """
        cell = self.table["cell"].iloc[0] if len(self.table) else None
        per_path = _path_means(balanced(self.samples))
        keep = np.isin(np.round(self.paths.r_um, 9), np.round(self.table["r_um"], 9))
        p_idx, r_idx = np.nonzero(np.isfinite(per_path) & keep[None, :])
        return pd.DataFrame({
            "cell": [cell] * len(p_idx),
            "unit": p_idx.astype(np.int64),
            "r_um": self.paths.r_um[r_idx],
            "u_um": per_path[p_idx, r_idx],
        })


def _path_means(samples: np.ndarray) -> np.ndarray:
    """Each path's mean over time points, shape (n_paths, n_r); NaN where it has none.

    Both the table's ``u_um`` (their mean over paths) and the resampling units come from
    this one array, so that the table is the NaN-mean of its units by construction.
    """
    ok = np.isfinite(samples)
    count = ok.sum(axis=0)
    total = np.where(ok, samples, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _centre_of(centre) -> tuple[np.ndarray, CellBody | None]:
    if isinstance(centre, CellBody):
        return np.asarray(centre.centre_um, dtype=np.float64), centre
    c = np.asarray(centre, dtype=np.float64)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise InputError(f"cell centre must be three numbers (z, y, x) µm, got {centre!r}")
    return c, None


def _check_inside(centre: np.ndarray, origin: np.ndarray, last: np.ndarray) -> None:
    """Raise `InputError` if the centre lies outside the grid [origin, last] (µm)."""
    if np.any(centre < origin - 1e-9) or np.any(centre > last + 1e-9):
        raise InputError(
            "cell centre (z, y, x) = ({:.2f}, {:.2f}, {:.2f}) µm is outside the displacement "
            "grid, which spans {:.2f}..{:.2f}, {:.2f}..{:.2f}, {:.2f}..{:.2f} µm".format(
                *centre, *np.column_stack([origin, last]).ravel())
        )


def _lengths(centre: np.ndarray, dirs: np.ndarray, origin: np.ndarray, last: np.ndarray,
             spec: PathSpec) -> np.ndarray:
    """Where each path ends, µm: ``spec.length_um``, or the grid's edge if that comes first.

    A path that leaves the grid before its given length is an `InputError` unless
    ``spec.truncate``.
    """
    exits = np.array([_exit_radius(centre, d, origin, last) for d in dirs])
    if spec.length_um is None:
        return exits
    short = np.flatnonzero(exits < spec.length_um - 1e-9)
    if len(short) and not spec.truncate:
        i = int(short[0])
        raise InputError(
            "path {} (direction z, y, x = {:.2f}, {:.2f}, {:.2f}) leaves the displacement "
            "grid at r = {:.1f} µm, before its length {:g} µm; shorten --path-length, "
            "leave it out (paths then end at the grid's edge), or allow truncation".format(
                i + 1, *dirs[i], exits[i], spec.length_um)
        )
    return np.minimum(exits, spec.length_um)


def _check_cleared(dirs: np.ndarray, starts: np.ndarray, lengths: np.ndarray) -> None:
    """Raise `InputError` for the first path that ends before it starts (clears the cell)."""
    blocked = np.flatnonzero(~(starts <= lengths))
    if len(blocked):
        i = int(blocked[0])
        raise InputError(
            "path {} (direction z, y, x = {:.2f}, {:.2f}, {:.2f}) ends at r = {:.1f} µm, before "
            "it clears the cell by half a correlation window (at r = {:.1f} µm): choose "
            "another direction, a smaller window (--window-um) or give --path-start".format(
                i + 1, *dirs[i], lengths[i], starts[i]))


def make_paths(
    fields,
    centre,
    spec: PathSpec | None = None,
    *,
    avoid: Sequence[CellBody] = (),
) -> RadialPaths:
    """Radial paths from a cell centre, checked against the displacement grid.

    Parameters
    ----------
    fields : DisplacementField or sequence of them
        The grid (and, for automatic directions, the validity and quality) of these, and
        their ``voxel_size`` (dz, dy, dx) µm, which places a body's mask and, for
        automatic directions, weighs them by resolution; fields without one (built by
        hand) get neither.
    centre : CellBody or sequence of 3 floats
        Path origin (z, y, x), µm.
    spec : PathSpec, optional
        Directions (given, or ``spec.n_paths`` chosen by `choose_directions`), start,
        length, step, truncation. Without ``spec.start_um`` each path starts at its first
        radius clear of the cell (`first_clear_radius` with `clearance_box_um`), on radii
        shared by all paths; for fields without a window record at the body's radius (one
        step for a bare centre). Without ``spec.length_um`` each path runs to the grid's
        edge.
    avoid : sequence of CellBody
        Other cells. Automatic directions whose paths pass within two of a body's radii
        plus the correlation window's extent (its largest edge, µm) of its centre are not
        taken (`near_other_cells`), even if fewer paths remain; given directions are kept,
        with a warning naming those that pass near one.

    Returns
    -------
    RadialPaths
        With ``clear`` set when the fields record their window, and ``notes`` (each also
        warned, `UserWarning`): fewer paths than ``spec.n_paths``, given directions near
        another cell, a given start where the windows overlap the cell, or an automatic
        start that cannot know the window.

    Raises
    ------
    InputError
        Centre outside the grid, a path leaving the grid before its given length without
        ``spec.truncate``, a path that ends before it clears the cell, no automatic
        direction clear of the cells of `avoid`, or fields of different voxel sizes.
    """
    spec = PathSpec() if spec is None else spec
    fields = _as_fields(fields)
    # Every helper below reads the first field's voxel size: the others must share it.
    _voxel_size(fields)
    c, body = _centre_of(centre)
    origin, spacing, last = _grid_geometry(fields[0])
    _check_inside(c, origin, last)
    step = float(spacing.min()) if spec.step_um is None else float(spec.step_um)
    dirs, notes = _path_directions(fields, c, spec, body=body, avoid=avoid)
    lengths = _lengths(c, dirs, origin, last, spec)
    starts = _starts(fields[0], c, dirs, body, spec, float(lengths.max()), step)
    _check_cleared(dirs, starts, lengths)
    r = _radii(float(starts.min()), float(lengths.max()), step)
    clear = _clear_along(fields[0], c, dirs, r, body)
    if spec.directions is not None and len(avoid):
        notes += _given_notes(fields[0], c, dirs, starts, lengths, avoid)
    notes += _start_notes(fields[0], c, dirs, body, spec, starts, lengths, step)
    for note in notes:
        warnings.warn(note, UserWarning, stacklevel=2)
    # Fields built without a correlation record (tests, models) start at the body: noted
    # with the paths, not warned, as such fields carry no window to clear.
    notes += _start_notes(fields[0], c, dirs, body, spec, starts, lengths, step, unknown=True)
    auto = spec.start_um is None and clear is not None
    return RadialPaths(centre_um=c, directions=dirs, r_um=r, lengths_um=lengths, clear=clear,
                       starts_um=starts if auto else None, notes=tuple(notes))


def sample_paths(field: DisplacementField, paths: RadialPaths, *, radial: bool = False,
                 component: str = "along") -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """The displacement along each path, by trilinear interpolation over valid grid points only.

    Parameters
    ----------
    field : DisplacementField
    paths : RadialPaths
    radial : bool
        Also return the radial fraction |u · d| / |u| of each sample (d the path's
        direction): 1 for a field pointing at the centre, 0.5 on average for a random one.
    component : {"along", "magnitude"}
        ``"along"``: |u · d|, the displacement along the path (for a field pointing at the
        centre, its magnitude). Noise across the path does not lift it, where it lifts |u|
        by about σ²/|u| and flattens the far end of a steep profile. ``"magnitude"``: |u|.

    Returns
    -------
    ndarray, float64, shape (n_paths, n_r)
        µm; NaN beyond a truncated path's end or where no valid grid point is near. With
        `radial`, a pair (value, radial fraction) of that shape.
    """
    if component not in ("along", "magnitude"):
        raise ValueError(f"component must be 'along' or 'magnitude', got {component!r}")
    origin, spacing, _ = _grid_geometry(field)
    pts = paths.points()
    vec = interpolate_field(field.u, field.valid, origin, spacing,
                            pts.reshape(-1, 3)).reshape(*pts.shape[:2], 3)
    mag = np.sqrt(np.sum(vec * vec, axis=-1))
    along = np.abs(np.sum(vec * paths.directions[:, None, :], axis=-1))
    value = along if component == "along" else mag
    value[~paths.active()] = np.nan
    if not radial:
        return value
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(mag > 0, along / mag, np.nan)
    return value, frac


#: Below this mean radial fraction at a radius the field there does not point at the centre
#: (a random field gives 0.5): not the decay of this cell's displacements.
MIN_RADIAL_FRACTION = 0.7


def path_scales(samples: np.ndarray, *, tol: float = 1e-10,
                max_iterations: int = 200) -> np.ndarray:
    """Each path's amplitude factor: ``u_p(r) ≈ c_p ū(r)``, the mean of ``c_p`` being 1.

    Paths of one cell reach different radii (they end at the grid's edge and start where
    their windows clear the cell), and each carries its own amplitude: the field's own
    anisotropy around a real cell, or a per-path error of the correlation. Averaged as
    they come, a profile then mixes different sets of paths at its near and far ends, and
    their amplitudes tilt u(r): n is biased even where every path has the right power
    (`balanced` removes that). The factors are the least-squares rank-one fit of the paths'
    time-averaged samples (weighted by their counts; alternating least squares to a change
    below `tol`).

    Parameters
    ----------
    samples : ndarray, shape (n_times, n_paths, n_r)
        |u · d| samples, µm; NaN where none.

    Returns
    -------
    ndarray, float64, shape (n_paths,)
        1 for a path without samples, and for every path when there are fewer than two
        sampled paths, the fit does not converge (with a `RuntimeWarning`) or a factor would
        not be positive.
    """
    s = np.asarray(samples, dtype=np.float64)
    ok = np.isfinite(s)
    w = ok.sum(axis=0).astype(np.float64)                       # (n_paths, n_r)
    u = np.where(w > 0, np.where(ok, s, 0.0).sum(axis=0) / np.maximum(w, 1.0), 0.0)
    sampled = w.sum(axis=1) > 0
    c = np.ones(s.shape[1])
    if sampled.sum() < 2:
        return c
    for _ in range(max_iterations):
        den = (w * c[:, None] ** 2).sum(axis=0)
        profile = np.where(den > 0, (w * c[:, None] * u).sum(axis=0) / np.maximum(den, 1e-300),
                           0.0)
        norm = (w * profile[None, :] ** 2).sum(axis=1)
        new = np.where(norm > 0, (w * u * profile[None, :]).sum(axis=1)
                       / np.maximum(norm, 1e-300), 1.0)
        new[~sampled] = 1.0
        new /= new[sampled].mean()
        if not np.all(new[sampled] > 0):
            return np.ones(s.shape[1])
        change = float(np.max(np.abs(new - c)))
        c = new
        if change < tol:
            return c
    warnings.warn("the paths' amplitude factors did not converge; the paths are averaged "
                  "as measured", RuntimeWarning, stacklevel=2)
    return np.ones(s.shape[1])


def balanced(samples: np.ndarray) -> np.ndarray:
    """The samples with each radius rescaled as if every path had a sample there.

    At radius r the samples come from a subset of the paths; their mean amplitude factor
    (`path_scales`; each path with a sample there counts once, as it does in the table's
    mean over paths) against that of all sampled paths is divided out of every sample
    there. Where every path has a sample, as along paths of equal reach, nothing changes
    (also where a path misses some time points); where some paths end, the radius keeps
    the amplitude of the whole set.

    Parameters
    ----------
    samples : ndarray, shape (n_times, n_paths, n_r)
        |u · d| samples, µm; NaN where none.

    Returns
    -------
    ndarray, float64, shape (n_times, n_paths, n_r)
    """
    s = np.asarray(samples, dtype=np.float64)
    c = path_scales(s)
    w = np.isfinite(s).sum(axis=0)                              # (n_paths, n_r)
    sampled = w.sum(axis=1) > 0
    if sampled.sum() < 2:
        return s.copy()
    # The factors' mean over the sampled paths is 1: the whole set's amplitude. Each path
    # present counts once, as in the table's u (a mean over the paths' time means).
    present = w > 0
    here = (present * c[:, None]).sum(axis=0) / np.maximum(present.sum(axis=0), 1)
    k = np.where(here > 0, 1.0 / np.where(here > 0, here, 1.0), 1.0)
    return s * k[None, None, :]


def _table(samples: np.ndarray, paths: RadialPaths, cell,
           radial: np.ndarray | None = None) -> pd.DataFrame:
    r = paths.r_um
    samples = balanced(samples)
    flat = samples.reshape(-1, samples.shape[-1])
    ok = np.isfinite(flat)
    n = ok.sum(axis=0)
    keep = n > 0
    # u is the mean over paths of each path's time mean, not over all samples: where a path
    # misses a time point (an invalid grid point then), the pooled mean would weigh the
    # paths unequally and differ from the mean of the resampling units (`units`), which
    # the fit's interval resamples (and checks against the table).
    per_path = _path_means(samples)
    have = np.isfinite(per_path)
    mean = np.zeros_like(r, dtype=np.float64)
    mean[keep] = (np.where(have, per_path, 0.0).sum(axis=0)[keep]
                  / have.sum(axis=0)[keep])
    # The SD is the samples' own, about their pooled mean.
    pooled = np.where(keep, np.where(ok, flat, 0.0).sum(axis=0) / np.maximum(n, 1), 0.0)
    sd = np.full_like(mean, np.nan)
    many = n > 1
    dev = np.where(ok, flat - pooled[None, :], 0.0)
    sd[many] = np.sqrt((dev * dev).sum(axis=0)[many] / (n[many] - 1))
    table = pd.DataFrame({
        "cell": [cell] * int(keep.sum()),
        "r_um": r[keep],
        "u_um": mean[keep],
        "u_sd": sd[keep],
        "n_samples": n[keep].astype(np.int64),
    })
    valid = np.ones(len(r), dtype=bool)
    if paths.clear is not None:
        # Valid where every path that has a sample there is clear of the cell ...
        sampled = np.isfinite(samples).any(axis=0)
        valid &= np.all(paths.clear | ~sampled, axis=0)
    if radial is not None:
        # ... and the field points at the centre.
        ok_r = np.isfinite(radial) & np.isfinite(samples)
        count = ok_r.reshape(-1, len(r)).sum(axis=0)
        total = np.where(ok_r, radial, 0.0).reshape(-1, len(r)).sum(axis=0)
        frac = np.where(count > 0, total / np.maximum(count, 1), np.nan)
        table["radial_fraction"] = frac[keep]
        valid &= ~(frac < MIN_RADIAL_FRACTION)
    if paths.clear is not None or radial is not None:
        table["model_valid"] = valid[keep]
    return table


def radial_profile(
    fields,
    centre,
    spec: PathSpec | None = None,
    *,
    cell=1,
    paths: RadialPaths | None = None,
    avoid: Sequence[CellBody] = (),
) -> RadialProfile:
    """u(r) of one cell: |u| along radial paths, averaged over paths and time points.

    Parameters
    ----------
    fields : DisplacementField or sequence of them
        One field per time point, all on the same grid and of the same voxel size (as in
        `make_paths`); field k is stack time point k + 1.
    centre : CellBody or sequence of 3 floats
        Cell centre (z, y, x), µm.
    spec : PathSpec, optional
        The paths and the time points averaged (``spec.times``, stack numbering).
        Automatic directions are chosen once, from the chosen time points together, and
        used for all of them.
    cell : int or str
        Label written in the table's ``cell`` column.
    paths : RadialPaths, optional
        Use these paths instead of building them (`avoid` is then not used).
    avoid : sequence of CellBody
        Other cells the paths keep clear of, as in `make_paths`.

    Returns
    -------
    RadialProfile

    Raises
    ------
    InputError
        Time point out of range, fields on different grids, or any error of `make_paths`.
    """
    spec = PathSpec() if spec is None else spec
    fields = _as_fields(fields)
    chosen = spec.field_indices(len(fields))
    sel = [fields[t] for t in chosen]
    g0 = fields[0].grid
    for t in chosen:
        if fields[t].shape != fields[0].shape or not all(
                np.allclose(a, b) for a, b in zip(fields[t].grid, g0, strict=True)):
            raise InputError(f"displacement field of time point {t + 1} is on a different "
                             f"grid from the first")
    if paths is None:
        paths = make_paths(sel, centre, spec, avoid=avoid)
    pairs = [sample_paths(f, paths, radial=True) for f in sel]
    samples = np.stack([m for m, _ in pairs])
    radial = np.stack([f for _, f in pairs])
    return RadialProfile(table=_table(samples, paths, cell, radial), paths=paths,
                         samples=samples, times=tuple(t + 1 for t in chosen), radial=radial)
