"""Several cells in one field of view: each cell's u(r) freed of the others' fields.

Fields of slowly decaying powers reach across the volume, so along the paths of one cell
the field also holds its neighbours'. The joint fit of stage drift and every cell's field
(`dvcpipe.workflow.drift.estimate_drift`) gives the neighbours' fields; each cell is sampled
from the field minus them (`own_fields`, `sample_each`), and what those fitted fields leave
unsure in its n is measured by refitting on bootstrap replicates of the joint fit
(`neighbour_uncertainty`). Where the neighbours' fields are a large share of a cell's own
u(r), superposition is not trusted (fibrous gels are nonlinear) and the cell is flagged;
without subtraction (`unsubtracted`) a smaller share already biases n.

Public surface
--------------
BUCKLING_SHARE : the share up to which subtraction held in the buckling network model
own_fields(fields, model_bodies, labels, joint) -> (fields per cell, flags)
sample_each(own, bodies, model_bodies, labels, specs, *, notes, ...) -> profiles
neighbour_uncertainty(fields, joint, profiles, model_bodies, flags, *, ...) -> by cell
unsubtracted(profiles, fields, joint, model_bodies, flags, *, limit) -> by cell
neighbour_share(profile, model_bodies, keep, fields, joint) -> float
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.fit import FitOptions, fit_cells
from dvcpipe.paths import CellBody, PathSpec, profile_noise
from dvcpipe.workflow.drift import resample_drift, without_neighbours
from dvcpipe.workflow.profiles import CellProfile, sample_cells

__all__ = ["BUCKLING_SHARE", "neighbour_share", "neighbour_uncertainty", "own_fields",
           "sample_each", "unsubtracted"]

#: The share up to which subtracting a neighbour's exact field moved n by at most 0.03 in
#: the bundled network model with buckling fibres (rho = 0.1; benchmarks/
#: network_superposition.py); with rho = 1 the fields add at any share measured.
BUCKLING_SHARE = 0.04


def own_fields(fields: Sequence, model_bodies: Sequence[CellBody], labels: Sequence[str],
               joint: Sequence | None) -> tuple[list, dict[str, str]]:
    """Per analysed cell, the fields it is sampled from, and flags of cells left as measured.

    Parameters
    ----------
    fields : sequence of DisplacementField
        One per time point.
    model_bodies : sequence of CellBody
        Every cell whose field is in the data, the analysed ones (`labels`) first.
    labels : sequence of str
        The analysed cells.
    joint : sequence of drift fits, optional
        The joint fit of each time point (`dvcpipe.workflow.drift.estimate_drift`). None
        (one cell, or neighbours not subtracted): every cell takes `fields`.

    Returns
    -------
    own : list (per cell) of lists of DisplacementField
    flags : dict
        Cell label -> why its u(r) still holds the others' fields.
    """
    if joint is None:
        return [list(fields)] * len(labels), {}
    if any(len(d.amplitudes) != len(model_bodies) for d in joint):
        text = ("the other cells' fields could not be fitted (too few grid points clear of "
                "the cells), so their fields add to this u(r)")
        return [list(fields)] * len(labels), dict.fromkeys(labels, text)
    return [[without_neighbours(f, model_bodies, d, k)
             for f, d in zip(fields, joint, strict=True)]
            for k in range(len(labels))], {}


def sample_each(own: Sequence, bodies: Sequence[CellBody], model_bodies: Sequence[CellBody],
                labels: Sequence[str], specs: Sequence[PathSpec], *,
                notes: Sequence[tuple] | None = None, **kwargs: Any) -> list[CellProfile]:
    """`sample_cells`, each cell on its own fields (`own_fields`), clear of the others.

    `notes` (one tuple per cell) are kept with the paths: those of the pass that chose the
    directions (e.g. fewer paths than asked, the others passing near a neighbour). Other
    keywords go to `sample_cells`.
    """
    out = []
    for k in range(len(labels)):
        others = [b for j, b in enumerate(model_bodies) if j != k]
        cp = sample_cells(own[k], [bodies[k]], [labels[k]], [specs[k]],
                          others=others, **kwargs)[0]
        if notes is not None:
            kept = tuple(dict.fromkeys((*notes[k], *cp.notes)))
            paths = dataclasses.replace(cp.profile.paths, notes=kept)
            cp = dataclasses.replace(cp, profile=dataclasses.replace(cp.profile, paths=paths))
        out.append(cp)
    return out


def neighbour_uncertainty(fields: Sequence, joint: Sequence, profiles: Sequence[CellProfile],
                          model_bodies: Sequence[CellBody], flags: dict[str, str], *,
                          point_sd: float, snr: float,
                          fit: FitOptions, replicates: int, share_limit: float,
                          drift_removed: bool) -> dict[str, dict]:
    """What the other cells' fitted fields do to each cell's n.

    The joint fit of drift and every cell's field is bootstrapped (`replicates` block
    resamples of the grid points per time point, `dvcpipe.workflow.drift.resample_drift`,
    seeded from ``fit.seed``); each replicate's neighbour fields (and its drift, where
    `drift_removed`) are subtracted instead of the fitted ones, the cell resampled on its
    placed paths and fitted (log least squares, few resamples: only n is used). The SD of n
    over the replicates is the part of n's uncertainty that the neighbours carry; it widens
    the cell's interval (`dvcpipe.pipelines.decay.with_cells_info`). A cell whose
    `neighbour_share` exceeds `share_limit`, or whose fit fails on more than a fifth of the
    replicates, gets a flag in `flags` (which this adds to).

    Returns
    -------
    dict
        By cell label: ``n_sd``, ``share``, ``replicates`` (the fits that succeeded).
    """
    # The replicates are of the joint fit as made: on the fields before their drift was
    # taken out (a replicate's drift then replaces the removed one, `_redrifted`).
    measured = ([_shifted(f, d.shift_um) for f, d in zip(fields, joint, strict=True)]
                if drift_removed else fields)
    resampled = [resample_drift(f, model_bodies, n=replicates, seed=fit.seed + t)
                 for t, f in enumerate(measured)]
    out: dict[str, dict] = {}
    for k, cp in enumerate(profiles):
        if cp.label in flags or cp.table["r_um"].nunique() < 3:
            continue
        share = neighbour_share(cp, model_bodies, k,
                                [fields[t - 1] for t in cp.profile.times],
                                [joint[t - 1] for t in cp.profile.times])
        ns = []
        for b in range(min(map(len, resampled), default=0)):
            own = [without_neighbours(_redrifted(f, d, reps[b]) if drift_removed else f,
                                      model_bodies, reps[b], k)
                   for f, d, reps in zip(fields, joint, resampled, strict=True)]
            try:
                prof = sample_cells(own, [cp.body], [cp.label], [cp.spec],
                                    point_sd=point_sd, snr=snr)[0]
                opts = dataclasses.replace(fit, n_boot=10,
                                           noise_sd=profile_noise(point_sd, prof.table))
                ns.append(float(fit_cells(prof.table, opts).fits["n"].iloc[0]))
            except InputError:
                ns.append(np.nan)
        ns = np.asarray(ns, dtype=np.float64)
        good = ns[np.isfinite(ns)]
        n_sd = float(np.std(good, ddof=1)) if len(good) >= 3 else np.inf
        out[cp.label] = {"n_sd": n_sd, "share": share, "replicates": len(good)}
        if not len(good) >= 0.8 * max(len(ns), 1) or not np.isfinite(n_sd):
            flags[cp.label] = (
                f"the fit of this cell fails on {len(ns) - len(good)} of {len(ns)} "
                f"replicates of the other cells' fitted fields: its n rests on them")
        elif share > share_limit:
            flags[cp.label] = (
                f"the other cells' fields along its paths are {share:.0%} of its own u(r) "
                f"(> {share_limit:.0%}): their superposition is not trusted that far "
                f"(fibrous gels are nonlinear)")
    return out


def unsubtracted(profiles: Sequence[CellProfile], fields: Sequence, joint: Sequence,
                 model_bodies: Sequence[CellBody], flags: dict[str, str], *,
                 limit: float) -> dict[str, dict]:
    """Neighbours not subtracted: flag the cells whose u(r) holds a fair share of theirs.

    A `neighbour_share` above `limit` (``neighbours.max_share``, default 5 %) biases the
    cell's n: the cell gets a flag in `flags`. Returns ``{"share": ...}`` by cell label.
    """
    out = {}
    for k, cp in enumerate(profiles):
        times = cp.profile.times
        share = neighbour_share(cp, model_bodies, k, [fields[t - 1] for t in times],
                                [joint[t - 1] for t in times])
        out[cp.label] = {"share": share}
        if share > limit and cp.label not in flags:
            flags[cp.label] = (
                f"the other cells' fields along its paths are {share:.0%} of its own u(r) "
                f"(> {limit:.0%}) and are not subtracted (--neighbours none): this n is not "
                f"the cell's own")
    return out


def _redrifted(fld, removed, replicate):
    """`fld` (its fitted drift `removed` taken out) with a replicate's drift out instead."""
    return _shifted(fld, np.asarray(removed.shift_um) - np.asarray(replicate.shift_um))


def _shifted(fld, shift_um):
    """`fld` with the uniform `shift_um` (µm, z y x) added to every point."""
    shift = np.asarray(shift_um, dtype=np.float32).reshape(3, 1, 1, 1)
    return dataclasses.replace(fld, u=np.asarray(fld.u, dtype=np.float32) + shift)


def neighbour_share(cp: CellProfile, model_bodies: Sequence[CellBody], keep: int,
                    fields: Sequence, joint: Sequence) -> float:
    """The other cells' fitted fields along `cp`'s paths over its own u(r), summed over r.

    Each sample takes |v · d| of the other cells' summed model field v (the joint fit of
    its time point; every body but index `keep`), averaged over the paths and time points
    like u(r) itself. Infinite where the joint fit lacks a cell or no radius is shared.
    """
    paths = cp.profile.paths
    active = paths.active()
    pts = paths.points()[active]                                       # (m, 3) µm
    dirs = np.broadcast_to(paths.directions[:, None, :], (*active.shape, 3))[active]
    r_of = np.broadcast_to(paths.r_um[None, :], active.shape)[active]
    along = np.zeros(len(pts))
    for drift in joint:
        if len(drift.amplitudes) != len(model_bodies):
            return np.inf
        v = np.zeros_like(pts)
        for j, body in enumerate(model_bodies):
            if j == keep:
                continue
            d = pts - np.asarray(body.centre_um, dtype=np.float64)
            r = np.maximum(np.sqrt(np.sum(d * d, axis=-1)), 1e-9)
            v += drift.amplitudes[j] * d * (r ** (-drift.powers[j] - 1.0))[:, None]
        along += np.abs(np.sum(v * dirs, axis=-1)) / len(joint)
    rows = cp.table.set_index(np.round(cp.table["r_um"], 6))
    kept = np.isin(np.round(r_of, 6), rows.index)
    if not kept.any():
        return np.inf
    nb = _mean_by(np.round(r_of[kept], 6), along[kept])
    own = rows.loc[list(nb), "u_um"].to_numpy(dtype=np.float64)
    total = float(np.sum(own))
    return float(np.sum(list(nb.values())) / total) if total > 0 else np.inf


def _mean_by(keys: np.ndarray, values: np.ndarray) -> dict[float, float]:
    """Mean of `values` per distinct key."""
    uniq, inv = np.unique(keys, return_inverse=True)
    sums = np.bincount(inv.ravel(), weights=values)
    counts = np.bincount(inv.ravel())
    return {float(k): float(v) for k, v in zip(uniq, sums / counts, strict=True)}
