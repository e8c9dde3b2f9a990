"""Pipeline kind ``compare``: the measured decay of the bundled cells against the model.

A TOML file such as ``pipelines/model_vs_data.toml``::

    kind = "compare"
    data = "../data/fibroblasts_fibrin_3d.csv"
    cell_radius_um = 10.0       # a, to put the cells' r in units of the cell radius
    r_ref = 3.0                 # every curve is normalised to 1 at r = r_ref · a

    [fit]                       # dvcpipe.fit.FitOptions for the cells
    method = "log"

    [models]                    # 3D contracting-sphere runs (dvcpipe.network.scenes.sphere)
    rho = [0.1, 1.0]            # with and without microbuckling
    connectivity = [3.5]
    seeds = [0, 1]
    [models.params]             # other sphere parameters
    nodes = 49

The cells are fitted with ``u = A r^-n`` (`dvcpipe.fit.fit_cells` on
`dvcpipe.io.read_decay_table`); each cell's curve is divided by its fitted value at
``r_ref · a``. Each model (ρ × C) is the seed average of the sphere's in-plane ring
profiles, each divided by its value at ``r_ref`` (log–log interpolation; geometric mean),
drawn with the band exp(mean ± SD) of the seeds' log curves; its n is the mean over seeds
of the sphere's ``n_power``, with the SD and the standard error SD / sqrt(seeds). The
continuum references are the lines ``r^-2`` (3D linear elasticity) and ``r^-1`` (3D, zero
compression stiffness).

Public surface: `Config`, `ModelConfig`, `run` (the protocol of ``dvcpipe run``).

Outputs in ``out_dir``: ``models/<key>.json|.npz`` (one sphere run each, kept: a rerun only
computes missing ones; ``models.reuse`` lists directories whose identical runs are copied
instead of recomputed, e.g. those of ``pipelines/fig_sphere.toml``), ``comparison.csv``
(one row per cell, model and continuum line: source, label, n, n_sd, n_se, rho,
connectivity, runs; for a cell n_sd and n_se are the fit's standard error, for a model the
SD over its ``runs`` converged seeds and SD / sqrt(runs)), ``profiles.csv`` (the
normalised curves: source, label, r_over_a, u_norm), ``model_vs_data.png`` and (from
`dvcpipe.pipelines.run_pipeline`) ``config.resolved.json``; the runs are stored through
`dvcpipe.io.scenes.SceneStore`. As in the ``simulate`` kind, the derived table, curves and
figure are rebuilt from the stored runs on every invocation; the runs themselves are only
replaced with ``overwrite``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from dvcpipe.atomic import atomic_path, json_safe
from dvcpipe.batch import Task, run_tasks
from dvcpipe.errors import InputError
from dvcpipe.fit import fit_cells
from dvcpipe.fit.options import FitOptions
from dvcpipe.io import read_decay_table
from dvcpipe.io.scenes import SceneStore
from dvcpipe.network.scenes import sphere
from dvcpipe.pipelines.config import from_mapping
from dvcpipe.plots.decay import save_figure
from dvcpipe.plots.scenes import plot_model_vs_data

__all__ = ["Config", "ModelConfig", "run"]


@dataclass(frozen=True)
class ModelConfig:
    """The sphere runs: every combination of `rho`, `connectivity` and `seeds`.

    Attributes
    ----------
    rho, connectivity : list of float
    seeds : list of int
    params : dict
        Other `dvcpipe.network.scenes.sphere.Params` fields, shared by all runs.
    reuse : list of Path
        Directories of stored sphere runs (e.g. the ``runs/`` of a ``simulate`` pipeline of
        scene ``sphere``): a run stored there with exactly the same parameters is copied
        instead of recomputed. Directories that do not exist are skipped.
    """

    rho: list[float] = field(default_factory=lambda: [0.1, 1.0])
    connectivity: list[float] = field(default_factory=lambda: [3.5])
    seeds: list[int] = field(default_factory=lambda: [0])
    params: dict[str, Any] = field(default_factory=dict)
    reuse: list[Path] = field(default_factory=list)


@dataclass(frozen=True)
class Config:
    """Schema of a ``kind = "compare"`` pipeline file.

    Attributes
    ----------
    kind : "compare"
    data : Path
        Decay table (``cell, r_um, u_um``).
    cell_radius_um : float
        Cell radius a (µm) that scales the measured r.
    r_ref : float
        Normalisation radius in units of a, inside every cell's measured range.
    fit : FitOptions
        Options of the cells' decay fits (`dvcpipe.fit.fit_cells`).
    models : ModelConfig
    """

    kind: Literal["compare"] = "compare"
    data: Path = Path("data/fibroblasts_fibrin_3d.csv")
    cell_radius_um: float = 10.0
    r_ref: float = 3.0
    fit: FitOptions = field(default_factory=FitOptions)
    models: ModelConfig = field(default_factory=ModelConfig)

    def __post_init__(self) -> None:
        if not self.cell_radius_um > 0:
            raise InputError(f"cell_radius_um must be > 0, got {self.cell_radius_um}")
        if not self.r_ref > 1.0:
            raise InputError(f"r_ref must be > 1 (units of a), got {self.r_ref}")
        fixed = {"rho", "connectivity", "seed"} & set(self.models.params)
        if fixed:
            raise InputError(f"models.params must not set {', '.join(sorted(fixed))}; "
                             "they are the lists models.rho, models.connectivity, "
                             "models.seeds")
        if not (self.models.rho and self.models.connectivity and self.models.seeds):
            raise InputError("models.rho, models.connectivity and models.seeds must not "
                             "be empty")
        model_runs(self)


def model_runs(config: Config) -> list[tuple[str, dict]]:
    """``[(key, plain sphere params), ...]``, validated against the sphere's ``Params``."""
    out = []
    m = config.models
    for rho in m.rho:
        for c in m.connectivity:
            for seed in m.seeds:
                values = {**m.params, "rho": rho, "connectivity": c, "seed": seed}
                params = from_mapping(sphere.Params, values, "models")
                key = f"sphere__C-{c:g}__rho-{rho:g}__seed-{seed}"
                out.append((key, json_safe(params)))
    return out


def run(config: Config, out_dir: Path, *, overwrite: bool = False,
        scheduler: str | None = None, workers: int | None = None,
        progress: bool = True) -> dict:
    """Fit the cells, run (or resume) the sphere models, write table and figure.

    Returns
    -------
    dict
        ``cells``, ``models``, ``computed``, ``reused``, ``unconverged``, ``n_cells_mean``
        and the paths
        ``table``, ``profiles``, ``figure``.
    """
    table = read_decay_table(config.data)
    decay = fit_cells(table, config.fit)
    a, r_ref = config.cell_radius_um, config.r_ref
    cells, rows, curves = {}, [], []
    for _, fit in decay.fits.iterrows():
        sub = table[table["cell"] == fit["cell"]]
        r = sub["r_um"].to_numpy(float) / a
        if not r.min() <= r_ref <= r.max():
            raise InputError(f"r_ref = {r_ref} a lies outside cell {fit['cell']}'s "
                             f"measured range {r.min():.3g}–{r.max():.3g} a")
        u = sub["u_um"].to_numpy(float) / (fit["A"] * (r_ref * a) ** -fit["n"])
        cells[str(fit["cell"])] = (r, u, float(fit["n"]))
        rows.append({"source": "cell", "label": str(fit["cell"]), "n": float(fit["n"]),
                     "n_sd": float(fit["n_stderr"]), "n_se": float(fit["n_stderr"]),
                     "rho": np.nan, "connectivity": np.nan, "runs": 1})
    out_dir = Path(out_dir)
    store = SceneStore(out_dir / "models")
    todo = model_runs(config)
    done = set() if overwrite else store.done(dict(todo))
    reused = store.reuse(config.models.reuse, {k: p for k, p in todo if k not in done},
                         scene="sphere")
    done |= reused
    computed = run_tasks([Task(key, _sphere_task, (params,)) for key, params in todo],
                         is_done=lambda key: key in done, on_result=store.save,
                         scheduler=scheduler, workers=workers, progress=progress,
                         desc="compare: sphere models")
    results = {key: store.load(key) for key, _ in todo}

    models, unconverged = {}, 0
    for rho in config.models.rho:
        for c in config.models.connectivity:
            group = [res for res in results.values()
                     if res.params["rho"] == rho and res.params["connectivity"] == c]
            good = [res for res in group if res.scalars["converged"]]
            unconverged += len(group) - len(good)
            if not good:
                continue
            r, u, lo, hi = _normalised_band(
                [(res.arrays["r"], res.arrays["u"]) for res in good], r_ref)
            n = np.array([res.scalars["n_power"] for res in good], dtype=np.float64)
            n_sd = float(n.std(ddof=1)) if n.size > 1 else np.nan
            label = f"sphere C = {c:g}, ρ = {rho:g}" + (" (microbuckling)" if rho < 1 else "")
            models[label] = (r, u, float(n.mean()), lo, hi, n_sd)
            rows.append({"source": "model", "label": label, "n": float(n.mean()),
                         "n_sd": n_sd, "n_se": n_sd / np.sqrt(n.size),
                         "rho": rho, "connectivity": c, "runs": len(good)})
    for p, name in ((2.0, "continuum 3D linear elastic, r^-2"),
                    (1.0, "continuum 3D without compression stiffness, r^-1")):
        rows.append({"source": "continuum", "label": name, "n": p, "n_sd": 0.0, "n_se": 0.0,
                     "rho": np.nan, "connectivity": np.nan, "runs": 0})
    for source, group in (("cell", cells), ("model", models)):
        for label, (r, u, *_) in group.items():
            curves.extend({"source": source, "label": label, "r_over_a": ri, "u_norm": ui}
                          for ri, ui in zip(r, u, strict=True))

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"table": out_dir / "comparison.csv", "profiles": out_dir / "profiles.csv",
             "figure": out_dir / "model_vs_data.png"}
    with atomic_path(paths["table"]) as tmp:
        pd.DataFrame(rows).to_csv(tmp, index=False)
    with atomic_path(paths["profiles"]) as tmp:
        pd.DataFrame(curves).to_csv(tmp, index=False)
    save_figure(plot_model_vs_data(cells, models, r_ref=r_ref), paths["figure"])
    return {"cells": len(cells), "models": len(models), "computed": len(computed),
            "reused": len(reused),
            "unconverged": unconverged, "n_cells_mean": float(decay.fits["n"].mean()),
            **{k: str(v) for k, v in paths.items()}}


def _normalised_band(curves: list[tuple[np.ndarray, np.ndarray]], r_ref: float):
    """Seed ensemble of profiles, each normalised to 1 at `r_ref`, on the first one's radii.

    Returns ``r, u, lo, hi``: the geometric mean of the normalised curves and the band
    exp(mean ± SD) of their logarithms (lo = hi = u for one curve).
    """
    r0 = np.asarray(curves[0][0], dtype=np.float64)
    logs = []
    for r, u in curves:
        r, u = np.asarray(r, dtype=np.float64), np.asarray(u, dtype=np.float64)
        good = np.isfinite(u) & (u > 0)
        log_u = np.interp(np.log(r0), np.log(r[good]), np.log(u[good]))
        logs.append(log_u - np.interp(np.log(r_ref), np.log(r0), log_u))
    logs = np.asarray(logs)
    mean = logs.mean(axis=0)
    sd = logs.std(axis=0, ddof=1) if len(logs) > 1 else np.zeros_like(mean)
    return r0, np.exp(mean), np.exp(mean - sd), np.exp(mean + sd)


def _sphere_task(params: dict):
    """Worker: one sphere run from plain parameters, without its in-memory network."""
    return sphere.simulate(from_mapping(sphere.Params, params)).stripped()
