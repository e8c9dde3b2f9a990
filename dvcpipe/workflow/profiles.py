"""u(r) of every cell from displacement fields: sampling, the noise, and where the signal ends.

Public surface
--------------
CellProfile
    One cell's body, sampled profile, the table the fit uses and how far the signal reaches.
with_voxel_size(fields, voxel_size) -> list
    The fields carrying the voxel size of the stacks they were measured on, which the paths
    read (a field that carries another is an error).
sample_cells(fields, bodies, labels, spec, *, point_sd, snr, others)
    Radial paths from each cell (`dvcpipe.paths.radial_profile`), clear of the other cells,
    the profile ended where |u| falls to `snr` noise SDs (`dvcpipe.paths.signal_reach`).
point_noise(method, fields, bodies, *, repeat, given) -> dict
    The noise SD of one displacement component at one grid point, by the named method.
rescaled(cell, gain, *, point_sd, snr) -> CellProfile
    A profile with each path's samples scaled (the transfer correction), ended anew.
profiles_table(profiles) -> DataFrame
    ``profiles.csv``: every cell's averaged u(r) (``path = "mean"``) and each path's
    time-averaged u(r), with SD and count, and which rows the fit uses.
paths_record(profiles) -> dict
    ``paths.json``: each cell's centre, how it was found, directions, radii and reach.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pandas as pd

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.errors import InputError, check_voxel_size
from dvcpipe.paths import (
    CellBody,
    PathSpec,
    RadialProfile,
    field_noise,
    path_scales,
    predicted_noise,
    radial_profile,
    roughness_noise,
    signal_reach,
)

__all__ = ["CellProfile", "paths_record", "point_noise", "profiles_table", "rescaled",
           "sample_cells", "with_voxel_size"]


@dataclass(frozen=True)
class CellProfile:
    """One cell's u(r).

    Attributes
    ----------
    label : str
    body : CellBody
    profile : RadialProfile
        Every sample along the paths.
    table : DataFrame
        The averaged rows the fit uses: ``cell, r_um, u_um, u_sd, n_samples[, model_valid]``,
        radii up to `reach_um`.
    reach_um : float
        The last radius kept: beyond it |u| is below `snr` noise SDs (inf: never).
    spec : PathSpec
        The paths as placed (directions, start, length, step, times), which reproduces them.
    """

    label: str
    body: CellBody
    profile: RadialProfile
    table: pd.DataFrame
    reach_um: float
    spec: PathSpec

    @property
    def notes(self) -> tuple[str, ...]:
        """How the paths were placed, where it matters (`dvcpipe.paths.RadialPaths.notes`)."""
        return self.profile.notes

    def units(self) -> pd.DataFrame:
        """The per-path, time-averaged rows within the reach (the resampling units)."""
        units = self.profile.units()
        kept = np.isin(np.round(units["r_um"], 9), np.round(self.table["r_um"], 9))
        return units[kept].assign(cell=self.label)


def _placed(spec: PathSpec, prof: RadialProfile) -> PathSpec:
    # An automatic start stays automatic: it follows from the directions, the window and
    # the cell alone, and differs between paths.
    p = prof.paths
    return replace(spec, directions=[tuple(map(float, d)) for d in p.directions],
                   length_um=float(p.lengths_um.max()),
                   step_um=float(p.r_um[1] - p.r_um[0]) if len(p.r_um) > 1 else spec.step_um,
                   truncate=True, times=list(prof.times))


def with_voxel_size(fields: Sequence[DisplacementField],
                    voxel_size: Sequence[float]) -> list[DisplacementField]:
    """The fields, each carrying `voxel_size`: the one source the paths read it from.

    A field that carries none (from a store that did not record it, or built elsewhere)
    is given it; one that carries it is kept as it is.

    Parameters
    ----------
    fields : sequence of DisplacementField
    voxel_size : (dz, dy, dx)
        µm of the stacks the fields were measured on.

    Raises
    ------
    InputError
        A field carries a different voxel size (e.g. ``input.voxel_size`` overriding a
        store's): its grid and window are in the µm of its own.
    """
    vs = check_voxel_size(voxel_size)
    out = []
    for k, f in enumerate(fields):
        if f.voxel_size is not None and not np.allclose(f.voxel_size, vs, rtol=1e-9, atol=0):
            raise InputError(f"displacement field {k + 1} was measured with voxel size "
                             f"{f.voxel_size} µm, not {vs} µm: its grid and window are in "
                             f"µm of its own; leave the voxel size out or correlate again")
        out.append(f if f.voxel_size is not None else replace(f, voxel_size=vs))
    return out


def sample_cells(
    fields: Sequence,
    bodies: Sequence[CellBody],
    labels: Sequence[str],
    spec: PathSpec | Sequence[PathSpec],
    *,
    point_sd: float | None = None,
    snr: float = 5.0,
    others: Sequence[CellBody] = (),
) -> list[CellProfile]:
    """Sample every cell's u(r) and end each profile where the signal does.

    Each cell's paths keep clear of every other cell of `bodies` and of `others`: no
    automatic direction passes within two of a cell's radii plus the correlation window's
    extent of its centre (`dvcpipe.paths.near_other_cells`); fewer paths are taken where
    fewer remain (said in the profile's ``notes``), given directions are kept with a
    warning.

    Parameters
    ----------
    fields : sequence of DisplacementField
        Field k is stack time point k + 1 against the reference; their ``voxel_size``
        places the cells' masks (`dvcpipe.paths.make_paths`).
    bodies, labels : sequences
        The cells (`dvcpipe.workflow.locate_cells`) and their labels.
    spec : PathSpec, or one per cell
    point_sd : float, optional
        Noise SD of one component at one grid point (`point_noise`); without it the
        profiles are not ended early.
    snr : float
        A profile ends before the first radius where its mean |u| is below ``snr * point_sd``.
    others : sequence of CellBody
        Bodies that are not analysed but whose fields the paths must avoid too (the other
        bodies of the cell channel).

    Raises
    ------
    InputError
        Any error of `dvcpipe.paths.radial_profile` (among them: every direction passes
        near another cell), naming the cell.
    """
    specs = [spec] * len(bodies) if isinstance(spec, PathSpec) else list(spec)
    out = []
    for k, (body, label, sp) in enumerate(zip(bodies, labels, specs, strict=True)):
        avoid = [b for j, b in enumerate(bodies) if j != k] + list(others)
        try:
            prof = radial_profile(fields, body, sp, cell=label, avoid=avoid)
        except InputError as exc:
            raise InputError(f"cell {label}: {exc}") from None
        out.append(_ended(label, body, prof, _placed(sp, prof), point_sd, snr))
    return out


def min_paths(n_paths: int) -> int:
    """Paths a radius needs to enter the fit: a quarter of them, at least 2 (1 if 1)."""
    return min(n_paths, max(2, -(-n_paths // 4)))


def _ended(label: str, body: CellBody, prof: RadialProfile, spec: PathSpec,
           point_sd: float | None, snr: float) -> CellProfile:
    table = prof.table
    # A radius only one or two paths reach (the ends of unequal paths) has the weight of a
    # full radius in the fit but the error of a single path, which the resampling of paths
    # cannot estimate: it is left out.
    n_paths = np.isfinite(prof.samples).any(axis=0).sum(axis=0)
    reached = prof.paths.r_um[n_paths >= min_paths(prof.samples.shape[1])]
    table = table[np.isin(np.round(table["r_um"], 9), np.round(reached, 9))]
    reach = float("inf") if point_sd is None else signal_reach(table, point_sd, snr=snr)
    return CellProfile(label=label, body=body, profile=prof,
                       table=table[table["r_um"] <= reach + 1e-9].reset_index(drop=True),
                       reach_um=reach, spec=spec)


def rescaled(cell: CellProfile, gain: np.ndarray, *, point_sd: float | None = None,
             snr: float = 5.0) -> CellProfile:
    """`cell` with every path's samples times `gain` (n_paths, n_r), ended anew.

    The correction of `dvcpipe.workflow.transfer`; `point_sd` and `snr` as in
    `sample_cells`.
    """
    return _ended(cell.label, cell.body, cell.profile.scaled(gain), cell.spec, point_sd, snr)


def point_noise(
    method: str,
    fields: Sequence,
    bodies: Sequence[CellBody],
    *,
    repeat=None,
    given: float | None = None,
    near_um: float = 0.0,
) -> dict[str, Any]:
    """Noise SD (µm) of one displacement component at one grid point.

    Parameters
    ----------
    method : {"roughness", "repeat", "predicted", "given"}
        "repeat": the spread of `repeat`, a field between the reference and a second scan
        of the unchanged gel (the best estimate); "roughness": the fields' second
        differences away from the cells (an underestimate where subsets overlap);
        "predicted": the fields' own predicted SD per point away from the cells
        (`dvcpipe.paths.predicted_noise`); "given": `given`.
    fields : sequence of DisplacementField
    bodies : sequence of CellBody
        Their near fields are left out of the roughness: two body radii, at least `near_um`.
    repeat : DisplacementField, optional
    given : float, optional
    near_um : float
        Smallest exclusion radius (e.g. where the paths start).

    Returns
    -------
    dict
        ``method`` and ``point_sd_um``.
    """
    if method == "given":
        if given is None or not given > 0:
            raise InputError("noise method 'given' needs a positive point SD (µm)")
        return {"method": method, "point_sd_um": float(given)}
    if method == "repeat":
        if repeat is None:
            raise InputError("noise method 'repeat' needs a repeat scan of the reference")
        return {"method": method, "point_sd_um": field_noise(repeat, method="repeat")}
    if method not in ("roughness", "predicted"):
        raise InputError(f"noise method must be 'roughness', 'repeat', 'predicted' or "
                         f"'given', got {method!r}")
    radii = [max(2.0 * (b.radius_um or 0.0), near_um) for b in bodies]
    estimate = roughness_noise if method == "roughness" else predicted_noise
    return {"method": method,
            "point_sd_um": estimate(fields, [b.centre_um for b in bodies], radii)}


def profiles_table(profiles: Sequence[CellProfile]) -> pd.DataFrame:
    """Averaged and per-path rows of every cell (``profiles.csv``).

    Columns ``cell, path, r_um, u_um, u_sd, n_samples, model_valid, used, path_scale``:
    ``path`` is ``"mean"`` for the average over paths and time points (what the fit sees
    where ``used``: within the signal's reach, and reached by `min_paths` paths), rescaled
    at radii only some paths reach (`dvcpipe.paths.balanced`), else the path number
    (1-based) with its mean over time points as measured, the SD over them, their number and
    the path's amplitude factor (`dvcpipe.paths.path_scales`).
    """
    rows = []
    for cp in profiles:
        t = cp.profile.table.copy()
        t.insert(1, "path", "mean")
        if "model_valid" not in t.columns:
            t["model_valid"] = True
        fitted = np.round(cp.table["r_um"].to_numpy(), 9)
        t["used"] = np.isin(np.round(t["r_um"].to_numpy(), 9), fitted)
        rows.append(t)
        s = cp.profile.samples                          # (n_times, n_paths, n_r)
        scales = path_scales(s)
        ok = np.isfinite(s)
        count = ok.sum(axis=0)
        mean = np.where(count > 0, np.where(ok, s, 0.0).sum(axis=0) / np.maximum(count, 1),
                        np.nan)
        dev = np.where(ok, s - mean[None], 0.0)
        sd = np.where(count > 1, np.sqrt((dev * dev).sum(axis=0) / np.maximum(count - 1, 1)),
                      np.nan)
        clear = cp.profile.paths.clear
        r = cp.profile.paths.r_um
        for p in range(s.shape[1]):
            have = count[p] > 0
            rows.append(pd.DataFrame({
                "cell": cp.label, "path": str(p + 1), "r_um": r[have], "u_um": mean[p, have],
                "u_sd": sd[p, have], "n_samples": count[p, have],
                "model_valid": clear[p, have] if clear is not None else True,
                "used": np.isin(np.round(r[have], 9), fitted),
                "path_scale": scales[p]}))
    return pd.concat(rows, ignore_index=True)


def paths_record(profiles: Sequence[CellProfile]) -> dict[str, Any]:
    """Each cell's centre, radius, directions, radii and reach (``paths.json``)."""
    return {
        cp.label: {
            "centre_um": cp.body.centre_um.tolist(),
            "centre_method": cp.body.method,
            "radius_um": cp.body.radius_um,
            "directions_zyx": cp.profile.paths.directions.tolist(),
            "lengths_um": cp.profile.paths.lengths_um.tolist(),
            "start_um": (cp.profile.paths.starts_um.tolist()
                         if cp.profile.paths.starts_um is not None
                         else float(cp.profile.paths.r_um[0])),
            "step_um": cp.spec.step_um,
            "signal_reach_um": cp.reach_um,
            "r_fitted_um": ([float(cp.table.r_um.min()), float(cp.table.r_um.max())]
                            if len(cp.table) else None),
            "times": list(cp.profile.times),
            "notes": list(cp.notes),
        }
        for cp in profiles
    }
