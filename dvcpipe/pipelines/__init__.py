"""Declarative pipelines: a TOML file names its `kind` and holds the whole analysis.

Public surface
--------------
run_pipeline(source, out_dir, *, overwrite=False, scheduler=None, workers=None, progress=True,
             **kind_options)
    Run a pipeline file (read and validated here) or an already validated ``Config`` of a
    known kind; returns the kind's summary. The one writer of ``config.resolved.json``.
load_pipeline(path) -> (module, config)
    Only read and validate a file.
pipeline_module(config) -> module
    The kind's module of a validated ``Config``.
RunDirectory(path)
    A run's output directory: free for these outputs? finished for this configuration?
    (`dvcpipe.pipelines.rundir`).

A file's top-level ``kind = "<name>"`` selects the module ``dvcpipe.pipelines.<name>``,
which exposes a dataclass schema ``Config`` and ``run(config, out_dir, *, overwrite,
scheduler, workers, progress) -> dict``; a new kind needs only its module. Relative paths
inside the file are resolved against the file's directory. The resolved configuration
(absolute paths, every default filled in) is written beside the outputs as
``config.resolved.json`` by `run_pipeline` once the run has succeeded; kinds do not write it
(a kind that runs another, as the experiment runs the decay fit, does it through
`run_pipeline`).
``workers`` is the number of local worker processes (each run of a sweep, cell or time point
is one task).
A kind with a ``resolve(config, summary) -> Config`` records there what the run decided
from the data (e.g. where the paths went), so that rerunning the file reproduces the results.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
import pkgutil
import re
from pathlib import Path
from types import ModuleType
from typing import Any

from dvcpipe.errors import InputError
from dvcpipe.pipelines.config import from_mapping, read_toml
from dvcpipe.pipelines.rundir import RESOLVED_CONFIG, RunDirectory

__all__ = ["RESOLVED_CONFIG", "RunDirectory", "known_kinds", "load_pipeline", "pipeline_module",
           "run_pipeline"]

# Modules of this package that are not kinds.
_NOT_KINDS = {"config", "rundir", "experiment_config", "experiment_inputs"}


def known_kinds() -> list[str]:
    """Names of the pipeline kinds installed (modules of this package with a `Config`)."""
    names = [m.name for m in pkgutil.iter_modules(__path__)
             if not m.name.startswith("_") and m.name not in _NOT_KINDS]
    return sorted(names)


def _kind_module(kind: Any, path: Path) -> ModuleType:
    if not isinstance(kind, str) or not re.fullmatch(r"[a-z][a-z0-9_]*", kind):
        raise InputError(f"{path}: 'kind' must be a pipeline name such as "
                         f"{', '.join(map(repr, known_kinds()))}; got {kind!r}")
    if kind in _NOT_KINDS:
        raise InputError(f"{path}: unknown pipeline kind {kind!r}; known: "
                         f"{', '.join(known_kinds())}")
    name = f"dvcpipe.pipelines.{kind}"
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name != name:
            raise
        raise InputError(f"{path}: unknown pipeline kind {kind!r}; known: "
                         f"{', '.join(known_kinds())}") from None
    if not hasattr(module, "Config") or not hasattr(module, "run"):
        raise InputError(f"{path}: {name} is not a pipeline (it needs Config and run)")
    return module


def _resolve_paths(obj: Any, base: Path) -> Any:
    """Make every relative `Path` inside a (frozen) dataclass tree absolute against `base`."""
    if isinstance(obj, Path):
        return obj if obj.is_absolute() else (base / obj).resolve()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        changes = {f.name: _resolve_paths(getattr(obj, f.name), base)
                   for f in dataclasses.fields(obj) if f.init}
        return dataclasses.replace(obj, **changes)
    if isinstance(obj, list):
        return [_resolve_paths(v, base) for v in obj]
    if isinstance(obj, tuple):
        return tuple(_resolve_paths(v, base) for v in obj)
    if isinstance(obj, dict):
        return {k: _resolve_paths(v, base) for k, v in obj.items()}
    return obj


def load_pipeline(path: str | os.PathLike) -> tuple[ModuleType, Any]:
    """Read a pipeline file and validate it against its kind's schema.

    Returns
    -------
    (module, config)
        The kind's module and its `Config`, relative paths resolved against the file's
        directory.

    Raises
    ------
    InputError
        Unreadable TOML, missing or unknown `kind`, unknown keys or wrong types (the
        message names the dotted key).
    """
    path = Path(path)
    data = read_toml(path)
    if "kind" not in data:
        raise InputError(f"{path}: missing required key 'kind' (one of "
                         f"{', '.join(known_kinds())})")
    module = _kind_module(data["kind"], path)
    try:
        config = from_mapping(module.Config, data)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    return module, _resolve_paths(config, path.resolve().parent)


def pipeline_module(config: Any) -> ModuleType:
    """The module of the pipeline kind whose ``Config`` `config` is.

    Raises
    ------
    InputError
        `config` is not an instance of a known kind's ``Config``.
    """
    kind = getattr(config, "kind", None)
    module = _kind_module(kind, Path(f"<{type(config).__name__}>"))
    if not isinstance(config, module.Config):
        raise InputError(f"a {type(config).__name__} is not the Config of pipeline kind "
                         f"{kind!r}")
    return module


def run_pipeline(
    source: str | os.PathLike | Any,
    out_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    **kind_options: Any,
) -> dict[str, Any]:
    """Run a pipeline, writing its outputs and then ``config.resolved.json`` into `out_dir`.

    Parameters
    ----------
    source : path-like or Config
        A TOML file with a top-level ``kind`` (read with `load_pipeline`), or a validated
        ``Config`` of a known kind (e.g. built by a command from its options; its paths are
        taken as they are), or a ``config.resolved.json``.
    out_dir : path-like
        Output directory (created by the kind once its inputs check out).
    overwrite : bool
        Replace existing outputs.
    scheduler : str, optional
        dask.distributed scheduler address; default: local processes.
    workers : int, optional
        Number of local worker processes.
    progress : bool
        Show progress bars.
    **kind_options
        Further keyword arguments of the kind's ``run`` (e.g. the ``decay`` kind's
        ``table``, a decay table a command has already built).

    Returns
    -------
    dict
        The kind's summary.
    """
    if isinstance(source, str | os.PathLike):
        module, config = load_pipeline(source)
    else:
        module, config = pipeline_module(source), source
    run_dir = RunDirectory(out_dir)
    run_dir.check_free()
    summary = module.run(config, run_dir.path, overwrite=overwrite, scheduler=scheduler,
                         workers=workers, progress=progress, **kind_options)
    # Written last, after the run succeeded: it describes the outputs now in out_dir, and a
    # collection or study takes it as the mark of a finished member.
    resolve = getattr(module, "resolve", None)
    run_dir.write_resolved(resolve(config, summary) if resolve is not None else config)
    return summary
