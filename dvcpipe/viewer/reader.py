"""napari layers from a displacement store; the npe2 reader hook; a viewer.

World coordinates are (t, z, y, x): t the time-point index, z, y, x in µm. Vectors follow
napari's convention, data of shape (N, 2, 4): ``data[:, 0]`` the position (t, z, y, x) of
each valid grid point, ``data[:, 1]`` the drawn direction (0, uz, uy, ux) times the stated
visibility factor. The quality is a (T, nz, ny, nx) image whose ``scale`` is the grid
spacing and ``translate`` the first grid point, so each pixel centre sits on its grid point.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.io import read_displacements, read_stack, read_store_attrs

__all__ = ["napari_get_reader", "show_store", "store_layers"]

LayerData = tuple[Any, dict[str, Any], str]

_INSTALL = 'pip install "dvcpipe[napari]"'


def _nice_floor(x: float) -> float:
    """The largest 1, 2 or 5 times a power of ten that is <= `x` (x > 0)."""
    decade = 10.0 ** math.floor(math.log10(x))
    return max(m * decade for m in (1.0, 2.0, 5.0) if m * decade <= x * (1 + 1e-12))


def _grid_step(g: np.ndarray, fallback: float) -> float:
    return float(np.mean(np.diff(g))) if len(g) > 1 else fallback


def visibility_factor(magnitudes: np.ndarray, spacing: Sequence[float]) -> float:
    """Factor that draws the 95th-percentile |u| about as long as the finest grid step.

    Rounded down to 1, 2 or 5 times a power of ten so the layer name can state it plainly;
    1 when there is nothing to scale.
    """
    mags = magnitudes[np.isfinite(magnitudes) & (magnitudes > 0)]
    if mags.size == 0:
        return 1.0
    return _nice_floor(min(spacing) / float(np.percentile(mags, 95)))


def _candidates(entry: Any, store: Path) -> tuple[list[Path], int | None]:
    """Where an ``inputs`` entry (a path string, or a {name, bytes, ...} record) may be."""
    if isinstance(entry, Mapping):
        name, size = entry.get("path") or entry.get("name"), entry.get("bytes")
    else:
        name, size = entry, None
    if not isinstance(name, str) or not name:
        return [], None
    p = Path(name)
    if p.is_absolute():
        return [p], size
    return [Path.cwd() / p, store.parent / p], size


def _reference_layer(store: Path, attrs: Mapping[str, Any]) -> tuple[LayerData | None, str]:
    """The reference volume (stack 0), or None and why not."""
    inputs = attrs.get("inputs")
    if not isinstance(inputs, list) or not inputs:
        return None, "the store's attributes name no input files"
    paths, size = _candidates(inputs[0], store)
    files = attrs.get("files")
    if isinstance(files, list) and files and isinstance(files[0], str):
        # The absolute path recorded at correlation time comes first: the store may be
        # opened from anywhere.
        paths = [Path(files[0]), *paths]
    found = [p for p in paths if p.exists() and (size is None or
                                                  (p.is_file() and p.stat().st_size == size))]
    if not found:
        return None, f"input {inputs[0]!r} not found where the store recorded it, beside " \
                     "the store or in the working directory"
    vs = attrs.get("voxel_size")
    try:
        stack = read_stack(found[0], channel=attrs.get("channel"), scene=attrs.get("scene"),
                           voxel_size=vs if isinstance(vs, list) and len(vs) == 3 else None)
        volume = stack.data[0]
    except InputError as exc:
        return None, str(exc)
    kwargs = {"name": "reference (stack 0)", "scale": tuple(stack.voxel_size),
              "translate": (0.0, 0.0, 0.0), "colormap": "gray", "blending": "additive",
              "metadata": {"source": str(found[0]), "unit": "µm"}}
    return (volume, kwargs, "image"), ""


def store_layers(path: str | os.PathLike, *, vector_scale: float | None = None,
                 reference: bool = True) -> list[LayerData]:
    """Napari LayerData tuples for a correlate store.

    Parameters
    ----------
    path : path-like
        ``.zarr`` directory or ``.npz`` file of `dvcpipe.io.DisplacementStore`; an
        unfinished store shows the time points it has.
    vector_scale : float, optional
        Factor from µm of displacement to µm drawn. Default: `visibility_factor` (the 95th
        percentile of |u| drawn about one grid step long). Stated in the layer name and in
        ``metadata["vector_scale"]``.
    reference : bool
        Add the reference volume when the store's ``inputs`` name readable files.

    Returns
    -------
    list of (data, kwargs, layer_type)
        ``"image"`` reference (Z, Y, X), scale = voxel size (dz, dy, dx) µm, if available;
        ``"vectors"`` of shape (N, 2, 4) as described in the module docstring, with the
        feature ``magnitude_um``; ``"image"`` quality of shape (T, nz, ny, nx), scale
        (1, grid step z, y, x) µm, translate (0, first grid point z, y, x) µm.

    Raises
    ------
    InputError
        Not a dvcpipe store, or a damaged one; a non-positive `vector_scale`.
    """
    path = Path(path)
    attrs = read_store_attrs(path)
    fields = read_displacements(path, partial=True)
    if not fields:
        raise InputError(f"{path}: no finished time point to show yet")
    ks = [f.info["stack_index"] - 1 for f in fields]
    grid = fields[0].grid
    fallback = attrs.get("voxel_size") or [1.0, 1.0, 1.0]
    spacing = tuple(_grid_step(g, float(fb)) for g, fb in zip(grid, fallback, strict=True))
    origin = tuple(float(g[0]) for g in grid)

    if vector_scale is None:
        mags = np.concatenate([f.magnitude[f.valid] for f in fields])
        vector_scale = visibility_factor(mags, spacing)
    elif not (math.isfinite(vector_scale) and vector_scale > 0):
        raise InputError(f"--vector-scale must be a positive number, got {vector_scale}")

    zz, yy, xx = np.meshgrid(*grid, indexing="ij")
    vectors, magnitude, time = [], [], []
    for k, f in zip(ks, fields, strict=True):
        ok = f.valid & np.all(np.isfinite(f.u), axis=0)
        n = int(ok.sum())
        v = np.zeros((n, 2, 4), dtype=np.float64)
        v[:, 0, 0] = k
        v[:, 0, 1:] = np.stack([zz[ok], yy[ok], xx[ok]], axis=1)
        v[:, 1, 1:] = f.u[:, ok].T.astype(np.float64) * vector_scale
        vectors.append(v)
        magnitude.append(f.magnitude[ok].astype(np.float64))
        time.append(np.full(n, k))
    vectors = np.concatenate(vectors)
    layers: list[LayerData] = []
    if reference:
        ref, why = _reference_layer(path, attrs)
        if ref is not None:
            layers.append(ref)
    else:
        why = "not asked for"
    layers.append((vectors, {
        "name": f"displacement (drawn ×{vector_scale:g})",
        "scale": (1.0, 1.0, 1.0, 1.0),
        "features": {"magnitude_um": np.concatenate(magnitude),
                     "time_point": np.concatenate(time)},
        "edge_color": "magnitude_um",
        "edge_colormap": "plasma",
        "edge_width": 0.15 * min(spacing),
        "length": 1.0,
        "metadata": {"vector_scale": float(vector_scale), "unit": "µm", "store": str(path),
                     "time_points": ks, "reference": why or "shown"},
    }, "vectors"))

    quality = np.full((int(attrs["n_times"]), *fields[0].shape), np.nan, dtype=np.float32)
    for k, f in zip(ks, fields, strict=True):
        quality[k] = f.quality
    uniform = all(len(g) < 3 or np.allclose(np.diff(g), np.diff(g)[0], rtol=1e-6)
                  for g in grid)
    layers.append((quality, {
        "name": "quality (correlation peak)",
        "scale": (1.0, *spacing),
        "translate": (0.0, *origin),
        "colormap": "viridis",
        "contrast_limits": (0.0, 1.0),
        "opacity": 0.5,
        "metadata": {"unit": "peak height (1 = perfect match)", "uniform_grid": bool(uniform)},
    }, "image"))
    return layers


def _is_store(path: Path) -> bool:
    if path.suffix.lower() not in (".zarr", ".npz"):
        return False
    try:
        read_store_attrs(path)
    except InputError:
        return False
    return True


def napari_get_reader(path: str | os.PathLike | Sequence[str | os.PathLike]):
    """The npe2 reader contribution: a reader function for a dvcpipe store, else None."""
    if isinstance(path, list | tuple):
        if len(path) != 1:
            return None
        path = path[0]
    if not _is_store(Path(path)):
        return None
    return _read


def _read(path) -> list[LayerData]:
    if isinstance(path, list | tuple):
        path = path[0]
    return store_layers(path)


def show_store(path: str | os.PathLike, *, vector_scale: float | None = None,
               viewer=None):
    """Add a store's layers to `viewer` (a new ``napari.Viewer`` by default) and return it.

    Raises
    ------
    InputError
        napari not installed (naming the ``napari`` extra), or as `store_layers`.
    """
    if viewer is None:
        # napari is an optional extra (and slow to import): only a new viewer needs it.
        try:
            import napari
        except ImportError:
            raise InputError(f"viewing needs napari: {_INSTALL}") from None
    layers = store_layers(path, vector_scale=vector_scale)
    if viewer is None:
        viewer = _new_viewer(napari, f"dvcpipe: {Path(path).name}")
    for data, kwargs, kind in layers:
        getattr(viewer, f"add_{kind}")(data, **kwargs)
    return viewer


def _new_viewer(napari, title: str):
    """A napari window, or `InputError` where none can open (no display, no OpenGL).

    vispy and Qt fail in many ways on a machine without a display or OpenGL driver (a
    RuntimeError from vispy's context, an OSError loading libGL, Qt aborting the
    platform plugin), each with a long traceback that does not say what to do.
    """
    try:
        return napari.Viewer(title=title)
    except Exception as exc:  # any failure to open a window: see the docstring
        text = str(exc).strip().splitlines()
        detail = f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
        raise InputError(f"cannot open a napari window ({detail}); dvcpipe view needs a "
                         "display with OpenGL: run it on a desktop session, or read the "
                         "store in Python (dvcpipe.viewer.store_layers)") from None
