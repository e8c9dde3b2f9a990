"""Displacement fields as VTK image data for ParaView.

Public surface
--------------
write_vtk(directory, fields, *, times=None, name="displacement", encoding="base64",
          overwrite=False) -> Path
    One ``.vti`` (VTK XML ImageData) per field plus a ``.pvd`` collection.
vtk_outputs(directory, n_fields, name="displacement") -> list[Path]
    The paths `write_vtk` writes (to check they are free before a long run).

Each ``.vti`` holds the grid's origin and spacing in µm and, as point data, ``displacement``
(a 3-vector in VTK's (x, y, z) component order, µm), ``magnitude`` (|u|, µm), ``valid``
(UInt8 0/1), ``quality`` and, for a field that carries its predicted standard deviation
(`DisplacementField.sd`), ``sd_um`` (a 3-vector in (x, y, z) order, µm). NaN marks invalid
points; ParaView shows them as NaN colour.
Data are written inline, either as base64 of the raw little-endian bytes, preceded by the
separately base64-encoded UInt64 byte count (``header_type="UInt64"``), as VTK itself writes
them, or as ASCII numbers.
"""

from __future__ import annotations

import base64
import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from dvcpipe.atomic import atomic_path, check_outputs_free
from dvcpipe.dvc.field import DisplacementField

__all__ = ["vtk_outputs", "write_vtk"]

_VTK_TYPES = {np.dtype("<f4"): "Float32", np.dtype("<f8"): "Float64", np.dtype("u1"): "UInt8"}


def write_vtk(directory: str | os.PathLike, fields: Sequence[DisplacementField], *,
              times: Sequence[float] | None = None, name: str = "displacement",
              encoding: str = "base64", overwrite: bool = False) -> Path:
    """Write `fields` as ``{name}_{k:04d}.vti`` files and a ``{name}.pvd`` collection.

    Parameters
    ----------
    directory : path-like
        Output directory (created if needed).
    fields : sequence of DisplacementField
        One per time point, each on a uniform grid.
    times : sequence of float, optional
        The ``timestep`` of each field in the collection; default ``info["stack_index"]``
        when present, else k + 1 (the deformed stack's index).
    name : str
        File-name stem.
    encoding : {"base64", "ascii"}
        Inline data encoding; base64 is compact, ascii is human-readable.
    overwrite : bool
        Replace existing files of the same names.

    Returns
    -------
    Path
        The ``.pvd`` file.

    Raises
    ------
    ValueError
        A non-uniform grid, unknown encoding, or `times` of the wrong length.
    InputError
        Outputs exist and `overwrite` is false.
    """
    if encoding not in ("base64", "ascii"):
        raise ValueError(f"encoding must be 'base64' or 'ascii', got {encoding!r}")
    fields = list(fields)
    if times is None:
        times = [f.info.get("stack_index", k + 1) for k, f in enumerate(fields)]
    times = [float(t) for t in times]
    if len(times) != len(fields):
        raise ValueError(f"{len(times)} times for {len(fields)} fields")
    outputs = vtk_outputs(directory, len(fields), name)
    check_outputs_free(outputs, overwrite)
    documents = [_vti_document(f, encoding) for f in fields]  # validate all before writing
    for path, doc in zip(outputs[:-1], documents, strict=True):
        _write_xml(path, doc)
    _write_xml(outputs[-1], _pvd_document([p.name for p in outputs[:-1]], times))
    return outputs[-1]


def vtk_outputs(directory: str | os.PathLike, n_fields: int,
                name: str = "displacement") -> list[Path]:
    """The files `write_vtk` writes for `n_fields` fields: the ``.vti`` files, then ``.pvd``."""
    directory = Path(directory)
    return [directory / f"{name}_{k:04d}.vti" for k in range(n_fields)] + [
        directory / f"{name}.pvd"]


def _uniform_axis(g: np.ndarray, axis: str) -> tuple[float, float]:
    """(origin, spacing) of a 1D grid; spacing 1 µm for a single point."""
    if g.size > 1:
        step = np.diff(g)
        if not np.allclose(step, step[0], rtol=1e-6, atol=0) or step[0] <= 0:
            raise ValueError(f"grid_{axis} is not uniform and increasing: VTK image data "
                             "needs a regular grid")
        return float(g[0]), float(step[0])
    return float(g[0]), 1.0


def _vti_document(field: DisplacementField, encoding: str) -> ET.Element:
    nz, ny, nx = field.shape
    (oz, sz), (oy, sy), (ox, sx) = (_uniform_axis(g, a)
                                    for g, a in zip(field.grid, "zyx", strict=True))
    root = ET.Element("VTKFile", type="ImageData", version="1.0", byte_order="LittleEndian",
                      header_type="UInt64")
    extent = f"0 {nx - 1} 0 {ny - 1} 0 {nz - 1}"
    image = ET.SubElement(root, "ImageData", WholeExtent=extent, Origin=f"{ox!r} {oy!r} {oz!r}",
                          Spacing=f"{sx!r} {sy!r} {sz!r}")
    piece = ET.SubElement(image, "Piece", Extent=extent)
    points = ET.SubElement(piece, "PointData", Vectors="displacement", Scalars="magnitude")
    # VTK orders points x fastest, then y, then z: C order of a (z, y, x) array; vector
    # components go in (x, y, z) order.
    arrays = [
        ("displacement", _xyz(field.u), 3),
        ("magnitude", field.magnitude.reshape(-1).astype("<f4"), 1),
        ("valid", field.valid.reshape(-1).astype("u1"), 1),
        ("quality", field.quality.reshape(-1).astype("<f4"), 1),
    ]
    sd = getattr(field, "sd", None)
    if sd is not None:
        arrays.append(("sd_um", _xyz(sd), 3))
    for name, data, ncomp in arrays:
        el = ET.SubElement(points, "DataArray", type=_VTK_TYPES[data.dtype], Name=name,
                           NumberOfComponents=str(ncomp),
                           format="binary" if encoding == "base64" else "ascii")
        el.text = _encode(data, encoding)
    ET.SubElement(piece, "CellData")
    return root


def _xyz(components: np.ndarray) -> np.ndarray:
    """(3, nz, ny, nx) components (z, y, x) as VTK's (points, 3) in (x, y, z) order, <f4."""
    c = np.asarray(components)
    return np.stack([c[2], c[1], c[0]], axis=-1).reshape(-1, 3).astype("<f4")


def _encode(data: np.ndarray, encoding: str) -> str:
    if encoding == "base64":
        raw = np.ascontiguousarray(data).tobytes()
        # Header and data are base64-encoded separately, as VTK's own writer does.
        header = np.array([len(raw)], dtype="<u8").tobytes()
        return (base64.b64encode(header) + base64.b64encode(raw)).decode()
    flat = data.reshape(-1)
    if flat.dtype.kind == "u":
        return " ".join(str(int(v)) for v in flat)
    # repr of a float32 round-trips; VTK's reader parses "nan".
    return " ".join(repr(float(v)) if np.isfinite(v) else "nan" for v in flat)


def _pvd_document(vti_names: Sequence[str], times: Sequence[float]) -> ET.Element:
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for vti, t in zip(vti_names, times, strict=True):
        ET.SubElement(coll, "DataSet", timestep=f"{t!r}", group="", part="0", file=vti)
    return root


def _write_xml(path: Path, root: ET.Element) -> None:
    ET.indent(root)
    with atomic_path(path) as tmp:
        ET.ElementTree(root).write(tmp, encoding="utf-8", xml_declaration=True)
