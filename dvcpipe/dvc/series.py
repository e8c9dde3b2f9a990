"""Displacement fields of a time series of volumes.

Public surface
--------------
correlate_series(stacks, *, mode="cumulative" | "incremental", done, on_result, progress,
                 **correlate_kwargs) -> list[DisplacementField]
sample_field(field, points_um) -> displacement (P, 3) µm at arbitrary points (trilinear)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from dvcpipe.dvc.engine import correlate
from dvcpipe.dvc.field import DisplacementField
from dvcpipe.dvc.interp import interpolate_field
from dvcpipe.errors import InputError

__all__ = ["correlate_series", "sample_field"]

MODES = ("cumulative", "incremental")


def _grid_geometry(grid) -> tuple[list[float], list[float]]:
    # The grid is regular; an axis with one point has no step (any positive one will do).
    origin = [float(g[0]) for g in grid]
    spacing = [float(g[1] - g[0]) if len(g) > 1 else 1.0 for g in grid]
    return origin, spacing


def _sample(values: np.ndarray, valid: np.ndarray, grid, points: np.ndarray) -> np.ndarray:
    # Within half a grid step beyond the outer grid points the end cell is extended
    # linearly: material points of the outer layer move a little.
    origin, spacing = _grid_geometry(grid)
    return interpolate_field(values, valid, origin, spacing, points,
                             nan_policy="propagate", reach=0.5)


def sample_field(field: DisplacementField, points_um: np.ndarray) -> np.ndarray:
    """Displacement at arbitrary points by trilinear interpolation of the valid grid.

    Parameters
    ----------
    field : DisplacementField
    points_um : ndarray, shape (P, 3)
        Positions (z, y, x) in µm in the field's reference configuration.

    Returns
    -------
    ndarray, float64, shape (P, 3)
        (uz, uy, ux) in µm; NaN more than half a grid step outside the grid, or next to an
        invalid grid point.
    """
    points = np.asarray(points_um, dtype=np.float64).reshape(-1, 3)
    return _sample(field.u, field.valid, field.grid, points)


def _compose(total: DisplacementField, increment: DisplacementField) -> DisplacementField:
    # u_k(X) = u_{k-1}(X) + du(X + u_{k-1}(X)): the increment is measured in the
    # configuration of time k-1, so it is sampled where each material point is then.
    z, y, x = np.meshgrid(*total.grid, indexing="ij")
    points = np.stack([z.ravel(), y.ravel(), x.ravel()], axis=1)
    u_prev = np.where(total.valid[None], total.u.astype(np.float64), np.nan)
    here = points + u_prev.reshape(3, -1).T
    finite = np.all(np.isfinite(here), axis=1)
    du = np.full_like(here, np.nan)
    du[finite] = sample_field(increment, here[finite])
    u = u_prev + du.T.reshape(u_prev.shape)
    q_inc = np.full(len(points), np.nan)
    q_inc[finite] = _sample(increment.quality[None], np.ones(increment.shape, dtype=bool),
                            increment.grid, here[finite])[:, 0]
    valid = total.valid & np.all(np.isfinite(u), axis=0)
    u[:, ~valid] = np.nan
    quality = np.fmin(total.quality, q_inc.reshape(total.shape))
    sd = None
    if total.sd is not None and increment.sd is not None:
        # The increments' noise is taken as independent: their variances add.
        sd_inc = np.full_like(here, np.nan)
        sd_inc[finite] = _sample(increment.sd, increment.valid, increment.grid, here[finite])
        sd = np.sqrt(total.sd.astype(np.float64) ** 2 + sd_inc.T.reshape(u.shape) ** 2)
        sd[:, ~valid] = np.nan
    info = {**increment.info,
            "converged": total.converged and increment.converged,
            "increment_n_valid": int(increment.valid.sum())}
    return DisplacementField(grid=total.grid, u=u, quality=quality, valid=valid, info=info,
                             voxel_size=total.voxel_size, volume_shape=total.volume_shape,
                             settings=increment.settings, sd=sd)


def correlate_series(
    stacks: Sequence[np.ndarray],
    *,
    mode: str = "cumulative",
    done: Mapping[int, DisplacementField] | None = None,
    on_result: Callable[[int, DisplacementField], None] | None = None,
    progress: bool = False,
    **correlate_kwargs: Any,
) -> list[DisplacementField]:
    """Displacement of every stack relative to the first.

    Parameters
    ----------
    stacks : sequence of N array_like, each (nz, ny, nx)
        Volumes in time order; may be lazy (each is read when needed).
    mode : {"cumulative", "incremental"}
        "cumulative": stack 0 against stack k+1, the previous field as the initial guess
        (robust to drift, needs the gel to stay similar to its first image).
        "incremental": stack k against stack k+1, the increments summed along material
        trajectories, u_k(X) = u_{k-1}(X) + du_k(X + u_{k-1}(X)) (tolerates large total
        deformation; errors accumulate: the predicted ``sd`` of the increments add in
        quadrature).
    done : mapping {k: DisplacementField}, optional
        Entries already finished: not recomputed, still used to continue.
    on_result : callable, optional
        ``on_result(k, field)`` as each new entry finishes (e.g. to store it).
    progress : bool
        Progress bar over time points (and `correlate`'s own over iterations).
    **correlate_kwargs
        Passed to `dvcpipe.dvc.correlate` (voxel_size, settings, window, ...).

    Returns
    -------
    list of DisplacementField, length N - 1
        Entry k is the displacement of stack k+1 relative to stack 0, on the grid of the
        first stack; ``info["time_index"] = k + 1`` and ``info["mode"]``. In incremental
        mode every increment uses the window and spacing resolved for the first pair.
    """
    if mode not in MODES:
        raise InputError(f"mode must be one of {MODES}, got {mode!r}")
    n = len(stacks)
    if n < 2:
        raise InputError(f"a series needs at least two stacks, got {n}")
    if "initial" in correlate_kwargs:
        raise InputError("correlate_series chooses the initial guesses itself")
    done = dict(done or {})
    results: list[DisplacementField] = []
    previous: DisplacementField | None = None
    previous_increment: DisplacementField | None = None
    bar = tqdm(total=n - 1, desc="time points", unit="t", disable=not progress)
    try:
        for k in range(n - 1):
            if k in done:
                field = done[k]
                previous_increment = None
            elif mode == "cumulative":
                field = correlate(stacks[0], stacks[k + 1], initial=previous,
                                  progress=progress, **correlate_kwargs)
            else:
                increment = correlate(stacks[k], stacks[k + 1], initial=previous_increment,
                                      progress=progress, **correlate_kwargs)
                if k == 0 or "window" not in correlate_kwargs:
                    # Every increment on the window and spacing chosen for the first pair
                    # (an automatic window would otherwise follow each stack's texture).
                    chosen = increment.settings
                    correlate_kwargs = {**correlate_kwargs, "window": chosen.window,
                                        "spacing": chosen.spacing, "window_um": None,
                                        "spacing_um": None}
                field = increment if previous is None else _compose(previous, increment)
                previous_increment = increment
            if k not in done:
                field.info.update({"time_index": k + 1, "mode": mode})
                if on_result is not None:
                    on_result(k, field)
            results.append(field)
            previous = field
            bar.update(1)
    finally:
        bar.close()
    return results
