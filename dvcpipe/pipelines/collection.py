"""Pipeline kind ``collection``: run a list of other pipeline files, in order.

A TOML file such as ``pipelines/all.toml``::

    kind = "collection"
    pipelines = ["fig3_circle.toml", "fig_sphere.toml", "model_vs_data.toml"]

Each member is validated first, then runs (its validated configuration) through
`dvcpipe.pipelines.run_pipeline` into ``out_dir/<member stem>/``,
one after the other, and fans its own work out (its runs, cells, time points) with the
collection's ``scheduler`` / ``workers``: locally on processes, or on a dask.distributed
cluster. A rerun resumes: a member whose ``config.resolved.json`` (written only after it
succeeded) matches its current configuration is skipped
(`dvcpipe.pipelines.rundir.RunDirectory.finished`), and an unfinished member keeps its
finished runs (the kinds ``simulate`` and ``compare`` store each run as it completes), so
only what is missing is computed. A member that fails does not stop the others; the failures are
raised together (`dvcpipe.batch.BatchError`) after ``collection.csv`` is written.

Public surface: `Config` and `run` (the protocol of ``dvcpipe run``).

Outputs in ``out_dir``: one directory per member, ``collection.csv`` (member, kind, status —
ok, failed or done before —, seconds, error) and ``config.resolved.json``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pandas as pd

from dvcpipe.atomic import atomic_path
from dvcpipe.batch import BatchError
from dvcpipe.errors import InputError
from dvcpipe.pipelines import load_pipeline, run_pipeline
from dvcpipe.pipelines.rundir import RunDirectory

__all__ = ["Config", "run"]


@dataclass(frozen=True)
class Config:
    """Schema of a ``kind = "collection"`` pipeline file.

    Attributes
    ----------
    kind : "collection"
    pipelines : list of Path
        Member pipeline files (relative to this file), run in this order; their stems must be
        distinct (they name the output directories).
    """

    kind: Literal["collection"] = "collection"
    pipelines: list[Path] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.pipelines:
            raise InputError("'pipelines' must list at least one pipeline file")
        stems = [Path(p).stem for p in self.pipelines]
        dup = sorted({s for s in stems if stems.count(s) > 1})
        if dup:
            raise InputError(f"'pipelines' has several files named {', '.join(dup)}; "
                             "their output directories would clash")


def run(config: Config, out_dir: Path, *, overwrite: bool = False,
        scheduler: str | None = None, workers: int | None = None,
        progress: bool = True) -> dict:
    """Run every member pipeline in order, resuming finished work.

    Returns
    -------
    dict
        ``members``, ``succeeded``, ``failed``, ``seconds`` and ``table`` (the path of
        ``collection.csv``).

    Raises
    ------
    InputError
        A member file is missing or does not validate (checked for all members before any
        runs, so a typo does not surface after hours of work).
    BatchError
        After all members ran, if any failed.
    """
    out_dir = Path(out_dir)
    kinds = {}
    for path in config.pipelines:
        module, member = load_pipeline(path)
        if module.__name__ == __name__:
            raise InputError(f"{path}: a collection cannot contain another collection")
        kinds[Path(path)] = (module, member)
    rows, failures = [], {}
    t_all = time.perf_counter()
    for path, (module, member) in kinds.items():
        kind = module.__name__.rsplit(".", 1)[-1]
        target = out_dir / path.stem
        t0 = time.perf_counter()
        error, status = "", "ok"
        if not overwrite and RunDirectory(target).finished(
                member, getattr(module, "resolve", None)):
            status = "done before"
        else:
            try:
                run_pipeline(member, target, overwrite=overwrite, scheduler=scheduler,
                             workers=workers, progress=progress)
            except (InputError, BatchError, RuntimeError, KeyError, ValueError) as exc:
                failures[path.stem] = exc
                error, status = f"{type(exc).__name__}: {exc}".splitlines()[0], "failed"
        rows.append({"member": path.stem, "kind": kind, "file": str(path), "status": status,
                     "seconds": round(time.perf_counter() - t0, 3), "error": error})
    table_path = out_dir / "collection.csv"
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(table_path) as tmp:
        pd.DataFrame(rows).to_csv(tmp, index=False)
    if failures:
        raise BatchError(failures)
    return {"members": len(rows), "succeeded": len(rows) - len(failures),
            "failed": len(failures),
            "done_before": sum(r["status"] == "done before" for r in rows),
            "seconds": time.perf_counter() - t_all, "table": str(table_path)}

