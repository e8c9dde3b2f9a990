"""Where the cells are, from what a user has: coordinates, mask files, or the cell channel.

Public surface
--------------
CellSpec(label, centre, centre_units, mask, sigma_um)
    One cell as a pipeline file or ``--cells`` table gives it.
locate_cells(specs, *, voxel_size, shape, cell_volume) -> list[CellBody]
    Every cell's `dvcpipe.paths.CellBody`, each found by the one way its spec names.
cells_mask(bodies, shape) -> ndarray of bool or None
    The union of the bodies' masks: the voxels left out of the correlation subsets.
read_cells_table(path) -> list[CellSpec]
    A CSV with one row per cell (``label`` and ``z, y, x`` in µm, or ``mask``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.io import read_mask
from dvcpipe.paths import (
    CellBody,
    centre_from_channel,
    centre_from_coordinates,
    centre_from_mask,
)

__all__ = ["CellSpec", "cells_mask", "locate_cells", "read_cells_table"]


@dataclass(frozen=True)
class CellSpec:
    """One cell: a ``centre`` (z, y, x) in ``centre_units``, or a ``mask`` file, or neither.

    With neither, the cell is segmented from the cell channel of the reference stack
    (`dvcpipe.paths.centre_from_channel`, smoothing ``sigma_um``); that finds the largest
    body only, so with several such cells give the others a centre or a mask.
    """

    label: str = "1"
    centre: tuple[float, float, float] | None = None
    centre_units: Literal["um", "voxel"] = "um"
    mask: Path | None = None
    sigma_um: float = 1.0




def locate_cells(
    specs: Sequence[CellSpec],
    *,
    voxel_size: Sequence[float],
    shape: Sequence[int],
    cell_volume: Callable[[], np.ndarray] | None = None,
) -> list[CellBody]:
    """The body of every cell, each placed by the one way its spec gives.

    Parameters
    ----------
    specs : sequence of CellSpec
        Labels must be distinct.
    voxel_size : (dz, dy, dx)
        µm.
    shape : (nz, ny, nx)
        The stacks' volume shape.
    cell_volume : callable, optional
        Returns the cell channel of the reference stack, shape `shape`; called once, and only
        for cells with neither centre nor mask.

    Raises
    ------
    InputError
        Repeated labels, a spec with both centre and mask, a cell that needs the cell
        channel when there is none, or any error of the centre functions; the message names
        the cell.
    """
    labels = [c.label for c in specs]
    if not labels:
        raise InputError("no cells given: give at least one cell")
    if len(set(labels)) != len(labels):
        raise InputError(f"cell labels repeat: {labels}")
    bodies, volume = [], None
    for c in specs:
        try:
            if c.centre is not None and c.mask is not None:
                raise InputError("give 'centre' or 'mask', not both")
            if c.centre is not None:
                body = centre_from_coordinates(c.centre, voxel_size, tuple(shape),
                                               units=c.centre_units)
            elif c.mask is not None:
                body = centre_from_mask(read_mask(Path(c.mask), shape), voxel_size)
            else:
                if cell_volume is None:
                    raise InputError("no centre or mask, and no cell channel to segment "
                                     "(--cell-channel / input.cell_channel)")
                if volume is None:
                    volume = cell_volume()
                body = centre_from_channel(volume, voxel_size, sigma_um=c.sigma_um)
        except InputError as exc:
            raise InputError(f"cell {c.label}: {exc}") from None
        bodies.append(body)
    return bodies


def cells_mask(bodies: Sequence[CellBody], shape: Sequence[int]) -> np.ndarray | None:
    """Union of the bodies' masks (None when no body has one)."""
    masks = [b.mask for b in bodies if b.mask is not None]
    if not masks:
        return None
    for m in masks:
        if tuple(m.shape) != tuple(shape):
            raise InputError(f"cell mask has shape {m.shape}, the stacks {tuple(shape)}")
    return np.logical_or.reduce(masks)


def read_cells_table(path: str | Path) -> list[CellSpec]:
    """Cells from a CSV: a ``label`` column and either ``z, y, x`` (µm) or ``mask`` per row.

    A ``units`` column (``um`` or ``voxel``) may give the centre's units; a mask path is
    relative to the table's directory. A row with neither centre nor mask is segmented
    from the cell channel.

    Raises
    ------
    InputError
        Missing file, no ``label`` column, repeated labels, or a row with a partial centre.
    """
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        raise InputError(f"cells table not found: {path}")
    try:
        table = pd.read_csv(path, dtype={"label": str})
    except (ValueError, OSError) as exc:
        raise InputError(f"cannot read cells table {path}: {exc}") from None
    if "label" not in table.columns:
        raise InputError(f"{path}: a 'label' column is required (columns: "
                         f"{', '.join(table.columns)})")
    specs = []
    for i, row in table.iterrows():
        where = f"{path} line {i + 2}"
        coords = [row.get(k) for k in ("z", "y", "x")]
        given = [v is not None and not pd.isna(v) for v in coords]
        mask = row.get("mask")
        has_mask = mask is not None and not pd.isna(mask) and str(mask).strip() != ""
        if any(given) and not all(given):
            raise InputError(f"{where}: give all of z, y, x or none")
        if all(given) and has_mask:
            raise InputError(f"{where}: give a centre or a mask, not both")
        units = str(row.get("units", "um")) if not pd.isna(row.get("units", "um")) else "um"
        if units not in ("um", "voxel"):
            raise InputError(f"{where}: units must be 'um' or 'voxel', got {units!r}")
        specs.append(CellSpec(
            label=str(row["label"]),
            centre=tuple(float(v) for v in coords) if all(given) else None,
            centre_units=units,
            mask=(path.parent / str(mask)).resolve() if has_mask else None))
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise InputError(f"{path}: cell labels repeat")
    return specs
