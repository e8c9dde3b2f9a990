"""Pipeline kind ``simulate``: a sweep of network-model runs of one scene.

A TOML file such as ``pipelines/fig3_circle.toml``::

    kind = "simulate"
    scene = "circle"            # a key of dvcpipe.network.scenes.SCENES

    [params]                    # scene parameters shared by every run
    resolution = 2.0

    [sweep]                     # every combination of these lists is one run
    connectivity = [2.5, 3, 4, 8]
    rho = [0.1, 1.0]
    law = ["bilinear", "wlc"]
    seed = [0, 1, 2]

    [plot]
    x = "connectivity"          # the swept parameter on the figure's horizontal axis

An ensemble that needs more seeds in part of the sweep (where networks scatter) is written
as several grids, ``[[sweep]]`` tables that list the same parameters in the same order; the
runs are the union of their products (a run two grids share is run once)::

    [[sweep]]                   # above rigidity percolation: seeds agree closely
    connectivity = [6, 8]
    rho = [0.1, 1.0]
    seed = [0, 1, 2]
    [[sweep]]                   # near it: ten seeds for a mean ± SE
    connectivity = [3, 4, 5]
    rho = [0.1, 1.0]
    seed = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]

``reuse = ["../results/all/fig3_circle/runs"]`` lists directories of stored runs (of the
same scene) whose runs with exactly the parameters asked for are copied instead of
recomputed.

Public surface: `Config` (the file's schema), `run(config, out_dir, ...)` (the protocol of
``dvcpipe run``), `runs(config)` (the expanded list of ``(key, params)``),
`format_summary(summary)` (the terminal table ``dvcpipe simulate`` prints).

Outputs in ``out_dir``:

``runs/<key>.json`` + ``runs/<key>.npz``
    One run each (`dvcpipe.io.scenes.SceneStore`), written as the run finishes; a rerun
    skips the keys stored with the same parameters (resume) and refuses ones stored with
    other parameters unless ``overwrite`` (then every run is recomputed).
``runs.csv``
    One row per run: swept parameters, convergence, exponents, strain summary.
``summary.csv``
    Mean, SD and standard error (SD / sqrt(seeds)) over seeds of the converged runs of
    ``n_power``, ``n_finite``, ``n_radial`` and the scene's own numbers (its module's
    ``SUMMARY``, e.g. the two-cell tether numbers) for each combination of the other swept
    parameters, with the number of runs, of converged seeds (``seeds``) and of unconverged
    runs.
``n_vs_<x>.png``
    For scenes with a u(r) profile: the exponents against `plot.x` (mean ± SD over seeds)
    beside the ring-averaged u(r) curves (`dvcpipe.plots.network.plot_sweep`).
``<figure>.png``
    The scene's own figures (`dvcpipe.plots.scenes.scene_figures`: strain maps, ν versus
    strain, ...).
``config.resolved.json``
    The validated configuration (written by `dvcpipe.pipelines.run_pipeline`, last).

The derived tables and the figure are rebuilt from every stored run on each invocation.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from dvcpipe.atomic import atomic_path, json_safe
from dvcpipe.batch import Task, run_tasks
from dvcpipe.errors import InputError
from dvcpipe.io.scenes import SceneStore
from dvcpipe.network.scenes import get_scene
from dvcpipe.pipelines.config import from_mapping
from dvcpipe.plots.decay import save_figure
from dvcpipe.plots.network import plot_sweep
from dvcpipe.plots.scenes import scene_figures

__all__ = ["Config", "PlotConfig", "format_summary", "run", "runs"]

# Exponents aggregated over seeds in summary.csv.
_EXPONENTS = ("n_power", "n_finite", "n_radial")


@dataclass(frozen=True)
class PlotConfig:
    """Figure options: `x` is the swept parameter on the horizontal axis."""

    x: str = "connectivity"


@dataclass(frozen=True)
class Config:
    """Schema of a ``kind = "simulate"`` pipeline file.

    Attributes
    ----------
    kind : "simulate"
    scene : str
        Scene name (`dvcpipe.network.scenes.SCENES`).
    params : dict
        Scene parameters shared by every run (the scene's ``Params`` fields).
    sweep : dict of lists, or list of them
        Swept scene parameters; the runs are the Cartesian product, in file order. A list
        of such grids (``[[sweep]]``, each naming the same parameters in the same order)
        runs the union of their products.
    reuse : list of Path
        Directories of stored runs of this scene; a run stored there with exactly the
        parameters asked for is copied instead of recomputed (missing directories are
        skipped).
    plot : PlotConfig
    """

    kind: Literal["simulate"] = "simulate"
    scene: str = "circle"
    params: dict[str, Any] = field(default_factory=dict)
    sweep: dict[str, list[Any]] | list[dict[str, list[Any]]] = field(default_factory=dict)
    reuse: list[Path] = field(default_factory=list)
    plot: PlotConfig = field(default_factory=PlotConfig)

    def __post_init__(self) -> None:
        fields = {f.name for f in dataclasses.fields(get_scene(self.scene).Params)}
        grids = _grids(self)
        if not grids:
            raise InputError("'sweep' is an empty list of grids")
        names = list(grids[0])
        for i, grid in enumerate(grids):
            where = "sweep" if isinstance(self.sweep, dict) else f"sweep[{i}]"
            if list(grid) != names:
                raise InputError(f"'{where}' sweeps {', '.join(grid) or 'nothing'}; every "
                                 f"[[sweep]] grid must list {', '.join(names)} in this order")
            for key, values in grid.items():
                if not values:
                    raise InputError(f"'{where}.{key}' is an empty list")
        for table, keys in (("params", self.params), ("sweep", names)):
            for key in keys:
                if key not in fields:
                    raise InputError(f"unknown scene parameter '{table}.{key}' for scene "
                                     f"{self.scene!r}; allowed: {', '.join(sorted(fields))}")
        both = set(self.params) & set(names)
        if both:
            raise InputError(f"parameter(s) {', '.join(sorted(both))} given in both "
                             "'params' and 'sweep'")
        if self.plot.x not in names:
            raise InputError(f"'plot.x' = {self.plot.x!r} is not a swept parameter; "
                             f"swept: {', '.join(names) or 'none'}")
        runs(self)  # every combination must be a valid parameter set


def swept(config: Config) -> list[str]:
    """The swept parameter names, in file order."""
    grids = _grids(config)
    return list(grids[0]) if grids else []


def _grids(config: Config) -> list[dict[str, list[Any]]]:
    return [config.sweep] if isinstance(config.sweep, dict) else list(config.sweep)


def runs(config: Config) -> list[tuple[str, Any]]:
    """Expand the sweep: ``[(key, params), ...]`` with the scene's validated ``Params``.

    The grids' products in file order; a combination that an earlier grid already gave is
    not repeated.
    """
    params_cls = get_scene(config.scene).Params
    out: dict[str, Any] = {}
    for grid in _grids(config):
        names = list(grid)
        keys = []
        for values in itertools.product(*(grid[k] for k in names)):
            combo = dict(zip(names, values, strict=True))
            where = "sweep(" + ", ".join(f"{k}={v!r}" for k, v in combo.items()) + ")"
            try:
                params = from_mapping(params_cls, {**config.params, **combo}, where)
            except InputError as exc:
                if str(exc).startswith(("unknown key", "missing", "'")):
                    raise
                raise InputError(f"{where}: {exc}") from None
            keys.append(_run_key(combo))
            out.setdefault(keys[-1], params)
        if len(set(keys)) != len(keys):
            raise InputError("the sweep lists repeat a value: two runs would share a key")
    return list(out.items())


def run(config: Config, out_dir: Path, *, overwrite: bool = False,
        scheduler: str | None = None, workers: int | None = None,
        progress: bool = True) -> dict:
    """Run (or resume) the sweep and write the tables and the figure.

    Returns
    -------
    dict
        ``runs`` (total), ``computed`` (this time), ``resumed`` (already stored, or
        copied: ``reused`` of them), ``unconverged``, and the output paths ``runs_csv``,
        ``summary_csv``, ``figure``.
    """
    out_dir = Path(out_dir)
    store = SceneStore(out_dir / "runs")
    todo = runs(config)
    plain = {key: json_safe(p) for key, p in todo}
    stored = set() if overwrite else store.done(plain)
    reused = store.reuse(config.reuse, {k: p for k, p in plain.items() if k not in stored},
                         scene=config.scene)
    stored |= reused
    tasks = [Task(key, _simulate_task, (config.scene, plain[key])) for key, _ in todo]
    computed = run_tasks(tasks, is_done=lambda key: key in stored, on_result=store.save,
                         scheduler=scheduler, workers=workers, progress=progress,
                         desc=f"simulate {config.scene}")
    results = {key: store.load(key) for key, _ in todo}
    table = _runs_table(results, swept(config))
    summary = _summary_table(table, swept(config), _summarised(config.scene))
    paths = {"runs_csv": out_dir / "runs.csv", "summary_csv": out_dir / "summary.csv"}
    with atomic_path(paths["runs_csv"]) as tmp:
        table.to_csv(tmp, index=False)
    with atomic_path(paths["summary_csv"]) as tmp:
        summary.to_csv(tmp, index=False)
    paths.update(_figures(config, table, results, out_dir))
    return {"runs": len(todo), "computed": len(computed), "resumed": len(todo) - len(computed),
            "reused": len(reused),
            "unconverged": int((~table["converged"].astype(bool)).sum()),
            **{k: str(v) for k, v in paths.items()}}


def format_summary(summary: dict[str, Any]) -> str:
    """A terminal table of a sweep: the exponents' mean ± SD over seeds per combination.

    Parameters
    ----------
    summary : dict
        What `run` returns (it names ``summary.csv``).
    """
    table = pd.read_csv(summary["summary_csv"])
    cols = [c for c in table.columns if not c.endswith(("_mean", "_sd", "_se"))]
    view = table[cols].copy()
    for name in (e for e in _EXPONENTS if f"{e}_mean" in table.columns):
        view[name] = [_mean_sd(m, sd) for m, sd in
                      zip(table[f"{name}_mean"], table[f"{name}_sd"], strict=True)]
    reused = f" ({summary['reused']} copied)" if summary.get("reused") else ""
    lines = [f"{summary['runs']} runs: {summary['computed']} computed, "
             f"{summary['resumed']} resumed{reused}, {summary['unconverged']} unconverged",
             view.to_string(index=False) if len(view) else "(no runs)",
             "exponents: mean ± SD over seeds of the converged runs (no SD for one run)"]
    if summary["unconverged"]:
        lines.append("WARNING: some runs did not converge; they are left out of the means "
                     "(runs.csv, column 'converged').")
    outputs = [v for k, v in summary.items() if isinstance(v, str) and k != "summary_csv"]
    lines.append("wrote " + ", ".join([summary["summary_csv"], *outputs]))
    return "\n".join(lines)


def _mean_sd(mean: float, sd: float) -> str:
    """``mean ± sd`` to two decimals (the spread over seeds is a few hundredths at least)."""
    if not np.isfinite(mean):
        return "–"
    return f"{mean:.2f}" + (f" ± {sd:.2f}" if np.isfinite(sd) else "")


def _figures(config: Config, table, results: dict, out_dir: Path) -> dict[str, Path]:
    """Draw the sweep's figures and return their paths by name.

    The decay-power figure (scenes with a u(r) profile) and the scene's own figures
    (`dvcpipe.plots.scenes.scene_figures`).
    """
    figures = {}
    profiles = {k: (r.arrays["r"], r.arrays["u"]) for k, r in results.items()
                if "r" in r.arrays and "u" in r.arrays}
    if profiles:
        figures["figure"] = plot_sweep(table, profiles, x=config.plot.x)
    figures.update(scene_figures(config.scene, results))
    paths = {}
    for name, fig in figures.items():
        stem = f"n_vs_{config.plot.x}" if name == "figure" else name
        paths[name] = out_dir / f"{stem}.png"
        save_figure(fig, paths[name], dpi=150)
    return paths


def _simulate_task(scene: str, params: dict):
    """Worker: build the scene's Params from plain values, simulate, strip in-memory parts."""
    module = get_scene(scene)
    return module.simulate(from_mapping(module.Params, params)).stripped()


def _runs_table(results: dict, swept: list[str]):
    rows = []
    for key, res in results.items():
        row = {"key": key}
        row.update({k: _cell(res.params[k]) for k in swept})
        row.update(res.scalars)
        rows.append(row)
    return pd.DataFrame(rows)


def _summarised(scene: str) -> tuple[str, ...]:
    """The scalars aggregated over seeds: the exponents and the scene's own (``SUMMARY``)."""
    return _EXPONENTS + tuple(getattr(get_scene(scene), "SUMMARY", ()))


def _summary_table(table, swept: list[str], names: tuple[str, ...] = _EXPONENTS):
    groups = [k for k in swept if k != "seed"]
    ok = table[table["converged"].astype(bool)]
    rows = []
    for combo, sub in (table.groupby(groups, sort=False) if groups else [((), table)]):
        combo = combo if isinstance(combo, tuple) else (combo,)
        good = ok.loc[ok.index.intersection(sub.index)]
        row = dict(zip(groups, combo, strict=True))
        row["runs"] = len(sub)
        row["seeds"] = len(good)
        row["unconverged"] = len(sub) - len(good)
        for name in (e for e in names if e in table.columns):
            values = good[name].dropna()
            sd = values.std(ddof=1) if len(values) > 1 else float("nan")
            row[f"{name}_mean"] = values.mean()
            row[f"{name}_sd"] = sd
            row[f"{name}_se"] = sd / np.sqrt(len(values))
        rows.append(row)
    return pd.DataFrame(rows)


def _cell(value: Any) -> Any:
    return "-".join(map(str, value)) if isinstance(value, list | tuple) else value


def _run_key(combo: dict[str, Any]) -> str:
    parts = []
    for k, v in combo.items():
        text = _cell(v) if not isinstance(v, dict) else json.dumps(v, sort_keys=True)
        parts.append(f"{k}-{text}")
    return re.sub(r"[^A-Za-z0-9_.+\-=]+", "_", "__".join(parts)) or "run"
