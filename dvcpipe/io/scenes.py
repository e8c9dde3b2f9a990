"""Storage of network-scene results, one run per key, and the run store of the model sweeps.

Public surface
--------------
save_scene(result, stem)
    Write ``stem.npz`` (the arrays) then ``stem.json`` (scene, parameters, scalars; NaN as
    null), each atomically: an existing JSON marks a complete result.
load_scene(stem) -> SceneResult
    Read a result written by `save_scene` (no pickle).
SceneStore(directory)
    A directory of stored runs keyed by name: which keys are stored with the very
    parameters asked for (`done`; InputError for one stored with others), copying identical
    runs from other directories (`reuse`), `save` and `load`. The ``simulate`` and
    ``compare`` pipelines resume through it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from dvcpipe.atomic import atomic_path, json_plain, write_json
from dvcpipe.errors import InputError
from dvcpipe.network.scenes.result import SceneResult

__all__ = ["SceneStore", "load_scene", "save_scene"]


def _files(stem: str | os.PathLike) -> tuple[Path, Path]:
    stem = Path(stem)
    return stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".npz")


def save_scene(result: SceneResult, stem: str | os.PathLike) -> Path:
    """Store `result` as ``stem.npz`` + ``stem.json``; returns the JSON path.

    The in-memory network and solution are not stored. The JSON is written last, so that its
    presence marks a complete result.
    """
    json_path, npz_path = _files(stem)
    with atomic_path(npz_path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **result.arrays)
    return write_json(json_path, {"scene": result.scene, "params": result.params,
                                  "scalars": result.scalars}, indent=1)


def load_scene(stem: str | os.PathLike) -> SceneResult:
    """Read a result written by `save_scene`.

    Non-finite scalars come back as NaN (stored as null, or as the strings ``"nan"``,
    ``"inf"`` by earlier versions).
    """
    doc = _read_doc(_files(stem)[0])
    with np.load(_files(stem)[1], allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    scalars = {k: _scalar(v) for k, v in doc["scalars"].items()}
    return SceneResult(doc["scene"], doc["params"], scalars, arrays)


def _scalar(v: Any) -> Any:
    if v is None:
        return math.nan
    if v in ("nan", "inf", "-inf"):
        return float(v)
    return v


def _read_doc(path: Path) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
        missing = {"scene", "params", "scalars"} - set(doc)
        if missing:
            raise KeyError(", ".join(sorted(missing)))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: unreadable stored run ({exc}); pass --overwrite to "
                         "recompute it") from None
    return doc


class SceneStore:
    """Stored scene runs in one directory, ``<key>.json`` + ``<key>.npz`` each.

    Parameters
    ----------
    directory : path-like
        Created on the first `save`.

    Notes
    -----
    Parameters are compared as plain JSON values (`json_plain`), so that a tuple and the list
    it is stored as are equal, and so are a float and the integer JSON writes for it.
    """

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)

    def stem(self, key: str) -> Path:
        """Path of run `key` without its suffixes."""
        return self.directory / key

    def stored_params(self, key: str) -> dict[str, Any] | None:
        """The parameters run `key` is stored with, or None if it is not (completely) stored."""
        json_path, npz_path = _files(self.stem(key))
        if not (json_path.exists() and npz_path.exists()):
            return None
        return _read_doc(json_path)["params"]

    def done(self, wanted: Mapping[str, Mapping[str, Any]]) -> set[str]:
        """Keys of `wanted` (``key -> plain parameters``) stored with those very parameters.

        Raises
        ------
        InputError
            A key stored with other parameters (the message names them): resuming would mix
            two configurations in one output directory.
        """
        out = set()
        for key, params in wanted.items():
            stored = self.stored_params(key)
            if stored is None:
                continue
            want = _plain(params)
            if stored != want:
                diff = sorted(k for k in set(stored) | set(want)
                              if stored.get(k) != want.get(k))
                raise InputError(f"{self.stem(key)}.json was computed with other parameters "
                                 f"({', '.join(diff)}); pass --overwrite or use another "
                                 "--out")
            out.add(key)
        return out

    def reuse(self, sources: Iterable[str | os.PathLike],
              wanted: Mapping[str, Mapping[str, Any]], *, scene: str) -> set[str]:
        """Copy runs of `scene` stored in `sources` with parameters equal to a wanted key's.

        Parameters
        ----------
        sources : iterable of path-like
            Directories of stored runs (any key names); missing ones are skipped, and so are
            files that cannot be read.
        wanted : mapping
            ``key -> plain parameters`` still to compute.

        Returns
        -------
        set of str
            The keys now stored here (copied byte for byte, the JSON last).
        """
        want = {key: _plain(p) for key, p in wanted.items()}
        found: set[str] = set()
        for source in sources:
            source = Path(source)
            if not source.is_dir():
                continue
            for json_path in sorted(source.glob("*.json")):
                npz_path = json_path.with_suffix(".npz")
                if not npz_path.exists():
                    continue
                try:
                    doc = json.loads(json_path.read_text())
                except (OSError, ValueError):
                    continue
                if not isinstance(doc, dict) or doc.get("scene") != scene:
                    continue
                for key, params in want.items():
                    if key not in found and doc.get("params") == params:
                        self._copy(json_path, npz_path, key)
                        found.add(key)
        return found

    def _copy(self, json_path: Path, npz_path: Path, key: str) -> None:
        target_json, target_npz = _files(self.stem(key))
        for src, dst in ((npz_path, target_npz), (json_path, target_json)):
            with atomic_path(dst) as tmp:
                shutil.copyfile(src, tmp)

    def save(self, key: str, result: SceneResult) -> Path:
        """Store `result` as run `key` (`save_scene`)."""
        return save_scene(result, self.stem(key))

    def load(self, key: str) -> SceneResult:
        """Run `key` (`load_scene`)."""
        return load_scene(self.stem(key))


def _plain(params: Mapping[str, Any]) -> Any:
    return json_plain(params)
