"""Displacement-series results on disk: zarr v3 directory stores and ``.npz`` files.

Public surface
--------------
DisplacementStore(path, n_times, *, attrs=None, overwrite=False)
    Incremental, resumable writing: ``store.write(k, field)`` as each time point finishes;
    ``store.done`` / ``store.finished()`` on a rerun say what is already there. Holds the
    store's write lock until ``close()`` (or the end of a ``with`` block).
write_displacements(path, fields, *, attrs=None, overwrite=False) -> Path
    Write a whole series at once, atomically.
read_displacements(path, *, partial=False) -> list[DisplacementField]
    Read a series back; each field's ``info`` carries the store's attributes.
read_store_attrs(path) -> dict
    Only the attributes (what the run was, which time points are done); no lock needed.

Layout (both formats; T = number of input stacks - 1, entry k is stack k+1 against stack 0):

=============  ======================  ==============================================
name           shape, dtype            meaning
=============  ======================  ==============================================
u              (T, 3, Z, Y, X) f4      (uz, uy, ux) in µm; NaN where invalid/not done
grid_z/y/x     (Z,) (Y,) (X,) f8       grid-point positions in µm (reference)
valid          (T, Z, Y, X) bool       measured points
quality        (T, Z, Y, X) f4         correlation peak height
sd             (T, 3, Z, Y, X) f4      predicted standard deviation of (uz, uy, ux), µm
                                       (format /4; NaN where invalid or not carried)
=============  ======================  ==============================================

Attributes (zarr: the root group's attributes; npz: the JSON string ``attrs_json``) hold the
caller's `attrs` (voxel size, settings, input files, ...) plus ``dvcpipe`` (format and
package version), ``n_times``, ``stack_index`` (k -> k + 1), ``done`` (finished k),
``converged`` and ``iterations`` per time point (None until done), ``time_info`` (each
field's own ``info``, made JSON-safe: non-finite floats become null), ``checksums`` (per
finished time point, the sha256 of the little-endian bytes of its ``u``, ``valid`` and
``quality``, and of its ``sd`` where the field carried one, every NaN hashed as the one
quiet NaN; under ``"grid"``, those of
``grid_z/y/x``), ``geometry`` (per time point, the field's ``voxel_size`` (dz, dy, dx)
µm and ``volume_shape`` (nz, ny, nx) voxels, or None where the field carried none) and
``resolved_settings`` (per time point, the field's `dvcpipe.dvc.ResolvedSettings` but its
voxel size, which is the geometry's: window and spacing in voxels and every other setting;
None where the field carried none). Reading gives each field back its ``voxel_size``,
``volume_shape``, ``settings`` and ``sd`` (None where the time point has no ``sd``
checksum: the field carried none, or the store is older).

Older stores still read. Formats before ``dvcpipe.displacements/4`` have no ``sd``
(their fields read with ``sd`` None; a resumed one stays without it); ``/1`` has no
checksums and no geometry; ``/1`` and ``/2`` keep the settings only in each field's
``info["settings"]`` (``window`` and ``spacing`` in voxels, ``voxel_size`` and the other
settings, as `dvcpipe.dvc.correlate` recorded them): the typed settings are built from that
record (the spacing from the grid where it is missing), and the record keeps only what they
do not hold. Stores written before the grid was checksummed are read without checking it.

Safety
------
One writer at a time: a `DisplacementStore` holds ``<path>.lock`` (`dvcpipe.io.lock`) from
construction to `DisplacementStore.close`; a second writer on the same path gets an
`InputError` naming the process that holds it, and a lock left by a killed run is taken
over. Readers take no lock. Every read checks the grid and the time points it returns
against their checksums: a missing, truncated or altered chunk raises `InputError` ("store
... is damaged: time point k ..." or "... the grid ...") instead of coming back as NaN or
as shifted positions. NaNs are hashed as one bit pattern, because zarr does not write a
chunk that equals its fill value (NaN) and reads it back as its own NaN.

A time point counts as finished only once ``done`` lists it, which is written after its data:
the zarr attributes file and the npz file are each replaced atomically, so an interrupted
run leaves a store that resumes exactly where it stopped. A store whose attributes differ from
the new run's is never extended (InputError unless ``overwrite``).

``overwrite`` of an existing store builds the new one beside it (``.<stem>.new<suffix>``)
and swaps it in only once every time point is written (`dvcpipe.atomic.swap_in`): a run
that fails or is killed half-way leaves the old store whole (the half-built one is removed
by the next writer of that path). A store reached through a symbolic link is written
through it: the link's target is replaced, the link kept.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dvcpipe import __version__
from dvcpipe.atomic import (
    atomic_dir,
    atomic_path,
    check_outputs_free,
    json_plain,
    json_safe,
    os_error_reason,
    real_target,
    swap_in,
)
from dvcpipe.dvc.field import DisplacementField
from dvcpipe.dvc.settings import ResolvedSettings
from dvcpipe.errors import InputError
from dvcpipe.io.lock import StoreLock

__all__ = [
    "DisplacementStore",
    "read_displacements",
    "read_store_attrs",
    "write_displacements",
]

_FORMAT = "dvcpipe.displacements/4"
# /1: no checksums, no geometry; /1 and /2: the settings only in ``info["settings"]``.
_OLD_FORMATS = ("dvcpipe.displacements/1", "dvcpipe.displacements/2")
# Before /4: no ``sd`` array.
_READABLE = (_FORMAT, "dvcpipe.displacements/3", *_OLD_FORMATS)
_RESERVED = ("dvcpipe", "n_times", "stack_index", "done", "converged", "iterations",
             "time_info", "checksums", "geometry", "resolved_settings")
_REQUIRED = _RESERVED[:7]  # what every format version has
_DATA = (("u", "<f4"), ("valid", "|b1"), ("quality", "<f4"))
_SD = "sd"  # optional per time point: stored as <f4, checksummed where a field carried it
_GRID = ("grid_z", "grid_y", "grid_x")


def _normalise(attrs: Mapping[str, Any]) -> dict[str, Any]:
    # The JSON round trip makes a fresh run's attributes compare equal to stored ones.
    return json_plain(attrs)


def _differing_keys(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the entries that differ between two nested mappings."""
    out = []
    for key in sorted(set(a) | set(b)):
        va, vb = a.get(key), b.get(key)
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += _differing_keys(va, vb, f"{prefix}{key}.")
        elif va != vb:
            out.append(f"{prefix}{key}")
    return out


def _store_format(path: Path, *, any_dir: bool = False) -> str:
    """"zarr" or "npz" from the suffix (or, with `any_dir`, any directory is zarr)."""
    suffix = path.suffix.lower()
    if suffix == ".zarr" or (any_dir and path.is_dir()):
        return "zarr"
    if suffix == ".npz":
        return "npz"
    raise InputError(f"{path}: results must be a .zarr directory or an .npz file")


class DisplacementStore:
    """A displacement series on disk, written one time point at a time.

    Parameters
    ----------
    path : path-like
        ``*.zarr`` (zarr v3 directory store) or ``*.npz``.
    n_times : int
        Number of time points T (input stacks - 1).
    attrs : mapping, optional
        JSON-able description of the run (voxel size, settings, input files, ...). An
        existing store is resumed only if its attributes and `n_times` equal these.
    overwrite : bool
        Replace an existing store. The new one is built beside it and replaces it only
        once every time point is written; until then the old one is read and kept.

    Raises
    ------
    InputError
        Unsupported suffix; an existing store (or other file) at `path` that belongs to a
        different run, unless `overwrite`; another process writing to `path`; a damaged
        npz file.

    Notes
    -----
    The store holds the write lock of `path` from construction until `close` (also called
    on leaving a ``with`` block, on garbage collection and at exit). Use it as a context
    manager so an error releases the lock at once::

        with DisplacementStore("run.zarr", n_times, attrs=attrs) as store:
            for k, field in results:
                store.write(k, field)
    """

    def __init__(self, path: str | os.PathLike, n_times: int, *,
                 attrs: Mapping[str, Any] | None = None, overwrite: bool = False):
        self.path = Path(path)
        self.format = _store_format(self.path)
        self.n_times = int(n_times)
        if self.n_times < 1:
            raise InputError(f"{self.path}: a displacement series needs at least one time "
                             "point (two stacks)")
        self.attrs = _normalise(attrs or {})
        clash = sorted(set(self.attrs) & set(_RESERVED))
        if clash:
            raise ValueError(f"attribute names reserved by the store: {clash}")
        self._meta: dict[str, Any] | None = None
        self._arrays: dict[str, np.ndarray] | None = None  # npz: the whole file in memory
        dest = real_target(self.path)
        stage = dest.with_name(f".{dest.stem}.new{dest.suffix}")
        # Writes go to `_where`: the store itself, or while overwriting, the stage beside it.
        self._dest, self._where = dest, dest
        self._lock = StoreLock(dest).acquire()
        try:
            # Only a writer holding this lock builds the stage: one found now is left over.
            _remove(stage)
            foreign = _not_a_store(dest, self.format)
            if foreign:
                # --overwrite replaces the path whole: never a directory of other files.
                raise InputError(f"{self.path} exists and {foreign}; write the output to a "
                                 "new path (--overwrite replaces only a dvcpipe store)")
            if dest.exists() and overwrite:
                self._where = stage
            elif dest.exists():
                meta = _read_meta(dest, self.format)
                self._check_same_run(meta)
                self._meta = meta
                if self.format == "npz":
                    self._arrays = _load_npz_arrays(dest, meta)
        except BaseException:
            self._lock.release()
            raise

    def close(self) -> None:
        """Release the write lock. Reading stays possible; writing does not.

        An overwrite left unfinished (a failed write, Ctrl-C) removes its half-built
        store here, while the lock is still held; the old store was never touched.
        """
        try:
            if self._where != self._dest:
                # Best effort: a failure here must not hide the error that stopped the run.
                with contextlib.suppress(OSError):
                    _remove(self._where)
                self._where, self._meta, self._arrays = self._dest, None, None
        finally:
            self._lock.release()

    def __enter__(self) -> DisplacementStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_same_run(self, meta: dict[str, Any]) -> None:
        old = {k: v for k, v in meta.items() if k not in _RESERVED}
        differ = _differing_keys(old, self.attrs)
        if meta["n_times"] != self.n_times:
            differ.insert(0, f"n_times ({meta['n_times']} vs {self.n_times})")
        if meta["dvcpipe"].get("version") != __version__:
            differ.insert(0, f"dvcpipe version ({meta['dvcpipe'].get('version')})")
        if differ:
            raise InputError(f"{self.path} holds results of a different run (differs in: "
                             f"{', '.join(differ)}); pass --overwrite to replace it")

    @property
    def done(self) -> tuple[int, ...]:
        """Indices k of the time points already stored, ascending."""
        return tuple(sorted(self._meta["done"])) if self._meta else ()

    @property
    def complete(self) -> bool:
        """Whether every time point is stored."""
        return len(self.done) == self.n_times

    def is_done(self, k: int) -> bool:
        """Whether time point `k` is stored."""
        return k in self.done

    def read(self, k: int) -> DisplacementField:
        """The stored field of time point `k` (which must be done)."""
        if k not in self.done:
            raise KeyError(f"time point {k} is not in {self.path}")
        return _read_fields(self._where, self.format, [k], self._meta, self._arrays)[0]

    def finished(self) -> dict[int, DisplacementField]:
        """``{k: field}`` for every stored time point."""
        if not self.done:
            return {}
        fields = _read_fields(self._where, self.format, list(self.done), self._meta,
                              self._arrays)
        return dict(zip(self.done, fields, strict=True))

    def write(self, k: int, field: DisplacementField) -> None:
        """Store time point `k` and mark it done (data first, then the mark).

        While overwriting, the write that completes the new store swaps it in.
        """
        k = int(k)
        if not 0 <= k < self.n_times:
            raise IndexError(f"time point {k} out of range 0..{self.n_times - 1}")
        if not self._lock.held:
            raise ValueError(f"{self.path}: the store is closed for writing")
        if self._meta is None:
            self._create(field)
        else:
            self._check_grid(field)
        meta = _with_time(self._meta, k, field)
        try:
            if self.format == "zarr":
                _zarr_write_time(self._where, k, field, meta)
            else:
                arrays = _npz_put(self._arrays, k, field)
                _npz_save(self._where, arrays, meta)
                self._arrays = arrays
            self._meta = meta
            if self._where != self._dest and self.complete:
                swap_in(self._where, self._dest)
                self._where = self._dest
        except OSError as exc:
            # A full disk's error names no file (or a temporary one): name the store.
            raise OSError(exc.errno, os_error_reason(exc), str(self.path)) from exc

    def _create(self, field: DisplacementField) -> None:
        meta = _new_meta(self.attrs, self.n_times, field.grid)
        if self.format == "zarr":
            with atomic_dir(self._where) as tmp:
                _zarr_create(tmp, self.n_times, field.grid, meta)
        else:
            self._arrays = _npz_empty(self.n_times, field.grid)
            _npz_save(self._where, self._arrays, meta)
        self._meta = meta

    def _check_grid(self, field: DisplacementField) -> None:
        grid = _read_grid(self._where, self.format, self._arrays)
        _verify_grid(self.path, grid, self._meta)
        same = all(g.shape == f.shape and np.allclose(g, f, rtol=1e-9, atol=1e-9)
                   for g, f in zip(grid, field.grid, strict=True))
        if not same:
            raise ValueError(f"{self.path}: the field's grid {field.shape} differs from the "
                             f"store's {tuple(len(g) for g in grid)}")


def write_displacements(path: str | os.PathLike, fields: Sequence[DisplacementField], *,
                        attrs: Mapping[str, Any] | None = None,
                        overwrite: bool = False) -> Path:
    """Write a displacement series in one go; the file or directory appears only when complete.

    Parameters
    ----------
    path : path-like
        ``*.zarr`` or ``*.npz``.
    fields : sequence of DisplacementField
        Entry k: stack k+1 against stack 0; all on one grid.
    attrs : mapping, optional
        JSON-able run description stored as attributes.
    overwrite : bool
        Replace an existing output.

    Returns
    -------
    Path
    """
    path = Path(path)
    fmt = _store_format(path)
    fields = list(fields)
    check_outputs_free([path], overwrite)
    foreign = _not_a_store(real_target(path), fmt)
    if foreign:
        raise InputError(f"{path} exists and {foreign}; write the output to a new path "
                         "(--overwrite replaces only a dvcpipe store)")
    if not fields:
        raise InputError(f"{path}: no displacement fields to write")
    attrs = _normalise(attrs or {})
    clash = sorted(set(attrs) & set(_RESERVED))
    if clash:
        raise ValueError(f"attribute names reserved by the store: {clash}")
    meta = _new_meta(attrs, len(fields), fields[0].grid)
    for k, f in enumerate(fields):
        if f.shape != fields[0].shape or not all(
                np.allclose(a, b) for a, b in zip(f.grid, fields[0].grid, strict=True)):
            raise ValueError(f"field {k} is on a different grid than field 0")
        meta = _with_time(meta, k, f)
    with StoreLock(real_target(path)):
        if fmt == "zarr":
            with atomic_dir(path) as tmp:
                _zarr_create(tmp, len(fields), fields[0].grid, meta)
                for k, f in enumerate(fields):
                    _zarr_write_time(tmp, k, f)
        else:
            arrays = _npz_empty(len(fields), fields[0].grid)
            for k, f in enumerate(fields):
                arrays = _npz_put(arrays, k, f)
            _npz_save(path, arrays, meta)
    return path


def read_displacements(path: str | os.PathLike, *,
                       partial: bool = False) -> list[DisplacementField]:
    """Read a displacement series written by `DisplacementStore` / `write_displacements`.

    Parameters
    ----------
    path : path-like
        ``*.zarr`` directory or ``*.npz`` file.
    partial : bool
        Return the finished time points of an incomplete (interrupted) store instead of
        raising.

    Returns
    -------
    list of DisplacementField
        In time order. ``info`` holds the field's own info (JSON-safe), plus
        ``stack_index`` (k + 1: the deformed stack entry k compares with stack 0),
        ``converged``, ``iterations`` and ``attrs`` (the store's attributes, including the
        reserved ones).

    Raises
    ------
    InputError
        Missing path, not a dvcpipe store, or incomplete without `partial`.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    fmt = _store_format(path, any_dir=True)
    meta = _read_meta(path, fmt)
    done = sorted(meta["done"])
    if len(done) < meta["n_times"] and not partial:
        raise InputError(f"{path}: holds {len(done)} of {meta['n_times']} time points (an "
                         "interrupted run?); rerun it to finish, or read with partial=True")
    arrays = _load_npz_arrays(path, meta) if fmt == "npz" else None
    return _read_fields(path, fmt, done, meta, arrays) if done else []


def read_store_attrs(path: str | os.PathLike) -> dict[str, Any]:
    """The attributes of a displacement store (the caller's and the reserved ones).

    Raises
    ------
    InputError
        Missing path, or not a dvcpipe displacement store.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    return _read_meta(path, _store_format(path, any_dir=True))


# ----------------------------------------------------------------------------- metadata

def _new_meta(attrs: dict[str, Any], n_times: int, grid) -> dict[str, Any]:
    return {
        **attrs,
        "dvcpipe": {"format": _FORMAT, "version": __version__},
        "n_times": n_times,
        "stack_index": list(range(1, n_times + 1)),
        "done": [],
        "converged": [None] * n_times,
        "iterations": [None] * n_times,
        "time_info": {},
        "checksums": {"grid": _grid_digests(grid)},
        "geometry": [None] * n_times,
        "resolved_settings": [None] * n_times,
    }


def _sha256(array: np.ndarray, dtype: str) -> str:
    """sha256 of `array`'s bytes as `dtype` (little-endian, C order), every NaN the same.

    zarr skips a chunk equal to its fill value (NaN) and reads it back as its own NaN, so
    an all-NaN time point would come back with other bits than were written.
    """
    a = np.ascontiguousarray(array, dtype=dtype)
    if a.dtype.kind == "f":
        a = np.where(np.isnan(a), np.array(np.nan, dtype=dtype), a)
    return hashlib.sha256(a).hexdigest()


def _digests(arrays: Mapping[str, np.ndarray]) -> dict[str, str]:
    """The checksum of each data array of one time point (``sd`` where it is given)."""
    sums = {name: _sha256(arrays[name], dtype) for name, dtype in _DATA}
    if arrays.get(_SD) is not None:
        sums[_SD] = _sha256(arrays[_SD], "<f4")
    return sums


def _holds_sd(meta: dict[str, Any]) -> bool:
    """Whether the store has an ``sd`` array (format /4 on)."""
    return meta["dvcpipe"].get("format") == _FORMAT


def _has_sd(meta: dict[str, Any], k: int) -> bool:
    """Whether time point `k` was written with an ``sd``."""
    return _SD in ((meta.get("checksums") or {}).get(str(k)) or {})


def _stored_sd(field: DisplacementField, meta: dict[str, Any]) -> np.ndarray | None:
    """What of the field's ``sd`` the store keeps: None in a store without the array."""
    sd = getattr(field, "sd", None)
    return sd if sd is not None and _holds_sd(meta) else None


def _grid_digests(grid) -> dict[str, str]:
    """The checksum of each grid coordinate array (positions in µm, float64)."""
    return {name: _sha256(g, "<f8") for name, g in zip(_GRID, grid, strict=True)}


def _verify_grid(path: Path, grid, meta: dict[str, Any]) -> None:
    expected = meta.get("checksums", {}).get("grid")
    if expected is None:  # a store from before the grid was checksummed
        return
    got = _grid_digests(grid)
    bad = [name for name in _GRID if got[name] != expected.get(name)]
    if bad:
        raise InputError(f"store {path} is damaged: the grid ({', '.join(bad)} "
                         f"differ{'s' if len(bad) == 1 else ''} from the checksum recorded "
                         "when it was written: a grid file is missing or altered); rerun "
                         "with --overwrite or delete it")


def _geometry(field: DisplacementField) -> dict[str, Any] | None:
    # Fields from before DisplacementField carried its geometry have neither attribute.
    vs = getattr(field, "voxel_size", None)
    shape = getattr(field, "volume_shape", None)
    if vs is None and shape is None:
        return None
    return {"voxel_size": None if vs is None else [float(v) for v in vs],
            "volume_shape": None if shape is None else [int(n) for n in shape]}


def _settings_record(field: DisplacementField) -> dict[str, Any] | None:
    """The field's resolved settings, JSON-safe, without the voxel size (the geometry's)."""
    settings = getattr(field, "settings", None)
    if settings is None:
        return None
    record = json_safe(settings)
    del record["voxel_size"]
    return record


def _with_time(meta: dict[str, Any], k: int, field: DisplacementField) -> dict[str, Any]:
    info = json_safe(field.info)
    iterations = info.get("iterations")
    meta = json.loads(json.dumps(meta))  # a deep copy, as stored
    meta["done"] = sorted(set(meta["done"]) | {k})
    meta["converged"][k] = bool(field.converged)
    meta["iterations"][k] = iterations if isinstance(iterations, int) else None
    meta["time_info"][str(k)] = info
    meta["checksums"][str(k)] = _digests(
        {"u": field.u, "valid": field.valid, "quality": field.quality,
         _SD: _stored_sd(field, meta)})
    meta["geometry"][k] = _geometry(field)
    # A store of an older format resumed: its earlier time points have no entry.
    meta.setdefault("resolved_settings", [None] * meta["n_times"])[k] = _settings_record(field)
    return meta


def _check_meta(meta: Any, path: Path) -> dict[str, Any]:
    ok = (isinstance(meta, dict) and isinstance(meta.get("dvcpipe"), dict)
          and meta["dvcpipe"].get("format") in _READABLE
          and all(k in meta for k in _REQUIRED))
    if not ok:
        raise InputError(f"{path}: not a dvcpipe displacement store "
                         "(pass --overwrite to replace it)")
    return meta


def _read_meta(path: Path, fmt: str) -> dict[str, Any]:
    if fmt == "zarr":
        import zarr

        try:
            group = zarr.open_group(path, mode="r")
            meta = dict(group.attrs)
        except Exception as exc:  # not a zarr store, or a damaged one
            raise InputError(f"{path}: not a readable zarr store ({type(exc).__name__}); "
                             "pass --overwrite to replace it") from None
        return _check_meta(meta, path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            meta = json.loads(str(npz["attrs_json"][()]))
    except Exception as exc:  # not an npz, or an npz from elsewhere
        raise InputError(f"{path}: not a dvcpipe displacement file ({type(exc).__name__}); "
                         "pass --overwrite to replace it") from None
    return _check_meta(meta, path)


def _damaged(path: Path, k: int | str, detail: str) -> InputError:
    return InputError(f"store {path} is damaged: time point {k} ({detail}); rerun with "
                      "--overwrite or delete it")


def _field_info(meta: dict[str, Any], k: int) -> dict[str, Any]:
    info = dict(meta["time_info"].get(str(k), {}))
    info.update(stack_index=meta["stack_index"][k],
                converged=meta["converged"][k], iterations=meta["iterations"][k],
                attrs={key: v for key, v in meta.items() if key != "time_info"})
    return info


def _make_field(grid, data: dict[str, np.ndarray], info: dict[str, Any],
                geometry: dict[str, Any] | None,
                settings: ResolvedSettings | None) -> DisplacementField:
    extra = {name: tuple(value) for name, value in (geometry or {}).items()
             if name in ("voxel_size", "volume_shape") and value is not None}
    if settings is not None:
        extra["settings"] = settings
    if data.get(_SD) is not None:
        extra[_SD] = data[_SD]
    declared = {f.name for f in dataclasses.fields(DisplacementField)}
    field = DisplacementField(grid=grid, u=data["u"], quality=data["quality"],
                              valid=data["valid"], info=info,
                              **{k: v for k, v in extra.items() if k in declared})
    # A DisplacementField from before it carried its geometry gets plain attributes.
    for name, value in extra.items():
        if name not in declared:
            setattr(field, name, value)
    return field


def _stored_settings(meta: dict[str, Any], k: int, info: dict[str, Any], grid,
                     geometry: dict[str, Any] | None) -> ResolvedSettings | None:
    """Time point `k`'s resolved settings: stored typed, or from an older store's record."""
    voxel_size = (geometry or {}).get("voxel_size")
    record = (meta.get("resolved_settings") or [None] * meta["n_times"])[k]
    if record is not None:
        return ResolvedSettings.from_record({**record, "voxel_size": voxel_size})
    if meta["dvcpipe"]["format"] not in _OLD_FORMATS:
        return None
    return _legacy_settings(info, grid, voxel_size)


def _legacy_settings(info: dict[str, Any], grid, voxel_size) -> ResolvedSettings | None:
    """Settings from ``info["settings"]`` of a store of format 1 or 2, which it then trims.

    Such a record has ``window`` (voxels) and ``voxel_size``, and as `dvcpipe.dvc.correlate`
    wrote it also ``spacing`` and the other settings; a spacing it lacks is the grid's.
    None where the record has no window or voxel size, or is not valid.
    """
    record = info.get("settings")
    if not isinstance(record, Mapping) or record.get("window") is None:
        return None
    voxel_size = voxel_size if voxel_size is not None else record.get("voxel_size")
    if voxel_size is None:
        return None
    spacing = record.get("spacing")
    if spacing is None:
        window = np.broadcast_to(np.asarray(record["window"]), (3,))
        # An axis of one grid point has no step: the automatic spacing, half the window.
        spacing = [max(1, round((g[1] - g[0]) / d)) if len(g) > 1 else max(1, round(w / 2))
                   for g, d, w in zip(grid, voxel_size, window, strict=True)]
    try:
        settings = ResolvedSettings.from_record({**record, "spacing": spacing,
                                                 "voxel_size": voxel_size})
    except (InputError, TypeError, ValueError):
        return None
    held = {f.name for f in dataclasses.fields(ResolvedSettings)}
    info["settings"] = {key: v for key, v in record.items() if key not in held}
    return settings


def _verify(path: Path, k: int, data: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    expected = meta.get("checksums", {}).get(str(k))
    if expected is None:  # a store from before checksums: nothing to compare with
        return
    got = _digests(data)
    bad = [name for name in got if got[name] != expected.get(name)]
    if bad:
        raise _damaged(path, k, f"{', '.join(bad)} differ{'s' if len(bad) == 1 else ''} from "
                       "the checksum recorded when it was written: a chunk file is missing "
                       "or altered")


def _read_fields(path: Path, fmt: str, ks: list[int], meta: dict[str, Any],
                 arrays: dict[str, np.ndarray] | None) -> list[DisplacementField]:
    if fmt == "zarr":
        import zarr

        group = zarr.open_group(path, mode="r")
        try:
            grid = tuple(np.asarray(group[name][...]) for name in _GRID)
        except Exception as exc:  # a grid array removed or unreadable
            raise _damaged(path, ks[0], f"cannot read the grid: {type(exc).__name__}") from None
    else:
        grid = tuple(arrays[name] for name in _GRID)
    _verify_grid(path, grid, meta)
    geometry = meta.get("geometry") or [None] * meta["n_times"]
    fields = []
    for k in ks:
        data = {}
        names = [name for name, _ in _DATA] + ([_SD] if _has_sd(meta, k) else [])
        for name in names:
            if fmt == "npz":
                if name not in arrays:
                    raise _damaged(path, k, f"array {name} missing from the file")
                data[name] = arrays[name][k]
                continue
            try:
                data[name] = np.asarray(group[name][k])
            except Exception as exc:  # a truncated or overwritten chunk fails to decode
                raise _damaged(path, k, f"cannot read {name}: {type(exc).__name__}: "
                               f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
        _verify(path, k, data, meta)
        info = _field_info(meta, k)
        settings = _stored_settings(meta, k, info, grid, geometry[k])
        fields.append(_make_field(grid, data, info, geometry[k], settings))
    return fields


def _read_grid(path: Path, fmt: str, arrays: dict[str, np.ndarray] | None):
    if fmt == "npz":
        return tuple(arrays[name] for name in _GRID)
    import zarr

    group = zarr.open_group(path, mode="r")
    return tuple(np.asarray(group[name][...]) for name in _GRID)


def _not_a_store(path: Path, fmt: str) -> str | None:
    """Why `path` cannot be a store of format `fmt` (a plain directory...), else None.

    Only the layout is looked at; a store with damaged contents is still a store, and
    ``--overwrite`` may replace it.
    """
    if not path.exists():
        return None
    if fmt == "npz":
        return "is a directory, not an .npz store" if path.is_dir() else None
    if not path.is_dir():
        return "is a file, not a .zarr store"
    if any(path.iterdir()) and not (path / "zarr.json").is_file():
        return "is a directory that holds no zarr store (no zarr.json)"
    return None


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


# ----------------------------------------------------------------------------- zarr

def _zarr_create(path: Path, n_times: int, grid, meta: dict[str, Any]) -> None:
    import zarr

    shape = tuple(len(g) for g in grid)
    group = zarr.open_group(path, mode="w", zarr_format=3, attributes=meta)
    # One chunk per time point: finishing a time point writes only its own chunks.
    group.create_array("u", shape=(n_times, 3, *shape), chunks=(1, 3, *shape),
                       dtype="float32", fill_value=np.nan)
    group.create_array("quality", shape=(n_times, *shape), chunks=(1, *shape),
                       dtype="float32", fill_value=np.nan)
    group.create_array("valid", shape=(n_times, *shape), chunks=(1, *shape),
                       dtype="bool", fill_value=False)
    for name, g in zip(_GRID, grid, strict=True):
        arr = group.create_array(name, shape=g.shape, dtype="float64", fill_value=np.nan,
                                 attributes={"unit": "µm"})
        arr[...] = g
    group.create_array(_SD, shape=(n_times, 3, *shape), chunks=(1, 3, *shape),
                       dtype="float32", fill_value=np.nan)
    group["u"].attrs.update({"unit": "µm", "components": ["uz", "uy", "ux"]})
    group[_SD].attrs.update({"unit": "µm", "components": ["sd_uz", "sd_uy", "sd_ux"]})


def _zarr_write_time(path: Path, k: int, field: DisplacementField,
                     meta: dict[str, Any] | None = None) -> None:
    """Write time point `k`'s chunks, then (if given) `meta`, which marks it done."""
    import zarr

    group = zarr.open_group(path, mode="r+")
    group["u"][k] = field.u
    group["quality"][k] = field.quality
    group["valid"][k] = field.valid
    if _SD in group:
        sd = getattr(field, "sd", None)
        group[_SD][k] = np.nan if sd is None else sd
    if meta is not None:
        # zarr's local store replaces the attributes file atomically.
        group.attrs.put(meta)


# ----------------------------------------------------------------------------- npz

def _npz_empty(n_times: int, grid) -> dict[str, np.ndarray]:
    shape = tuple(len(g) for g in grid)
    return {
        "u": np.full((n_times, 3, *shape), np.nan, dtype=np.float32),
        "quality": np.full((n_times, *shape), np.nan, dtype=np.float32),
        "valid": np.zeros((n_times, *shape), dtype=bool),
        _SD: np.full((n_times, 3, *shape), np.nan, dtype=np.float32),
        **{name: np.asarray(g, dtype=np.float64) for name, g in zip(_GRID, grid, strict=True)},
    }


def _npz_put(arrays: dict[str, np.ndarray], k: int,
             field: DisplacementField) -> dict[str, np.ndarray]:
    out = {name: a.copy() if name in ("u", "quality", "valid", _SD) else a
           for name, a in arrays.items()}
    out["u"][k] = field.u
    out["quality"][k] = field.quality
    out["valid"][k] = field.valid
    if _SD in out:
        sd = getattr(field, "sd", None)
        out[_SD][k] = np.nan if sd is None else sd
    return out


def _npz_save(path: Path, arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        np.savez_compressed(tmp, attrs_json=np.array(json.dumps(json_safe(meta))), **arrays)


def _load_npz_arrays(path: Path, meta: dict[str, Any]) -> dict[str, np.ndarray]:
    names = ("u", "quality", "valid", *_GRID)
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [name for name in names if name not in npz.files]
            arrays = {name: npz[name] for name in names if name not in missing}
            if _holds_sd(meta) and _SD in npz.files:
                arrays[_SD] = npz[_SD]
    except Exception as exc:  # a member whose bytes fail their zip CRC, or a cut-off file
        first = sorted(meta["done"])[0] if meta["done"] else 0
        raise _damaged(path, first, f"cannot read its arrays: {type(exc).__name__}: "
                       f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
    if missing:
        first = sorted(meta["done"])[0] if meta["done"] else 0
        raise _damaged(path, first, f"array(s) {', '.join(missing)} missing from the file")
    shape = (meta["n_times"], *(len(arrays[g]) for g in _GRID))
    if arrays["u"].shape != (shape[0], 3, *shape[1:]) or arrays["valid"].shape != shape \
            or arrays["quality"].shape != shape or arrays.get(_SD, arrays["u"]).shape != \
            arrays["u"].shape:
        raise _damaged(path, sorted(meta["done"])[0] if meta["done"] else 0,
                       "array shapes do not match the grid and n_times")
    return arrays
