"""Atomic writes: a temporary file beside the target, then `os.replace`.

A reader never sees a half-written result, and a failure leaves any earlier file untouched.
A target that is a symbolic link is written through: its target is replaced, the link kept.

The checks every command makes before it computes anything live here too:
`check_output_dir` (an output directory is a directory or does not exist yet),
`check_outputs_free` (existing outputs need ``--overwrite``), `check_inputs_untouched` (no
output may be, contain or lie inside an input) and `check_writable` (the output's directory
takes a file). And the one JSON normaliser: `json_safe` makes any result writable (NaN
becomes null), `json_plain` gives it as it reads back from the file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dvcpipe.errors import InputError

__all__ = [
    "atomic_dir",
    "atomic_path",
    "check_inputs_untouched",
    "check_output_dir",
    "check_outputs_free",
    "check_writable",
    "json_plain",
    "json_safe",
    "os_error_advice",
    "os_error_reason",
    "real_target",
    "replaced_dir",
    "swap_in",
    "write_json",
]


def real_target(path: str | os.PathLike) -> Path:
    """`path`, or where it points if it is a symbolic link (so the link survives a rewrite)."""
    path = Path(path)
    return Path(os.path.realpath(path)) if path.is_symlink() else path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success rename it onto `path`.

    Parameters
    ----------
    path : path-like
        Final destination. Its parent directory is created if needed.
    suffix : str, optional
        Suffix of the temporary file (some writers pick a format from it); defaults to the
        suffix of `path`.

    Yields
    ------
    Path
        Where the caller writes. Removed if the block raises.
    """
    path = real_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=path.suffix if suffix is None else suffix,
        dir=path.parent,
    )
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        # mkstemp creates 0600; give the result the permissions a plain open() would.
        if tmp.exists():
            tmp.chmod(0o666 & ~_umask())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _naming(exc, path) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary directory beside `path`; on success it replaces `path`.

    An existing `path` is removed only after the new one is complete (`swap_in`).
    """
    path = real_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    with _discarded_on_failure(tmp, path):
        yield tmp
        swap_in(tmp, path)


@contextlib.contextmanager
def _discarded_on_failure(tmp: Path, path: Path) -> Iterator[None]:
    """Remove the half-built directory `tmp` if the block fails (Ctrl-C too).

    An `OSError` is raised again as one about `path`, the output the user named.
    """
    try:
        yield
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise _naming(exc, path) from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# The file `dvcpipe.pipelines.run_pipeline` writes last into a run directory: its presence
# marks a directory as one dvcpipe wrote, which ``--overwrite`` may replace whole.
RUN_MARK = "config.resolved.json"


@contextlib.contextmanager
def replaced_dir(path: str | os.PathLike, overwrite: bool, *,
                 outputs: Iterable[str] = (),
                 inputs: Iterable[str | os.PathLike | None] = ()) -> Iterator[Path]:
    """Build an output directory beside `path` and put it in place once it is complete.

    The block writes every output into the yielded directory. On success:

    - `path` missing or empty: the new directory is renamed to `path`;
    - `path` holding an earlier run (only names among `outputs` and `RUN_MARK`, and
      hidden files) and `overwrite`: it is replaced whole (`swap_in`), so no file of the
      old run survives beside the new ones;
    - `path` holding other files and none of `outputs`: each new entry is moved in, the
      other files are left alone.

    On failure (or Ctrl-C) the half-built directory is removed and `path` is as it was.

    Parameters
    ----------
    path : path-like
        The output directory.
    overwrite : bool
        Whether an earlier run's outputs may be replaced.
    outputs : iterable of str
        Names the run writes at the top of `path` (beside `RUN_MARK`).
    inputs : iterable of path-like or None
        The run's inputs. One may lie in `path` (a store beside the analysis of it): it is
        then a file dvcpipe did not write, and is kept. One that is, or lies inside, an
        output name would be replaced.

    Raises
    ------
    InputError
        Before the block runs: `path` is, or lies inside, an input; an input would be
        replaced (above); `path` is a file; it holds outputs and not `overwrite`; or, with
        `overwrite`, it holds outputs beside files dvcpipe did not write (replacing it whole
        would delete them).
    """
    path = real_target(path)
    names = {*outputs, RUN_MARK}
    inputs = [p for p in inputs if p is not None]
    check_inputs_untouched([path], inputs, contain=False)
    for given in inputs:
        real = _resolved(given)
        if real.is_relative_to(_resolved(path)):
            top = real.relative_to(_resolved(path)).parts[0]
            if top in names:
                raise InputError(f"output {path / top} would overwrite the input {given}; "
                                 "write the output somewhere else")
    check_output_dir(path)
    present = sorted(p.name for p in path.iterdir()) if path.is_dir() else []
    ours = [n for n in present if n in names]
    if ours and not overwrite:
        raise InputError(f"output exists: {', '.join(str(path / n) for n in ours)} (pass "
                         "--overwrite to replace it)")
    # Hidden entries (.DS_Store and the like) go with the directory; named files do not.
    foreign = [n for n in present if n not in names and not n.startswith(".")]
    whole = bool(ours) and not foreign
    if ours and not whole:
        raise InputError(f"--out {path} holds files dvcpipe did not write "
                         f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}) "
                         "beside earlier outputs; --overwrite replaces the directory whole: "
                         "write to a new directory, or move those files out")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".new", dir=path.parent))
    with _discarded_on_failure(tmp, path):
        yield tmp
        if not present or whole:
            if not present and path.is_dir():
                path.rmdir()  # empty: a rename cannot replace a directory on every system
            swap_in(tmp, path)
        else:
            for item in tmp.iterdir():
                os.replace(item, path / item.name)
            tmp.rmdir()


def _naming(exc: OSError, path: Path) -> OSError:
    """`exc` as the same kind of error about `path`, the output the user asked for.

    A disk-full error from ``write`` names no file, and one about the temporary file
    names a path the user never gave.
    """
    return OSError(exc.errno, os_error_reason(exc), str(path))


def swap_in(new: str | os.PathLike, path: str | os.PathLike) -> Path:
    """Put the complete file or directory `new` at `path`, then delete what was there.

    `new` must lie in the same directory as the target (a rename, never a copy). A file
    replaces a file in one `os.replace`. A directory first moves the old one aside to
    ``.<name>.old``; if `new` cannot follow, the old one is moved back, so `path` ends up
    holding either the old result or the new one, whole. A symbolic link at `path` keeps
    pointing where it did: its target is replaced.

    Returns
    -------
    Path
        Where `new` now lies (the link's target for a link).
    """
    new, path = Path(new), real_target(path)
    if not new.is_dir() or not path.exists():
        os.replace(new, path)
        return path
    old = path.with_name(f".{path.name}.old")
    _remove(old)
    os.replace(path, old)
    try:
        os.replace(new, path)
    except BaseException:
        os.replace(old, path)
        raise
    _remove(old)
    return path


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def check_output_dir(path: str | os.PathLike) -> None:
    """Raise `InputError` if `path`, where an output directory goes, exists and is not one."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InputError(f"output {path} exists and is not a directory")


def check_outputs_free(paths: list[Path], overwrite: bool) -> None:
    """Raise `InputError` if any of `paths` exists and `overwrite` is false."""
    if overwrite:
        return
    taken = [str(p) for p in paths if Path(p).exists()]
    if taken:
        raise InputError(
            f"output exists: {', '.join(taken)} (pass --overwrite to replace it)"
        )


def _resolved(path: str | os.PathLike) -> Path:
    return Path(os.path.realpath(os.path.abspath(path)))


def check_inputs_untouched(outputs: Iterable[str | os.PathLike | None],
                           inputs: Iterable[str | os.PathLike | None], *,
                           contain: bool = True) -> None:
    """Raise `InputError` if writing `outputs` could replace or delete any of `inputs`.

    An output may not be an input, lie inside one (a directory store given as input), or,
    with `contain`, hold one: an output directory is replaced whole by ``--overwrite``.
    Paths are compared after resolving symbolic links. None entries are skipped.

    Parameters
    ----------
    outputs, inputs : iterables of path-like or None
    contain : bool
        Also refuse an output that contains an input (false where the caller writes only
        named files into an existing directory and never replaces it).
    """
    ins = [(Path(p), _resolved(p)) for p in inputs if p is not None]
    for out in (o for o in outputs if o is not None):
        target = _resolved(out)
        for given, real in ins:
            if real == target:
                how = "it is that input"
            elif target.is_relative_to(real):
                how = "it lies inside that input"
            elif contain and real.is_relative_to(target):
                how = "it contains that input"
            else:
                continue
            raise InputError(f"output {out} would overwrite the input {given} ({how}); "
                             "write the output somewhere else")


def check_writable(path: str | os.PathLike) -> None:
    """Raise `InputError` unless a file can be created where `path` is to be written.

    Tried in the nearest existing directory of `path` (itself if it is a directory, else
    its parent or the first ancestor that exists) by creating and removing a temporary
    file, so a read-only directory, a read-only file system or a full disk is reported
    before any computing starts.
    """
    path = real_target(path)
    where = path if path.is_dir() else path.parent
    while not where.exists() and where != where.parent:
        where = where.parent
    try:
        fd, probe = tempfile.mkstemp(prefix=".dvcpipe-probe.", dir=where)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {os_error_reason(exc)}; "
                         f"{os_error_advice(exc)}") from None
    os.close(fd)
    os.unlink(probe)


def os_error_reason(exc: OSError) -> str:
    """A short reason for a failed file operation: the system's text, or the error's."""
    return exc.strerror or str(exc) or type(exc).__name__


def os_error_advice(exc: OSError) -> str:
    """What a user can do about a failed write, from its errno."""
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return "free some disk space or write the output to another disk"
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "write the output to a directory you may write to (or fix its permissions)"
    return "check the path and the disk, or write the output somewhere else"


def json_safe(obj: Any) -> Any:
    """A JSON-serialisable copy of `obj`.

    numpy values become Python numbers and lists, tuples and sets lists, dataclasses dicts,
    paths strings, non-finite floats None (JSON ``null``, never the string ``"nan"``), and
    any other object its ``repr``.
    """
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: json_safe(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, list | tuple | set | frozenset):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return repr(obj)


def json_plain(obj: Any) -> Any:
    """`obj` as it reads back from the JSON file `write_json` writes it to.

    Only dicts with string keys, lists, numbers, strings, booleans and None: it compares
    equal to what ``json.load`` gives for the file (a recorded configuration against the
    one a rerun would record), and is a plain copy to store as attributes.

    Examples
    --------
    >>> json_plain({"window": (32, 32, 32), 1: np.float32(0.5), "sd": float("nan")})
    {'window': [32, 32, 32], '1': 0.5, 'sd': None}
    """
    return json.loads(json.dumps(json_safe(obj)))


def write_json(path: str | os.PathLike, data: Any, *, indent: int = 2) -> Path:
    """Write `data` as JSON to `path` atomically (`json_safe` first: NaN becomes null).

    Returns
    -------
    Path
        The file written.
    """
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(json_safe(data), indent=indent) + "\n")
    return path
