"""A pipeline's run directory: free for its outputs, finished for a configuration, its record.

`dvcpipe.pipelines.run_pipeline` writes ``config.resolved.json`` into the run directory
last, once the run has succeeded (`RunDirectory.write_resolved`), and is the only writer of
it. The file reruns the analysis, and marks the directory as a finished run of that very
configuration: the ``collection`` and ``study`` kinds test it before running a member again
(`RunDirectory.finished`).

Public surface
--------------
RunDirectory(path)
    ``check_free(outputs, overwrite)``, ``finished(config, resolve, ...) -> bool`` and
    ``write_resolved(config) -> Path``.
RESOLVED_CONFIG, SUMMARY
    The names of the resolved configuration and of a kind's summary in a run directory.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from dvcpipe.atomic import RUN_MARK, check_output_dir, check_outputs_free, json_plain, write_json

__all__ = ["RESOLVED_CONFIG", "SUMMARY", "RunDirectory"]

RESOLVED_CONFIG = RUN_MARK
SUMMARY = "summary.json"

# A record or summary that cannot be read back, or is not of the shape `resolve` takes (one
# written by an older version, or by another kind), marks a run that is not finished.
_UNREADABLE = (OSError, ValueError, KeyError, TypeError)


class RunDirectory:
    """The output directory of one pipeline run (it need not exist yet).

    Parameters
    ----------
    path : path-like

    Examples
    --------
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as tmp:
    ...     run = RunDirectory(tmp)
    ...     before = run.finished({"kind": "decay", "n_boot": 20})
    ...     _ = run.write_resolved({"kind": "decay", "n_boot": 20})
    ...     before, run.finished({"kind": "decay", "n_boot": 20}), run.finished({"n_boot": 50})
    (False, True, False)
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDirectory({os.fspath(self.path)!r})"

    @property
    def resolved_config(self) -> Path:
        """Where the resolved configuration of the run is recorded."""
        return self.path / RESOLVED_CONFIG

    def check_free(self, outputs: Iterable[str] = (), overwrite: bool = False) -> None:
        """Raise `InputError` unless `outputs` may be written here.

        The path must be a directory or not exist yet (`dvcpipe.atomic.check_output_dir`),
        and no name of `outputs` in it may exist, unless `overwrite`
        (`dvcpipe.atomic.check_outputs_free`). With no `outputs`, only the former.
        """
        check_output_dir(self.path)
        check_outputs_free([self.path / name for name in outputs], overwrite)

    def finished(
        self,
        config: Any,
        resolve: Callable[[Any, dict[str, Any]], Any] | None = None,
        *,
        needs: Iterable[str] = (),
        agrees: Callable[[Any, Any, dict[str, Any]], bool] | None = None,
    ) -> bool:
        """Whether this directory holds the finished outputs of `config`.

        ``config.resolved.json`` is written only after a run succeeded; it must hold what
        `run_pipeline` would record for `config` now: `config` itself or, for a kind that
        records what its run decided from the data (the paths placed, the noise measured),
        ``resolve(config, summary)`` with the ``summary.json`` recorded here.

        Parameters
        ----------
        config : Config
            The kind's validated configuration.
        resolve : callable, optional
            The kind's ``resolve(config, summary) -> Config``; None for a kind that
            records its configuration as it is.
        needs : iterable of str
            Files (relative to the directory) that must be there too, e.g. those the
            caller reads next.
        agrees : callable, optional
            ``agrees(config, resolved, summary) -> bool``, with `resolve`: whether what
            ``resolve`` filled in from the record agrees with `config` (a record that
            fills in a setting matches any configuration that leaves it to the data,
            also one that asks for another).

        Returns
        -------
        bool
            False also where a file is missing or unreadable.
        """
        if not all((self.path / name).is_file() for name in needs):
            return False
        try:
            recorded = json.loads(self.resolved_config.read_text())
            expected = config
            if resolve is not None:
                summary = json.loads((self.path / SUMMARY).read_text())
                expected = resolve(config, summary)
                if agrees is not None and not agrees(config, expected, summary):
                    return False
        except _UNREADABLE:
            return False
        return recorded == json_plain(expected)

    def write_resolved(self, config: Any) -> Path:
        """Record `config` as ``config.resolved.json``, atomically; returns the file.

        Called by `run_pipeline` once the run has succeeded, and by no one else.
        """
        return write_json(self.resolved_config, config)
