"""The experiment job: confocal stacks → displacement fields → u(r) per cell → decay fits.

Pipeline kind ``"experiment"`` (``dvcpipe run FILE.toml``; ``dvcpipe demo`` writes one, and
``dvcpipe decay run.zarr`` runs one on a finished correlation, ``input.store``); the file's
sections are `dvcpipe.pipelines.experiment_config`. `run` is a sequence of named stages:
`prepare` (every check that needs no correlation, `dvcpipe.pipelines.experiment_inputs`),
`_correlate` (every time point against stack 0 with the one runner, resumable, the cells
left out of the subsets), `_remove_drift` (each time point's stage drift, fitted with every
cell's field), `_profiles` (each cell's u(r), with several cells freed of the others'
fitted fields, `dvcpipe.workflow.neighbours`, from where the windows clear the cell to
where the signal meets the noise), `_transfer` (u(r) corrected for what the correlation
does to it, `dvcpipe.workflow.transfer`), `_fit` (`dvcpipe.pipelines.decay`, into
``decay/``) and `_write` (``profiles.csv``, ``cells.csv``, ``paths.json``, ``field.png``,
per cell ``cells/<label>/``, then ``summary.json``). Outputs are written at the end,
atomically. `resolve` gives the configuration that reruns the analysis exactly.

Public surface
--------------
Config and its sections (re-exported from `dvcpipe.pipelines.experiment_config`),
run(config, out_dir, ...) -> dict, resolve(config, summary) -> Config, OUTPUTS, STORE
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dvcpipe.atomic import atomic_path, check_outputs_free, write_json
from dvcpipe.io.results import read_displacements, write_displacements
from dvcpipe.paths import PathSpec, clearance_box_um, profile_noise, window_shape
from dvcpipe.pipelines import decay
from dvcpipe.pipelines.experiment_config import (
    CellPaths,
    Config,
    DriftConfig,
    DVCConfig,
    InputConfig,
    NeighboursConfig,
    NoiseConfig,
    TransferConfig,
)
from dvcpipe.pipelines.experiment_inputs import Plan, cells_text, prepare, reference_volume
from dvcpipe.plots.decay import save_figure
from dvcpipe.plots.field import plot_field_slice
from dvcpipe.workflow import (
    SeriesSource,
    cells_table,
    correlate_pair,
    correlate_to_store,
    paths_record,
    point_noise,
    profiles_table,
)
from dvcpipe.workflow import neighbours as _neighbours
from dvcpipe.workflow.drift import estimate_drift, remove_drift
from dvcpipe.workflow.profiles import with_voxel_size
from dvcpipe.workflow.transfer import calibrate_profiles

__all__ = ["OUTPUTS", "STORE", "CellPaths", "Config", "DVCConfig", "DriftConfig",
           "InputConfig", "NeighboursConfig", "NoiseConfig", "TransferConfig", "resolve",
           "run"]

OUTPUTS = ("profiles.csv", "paths.json", "cells.csv", "field.png", "summary.json", "decay")
STORE, REPEAT = "displacements.zarr", "repeat.zarr"


def _correlate(config: Config, plan: Plan, out_dir: Path, *, overwrite, scheduler, workers,
               progress):
    """The stored fields and, with a repeat scan, the repeat field."""
    if plan.source is None:
        return plan.fields, None
    settings = config.dvc.settings()
    # Automatic paths need room on the grid; given directions or radii are the user's.
    automatic = all(spec.directions is None and spec.start_um is None
                    and spec.length_um is None
                    for spec in [config.paths, *(p.paths for p in config.placed)])
    fields = correlate_to_store(plan.source, out_dir / STORE, settings=settings,
                                mode=config.dvc.mode, mask=plan.mask,
                                cells=plan.bodies if automatic else None,
                                n_paths=config.paths.n_paths, workers=workers,
                                scheduler=scheduler, progress=progress, overwrite=overwrite)
    fields = with_voxel_size(fields, plan.voxel_size)  # later stages read it from the fields
    if config.noise.method != "repeat":
        return fields, None
    repeat_path = out_dir / REPEAT
    if repeat_path.exists() and not overwrite:
        return fields, read_displacements(repeat_path)[0]
    pair = SeriesSource((str(config.input.stacks[0]), str(config.input.repeat)),
                        channel=config.input.channel, voxel_size=plan.voxel_size,
                        axes=config.input.axes, scene=config.input.scene)
    rep = correlate_pair(pair, 0, 1, plan.mask, settings)
    write_displacements(repeat_path, [rep], attrs={"repeat_of": str(config.input.stacks[0])},
                        overwrite=True)
    return fields, rep


def run(
    config: Config,
    out_dir: Path,
    *,
    overwrite: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    echo: bool = True,
) -> dict[str, Any]:
    """Run the experiment pipeline into `out_dir`.

    Parameters
    ----------
    config : Config
    out_dir : Path
        Receives the resumable store ``displacements.zarr``, the repeat-scan field
        ``repeat.zarr`` (noise method "repeat") and `OUTPUTS`.
    overwrite : bool
        Replace earlier outputs and recompute every time point.
    scheduler, workers, progress
        dask.distributed address, local worker processes (default: the usable CPUs; 1 runs
        here), progress bars.
    echo : bool
        Print the fits and the summary.

    Returns
    -------
    dict
        The summary written to ``summary.json``, with the paths placed and the noise.
    """
    out_dir = Path(out_dir)
    plan = prepare(config)
    check_outputs_free(_outputs(config, out_dir), overwrite)
    fields, repeat = _correlate(config, plan, out_dir, overwrite=overwrite,
                                scheduler=scheduler, workers=workers, progress=progress)
    if echo:
        print(cells_text(plan))
    fields, drift, joint = _remove_drift(config, plan, fields, echo)
    reference = (reference_volume(config, plan, fields) if config.transfer.method == "calibrate"
                 else None)
    profiles, noise, neighbours, flags = _profiles(config, plan, fields, joint, repeat)
    profiles, transfer = _transfer(config, plan, fields, profiles, reference, noise,
                                   workers=workers, echo=echo)
    table = pd.concat([_flagged(p, flags.get(p.label), echo) for p in profiles],
                      ignore_index=True)
    noise["sd_um"] = profile_noise(noise["point_sd_um"], table)
    # The fits are complete before any file below is written: a failing fit leaves no
    # analysis output behind.
    found = cells_table(plan.labels, plan.bodies)
    fit_summary = _fit(config, plan, fields, profiles, table, noise, neighbours, out_dir,
                       calibrated=reference is not None, echo=echo)
    _write(out_dir, plan, fields, profiles, found)
    times = list(profiles[0].profile.times)
    converged = {t: bool(fields[t - 1].converged) for t in times}
    summary = {
        "n_mean": fit_summary["n_mean"], "n_sd": fit_summary["n_sd"], "fit": fit_summary,
        "noise": noise, "times": times, "cells": plan.labels,
        "dvc_converged": converged, "dvc_all_converged": all(converged.values()),
        "valid_fraction": {t: float(fields[t - 1].valid.mean()) for t in times},
        "drift": ({"method": "fit", "times": {t: d.record() for t, d in enumerate(drift, 1)}}
                  if drift is not None else {"method": "none"}),
        "neighbours": neighbours,
        "transfer": transfer,
        "placed": {p.label: dataclasses.asdict(p.spec) for p in profiles},
    }
    write_json(out_dir / "summary.json", summary)
    if echo and not summary["dvc_all_converged"]:
        bad = [t for t, ok in converged.items() if not ok]
        print(f"WARNING: the correlation of time point(s) {bad} did not converge; "
              f"check them before using these fits")
    return summary


def _outputs(config: Config, out_dir: Path) -> list[Path]:
    """The paths `run` writes (besides the resumable stores)."""
    outputs = [out_dir / n for n in OUTPUTS if n != "decay"]
    if out_dir / config.decay_dir == out_dir:
        return outputs + [out_dir / n for n in decay.OUTPUTS if n != "summary.json"]
    return [*outputs, out_dir / config.decay_dir]


def _remove_drift(config: Config, plan: Plan, fields, echo: bool):
    """The fields freed of stage drift, the drift removed, and every time point's joint fit.

    The joint fit (drift and every cell's field) is made also without drift removal when
    there are several cells: the neighbours' fields come from it.
    """
    drift = joint = None
    if config.drift.method == "fit":
        # Every cell's field is in the model: a neighbour's is never taken for drift.
        fields, drift = remove_drift(fields, plan.model_bodies)
        joint = drift
        if echo:
            print("stage drift removed (µm, z y x): " + "; ".join(
                f"t{t} ({', '.join(f'{v:.3f}' for v in d.shift_um)})"
                for t, d in enumerate(drift, 1)) + " ± "
                + f"{max((max(d.se_um) for d in drift), default=float('nan')):.2g}")
    if len(plan.model_bodies) > 1 and joint is None:
        joint = [estimate_drift(f, plan.model_bodies) for f in fields]
    return fields, drift, joint


def _profiles(config: Config, plan: Plan, fields, joint, repeat):
    """Each cell's u(r), the noise that ends it, the neighbours' record and the flags."""
    crowded = len(plan.model_bodies) > 1
    subtract = config.neighbours.method == "subtract" and crowded
    placed = {p.label: p.paths for p in config.placed}
    specs = [placed.get(label, config.paths) for label in plan.labels]
    own, flags = _neighbours.own_fields(fields, plan.model_bodies, plan.labels,
                                        joint if subtract else None)
    sample = functools.partial(_neighbours.sample_each, own, plan.bodies, plan.model_bodies,
                               plan.labels)
    # Noise first (it ends the profiles), from the fields outside the cells' near field.
    first = sample(specs)
    noise = point_noise(config.noise.method, [fields[t - 1] for t in first[0].profile.times],
                        plan.model_bodies, repeat=repeat, given=config.noise.point_sd_um,
                        near_um=min(float(p.profile.paths.r_um[0]) for p in first))
    profiles = sample([p.spec for p in first], notes=[p.notes for p in first],
                      point_sd=noise["point_sd_um"], snr=config.noise.snr)
    neighbours: dict[str, Any] = {"method": config.neighbours.method if crowded else "none"}
    if subtract:
        neighbours["cells"] = _neighbours.neighbour_uncertainty(
            fields, joint, profiles, plan.model_bodies, flags, point_sd=noise["point_sd_um"],
            snr=config.noise.snr, fit=config.fit,
            replicates=config.neighbours.replicates,
            share_limit=config.neighbours.share_limit,
            drift_removed=config.drift.method == "fit")
    elif crowded:
        neighbours["cells"] = _neighbours.unsubtracted(
            profiles, fields, joint, plan.model_bodies, flags,
            limit=config.neighbours.share_limit)
    return profiles, noise, neighbours, flags


def _transfer(config: Config, plan: Plan, fields, profiles, reference, noise, *, workers,
              echo: bool):
    """The profiles corrected for the correlation's transfer (when asked), and its record."""
    if reference is not None:
        return _calibrate(config, plan, fields, profiles, reference, noise["point_sd_um"],
                          workers=workers, echo=echo)
    transfer = {"method": "none"}
    if config.transfer.method == "calibrate":
        transfer["reason"] = "reference stack not readable"
        if echo:
            print("WARNING: the reference stack is not readable, so u(r) is not corrected "
                  "for the correlation's transfer and reads low next to the cells "
                  "('transfer.method' = 'none' silences this)")
    return profiles, transfer


def _fit(config: Config, plan: Plan, fields, profiles, table, noise, neighbours,
         out_dir: Path, *, calibrated: bool, echo: bool) -> dict[str, Any]:
    """The decay fits, written into the decay directory (and per cell); their summary."""
    subtract = neighbours["method"] == "subtract"
    by_cell = neighbours.get("cells", {})
    info = cells_table(plan.labels, plan.bodies).drop(columns="method").rename(
        columns={"label": "cell"})
    info["n_neighbour_sd"] = [by_cell.get(label, {}).get("n_sd", 0.0) if subtract else 0.0
                              for label in plan.labels]
    info["neighbour_share"] = [by_cell.get(label, {}).get("share", np.nan)
                               for label in plan.labels]
    if echo and subtract:
        for label in plan.labels:
            share = by_cell.get(label, {}).get("share", 0.0)
            if _neighbours.BUCKLING_SHARE < share <= config.neighbours.share_limit:
                print(f"NOTE: cell {label}: the other cells' fields along its paths are "
                      f"{share:.0%} of its own u(r); they are subtracted as if the fields "
                      f"added, which a buckling network model does not bear out beyond "
                      f"{_neighbours.BUCKLING_SHARE:.0%} (docs/network.md; "
                      f"neighbours.max_share)")
    # Uncalibrated profiles are fitted with the windows' averaging of the field as the
    # instrument model; the transfer calibration corrects that averaging itself.
    shapes = None if calibrated else {
        cp.label: window_shape(fields[cp.profile.times[0] - 1], cp.profile.paths,
                               body=cp.body)
        for cp in profiles if clearance_box_um(fields[0]) is not None}
    units = pd.concat([p.units() for p in profiles], ignore_index=True)
    fit = dataclasses.replace(config.fit, noise_sd=noise["sd_um"])
    fits, fit_summary = decay.fit_into(
        out_dir, config.decay_dir, decay.Config(input=out_dir / "profiles.csv", fit=fit),
        table=table, samples=units, cells_dir=out_dir / "cells", cells_info=info,
        shapes=shapes or None)
    if echo:
        print(decay.format_table(fits, fit_summary))
    return fit_summary


def _write(out_dir: Path, plan: Plan, fields, profiles, found: pd.DataFrame) -> None:
    """``profiles.csv``, ``cells.csv``, ``paths.json``, ``field.png`` and, per cell, its own."""
    last = profiles[0].profile.times[-1]
    rows = profiles_table(profiles)
    with atomic_path(out_dir / "profiles.csv") as tmp:
        rows.to_csv(tmp, index=False, float_format="%.6g")
    with atomic_path(out_dir / "cells.csv") as tmp:
        found.to_csv(tmp, index=False, float_format="%.6g")
    write_json(out_dir / "paths.json", paths_record(profiles))
    marks = [*((label, b.centre_um, b.radius_um)
               for label, b in zip(plan.labels, plan.bodies, strict=True)),
             *(("not listed", b.centre_um, b.radius_um) for b in plan.others)]
    for i, cp in enumerate(profiles):
        # Each cell's own profiles and a slice through its centre, every cell marked; the
        # first cell's slice is also the run's field.png.
        fig = plot_field_slice(fields[last - 1], cells=marks, analysed=cp.label,
                               paths=cp.profile.paths,
                               title=f"time point {last}: |u| through cell {cp.label}")
        if len(profiles) > 1:
            with atomic_path(out_dir / "cells" / cp.label / "profiles.csv") as tmp:
                rows[rows["cell"] == cp.label].to_csv(tmp, index=False, float_format="%.6g")
            save_figure(fig, out_dir / "cells" / cp.label / "field.png")
        if i == 0:
            save_figure(fig, out_dir / "field.png")


def _flagged(cp, flag: str | None, echo: bool):
    """A cell's table, with the ``flag`` (the fit is then not ok) where the neighbours gave one."""
    if flag and echo:
        print(f"WARNING: cell {cp.label}: {flag}")
    return cp.table.assign(flag=flag) if flag else cp.table


def _calibrate(config: Config, plan: Plan, fields, profiles, reference: np.ndarray,
               point_sd: float, *, workers, echo: bool):
    """The profiles corrected for the correlation's transfer, and its record."""
    corrected, record = calibrate_profiles(
        profiles, reference, fields, fit=config.fit, point_sd=point_sd,
        snr=config.noise.snr, mask=plan.mask, voxel_size=plan.voxel_size,
        tolerance=config.transfer.tolerance, max_rounds=config.transfer.max_rounds,
        workers=workers, log=print if echo else None)
    if echo and record.uncorrected:
        print(f"WARNING: cell(s) {sorted(record.uncorrected)} are not corrected for the "
              f"correlation's transfer: its calibration lost most of their u(r)")
    if echo and not record.converged:
        print(f"WARNING: the transfer calibration did not settle within "
              f"{config.transfer.max_rounds} rounds (n by round: {record.powers})")
    return corrected, record.record()


def resolve(config: Config, summary: dict[str, Any]) -> Config:
    """The configuration that reruns this analysis exactly.

    Every cell's paths as placed, the noise as measured; with ``input.stacks`` the rerun
    resumes the finished store.
    """
    placed = [CellPaths(label=label, paths=PathSpec(**spec))
              for label, spec in summary["placed"].items()]
    noise = NoiseConfig(method="given", point_sd_um=summary["noise"]["point_sd_um"],
                        snr=config.noise.snr)
    return dataclasses.replace(config, placed=placed, noise=noise)
