"""Declarative pipelines: a TOML file names its `kind` and holds the whole analysis.

Public surface
--------------
run_pipeline(path_or_config, out_dir, *, overwrite=False, scheduler=None, workers=None,
             progress=True)
    Read, validate and run a pipeline file (or run a validated config); returns the kind's
    summary, and writes ``config.resolved.json``.
load_pipeline(path) -> (module, config)
    Only read and validate it.

A file's top-level ``kind = "<name>"`` selects the module ``dvcpipe.pipelines.<name>``,
which exposes a dataclass schema ``Config`` and ``run(config, out_dir, *, overwrite,
scheduler, workers, progress) -> dict``; a new kind needs only its module. Relative paths
inside the file are resolved against the file's directory. The resolved configuration
(absolute paths, every default filled in) is written beside the outputs as
``config.resolved.json`` once the run has succeeded; a kind with a
``resolve(config, summary) -> Config`` records what the run decided from the data (e.g. where
the paths went) so that running the resolved file again reproduces the results.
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
from dvcpipe.io.atomic import write_json
from dvcpipe.pipelines.config import from_mapping, read_toml

__all__ = ["RESOLVED_CONFIG", "known_kinds", "load_pipeline", "run_pipeline"]

RESOLVED_CONFIG = "config.resolved.json"
_NOT_KINDS = {"config"}


def known_kinds() -> list[str]:
    """Names of the pipeline kinds installed (modules of this package with a `Config`)."""
    import dvcpipe.pipelines as pkg

    names = [m.name for m in pkgutil.iter_modules(pkg.__path__)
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


def run_pipeline(
    path: str | os.PathLike | Any,
    out_dir: str | os.PathLike,
    *,
    overwrite: bool = False,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the pipeline file `path`, writing its outputs into `out_dir`.

    Parameters
    ----------
    path : path-like or a kind's Config
        A TOML file (or ``config.resolved.json``) with a top-level ``kind``, or an already
        validated config object of a known kind.
    out_dir : path-like
        Output directory (created by the kind once its inputs check out).
    overwrite : bool
        Replace existing outputs.
    scheduler : str, optional
        dask.distributed scheduler address; default: local processes.
    workers : int, optional
        Local worker processes.
    progress : bool
        Show progress bars.

    Returns
    -------
    dict
        The kind's summary.
    """
    if dataclasses.is_dataclass(path) and not isinstance(path, type):
        config = path
        module = _kind_module(getattr(config, "kind", None), Path("<config>"))
    else:
        module, config = load_pipeline(path)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"output {out_dir} exists and is not a directory")
    summary = module.run(config, out_dir, overwrite=overwrite, scheduler=scheduler,
                         workers=workers, progress=progress)
    # Written last, after the run succeeded: it describes the outputs now in out_dir. A kind
    # that writes it itself gets the same content replaced atomically.
    resolve = getattr(module, "resolve", None)
    write_json(out_dir / RESOLVED_CONFIG,
               resolve(config, summary) if resolve is not None else config)
    return summary
