"""Where the cells are, from what a user has: coordinates, mask files, or the cell channel.

Public surface
--------------
CellSpec(label, centre, centre_units, mask, sigma_um)
    One cell as a pipeline file or ``--cells`` table gives it.
locate_cells(specs, *, voxel_size, shape, cell_volume) -> list[CellBody]
    Every cell's `dvcpipe.paths.CellBody`, each found by the one way its spec names.
field_of_view(specs, *, voxel_size, shape, cell_volume) -> FieldOfView
    Every cell of a field of view: the listed ones, a cell without centre or mask standing
    for every body of the cell channel, and the bodies no listed cell is.
same_cell(a, b) -> bool
    The one rule for whether two bodies are one cell.
cells_table(labels, bodies) -> DataFrame
    ``label, z_um, y_um, x_um, radius_um`` per cell: a ``--cells`` table that places them again.
cells_mask(bodies, shape) -> ndarray of bool or None
    The union of the bodies' masks: the voxels left out of the correlation subsets.
read_cells_table(path) -> list[CellSpec]
    A CSV with one row per cell (``label`` and ``z, y, x`` in µm, or ``mask``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd

from dvcpipe.errors import InputError
from dvcpipe.io import read_mask
from dvcpipe.paths import (
    CellBody,
    centre_from_channel,
    centre_from_coordinates,
    centre_from_mask,
    channel_bodies,
)

__all__ = ["CellSpec", "FieldOfView", "cells_mask", "cells_table", "field_of_view",
           "locate_cells", "read_cells_table", "same_cell"]


@dataclass(frozen=True)
class CellSpec:
    """One cell: a ``centre`` (z, y, x) in ``centre_units``, or a ``mask`` file, or neither.

    With neither, the cell is segmented from the cell channel of the reference stack
    (`dvcpipe.paths.channel_bodies`, smoothing ``sigma_um``): in `field_of_view` such a
    spec stands for every body of the channel that no other spec places. ``radius_um``
    (µm) is the radius of a cell given by its centre; without it the radius (and the mask)
    of the channel's body at that centre is taken, where there is a cell channel.
    """

    label: str = "1"
    centre: tuple[float, float, float] | None = None
    centre_units: Literal["um", "voxel"] = "um"
    mask: Path | None = None
    sigma_um: float = 1.0
    radius_um: float | None = None

    def __post_init__(self) -> None:
        if self.radius_um is not None and not (np.isfinite(self.radius_um)
                                               and self.radius_um > 0):
            raise InputError(f"cell {self.label}: radius must be > 0 µm, got "
                             f"{self.radius_um}")
        if self.radius_um is not None and self.centre is None:
            raise InputError(f"cell {self.label}: a radius is given with a centre only (a "
                             f"mask or the cell channel gives its own)")


@dataclass(frozen=True)
class FieldOfView:
    """The cells of one field of view.

    Attributes
    ----------
    labels : list of str
        One per analysed cell.
    bodies : list of CellBody
        The analysed cells, in the order of `labels`.
    others : list of CellBody
        Bodies of the cell channel that no analysed cell is (cells left out of the list):
        not analysed, but their fields are in the data.
    """

    labels: list[str]
    bodies: list[CellBody]
    others: list[CellBody]

    @property
    def all_bodies(self) -> list[CellBody]:
        """Every cell whose field is in the data: the analysed ones first."""
        return [*self.bodies, *self.others]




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
        if c.radius_um is not None:
            body = dataclasses.replace(body, radius_um=float(c.radius_um))
        bodies.append(body)
    return bodies


def same_cell(a: CellBody, b: CellBody, voxel_size: Sequence[float]) -> bool:
    """Whether two bodies are one cell (the one rule, wherever cells are matched).

    One body's mask holds the other's centre, or the centres lie within two of the larger
    radius of each other (a body and a fragment of it, or a hand-placed centre and the
    segmented body). `voxel_size` (dz, dy, dx) µm places the centres on the masks.
    """
    vs = np.asarray(voxel_size, dtype=np.float64)
    for x, y in ((a, b), (b, a)):
        if x.mask is not None:
            idx = np.rint(np.asarray(y.centre_um, dtype=np.float64) / vs).astype(int)
            if np.all(idx >= 0) and np.all(idx < x.mask.shape) and x.mask[tuple(idx)]:
                return True
    reach = 2.0 * max(a.radius_um or 0.0, b.radius_um or 0.0)
    return float(np.linalg.norm(np.asarray(a.centre_um) - np.asarray(b.centre_um))) <= reach


def field_of_view(
    specs: Sequence[CellSpec],
    *,
    voxel_size: Sequence[float],
    shape: Sequence[int],
    cell_volume: Callable[[], np.ndarray] | None = None,
) -> FieldOfView:
    """Every cell of a field of view, from the listed specs and the cell channel.

    The specs with a centre or a mask are placed by `locate_cells`; a centre without a
    radius takes the radius and mask of the channel's body that is the same cell
    (`same_cell`). At most one spec has neither: it stands for every body of the cell
    channel (`dvcpipe.paths.channel_bodies`, largest first) that no other spec places,
    labelled by its own label when there is one body, else ``1, 2, ...`` (or
    ``<label>-1, ...`` for a label other than the default). The channel's bodies that no
    analysed cell is are `FieldOfView.others`.

    Parameters
    ----------
    specs : sequence of CellSpec
    voxel_size : (dz, dy, dx)
        µm.
    shape : (nz, ny, nx)
        The stacks' volume shape.
    cell_volume : callable, optional
        Returns the cell channel of the reference stack, shape `shape` (called once); None
        when there is none.

    Raises
    ------
    InputError
        As `locate_cells`; more than one spec without centre or mask; no cell channel for
        one; a channel without a body.
    """
    unplaced = [c for c in specs if c.centre is None and c.mask is None]
    if len(unplaced) > 1:
        raise InputError(
            f"cells {[c.label for c in unplaced]} have neither centre nor mask: one such "
            f"cell stands for every body of the cell channel, so give at most one")
    placed = [c for c in specs if c.centre is not None or c.mask is not None]
    found: list[CellBody] = []
    if cell_volume is not None:
        sigma = (unplaced or [CellSpec()])[0].sigma_um
        try:
            found = channel_bodies(cell_volume(), voxel_size, sigma_um=sigma)
        except InputError as exc:
            if unplaced:
                raise InputError(f"cell {unplaced[0].label}: {exc}") from None
    elif unplaced:
        raise InputError(f"cell {unplaced[0].label}: no centre or mask, and no cell channel "
                         f"to segment (--cell-channel / input.cell_channel)")
    bodies = locate_cells(placed, voxel_size=voxel_size, shape=shape) if placed else []
    for i, (c, b) in enumerate(zip(placed, bodies, strict=True)):
        if b.method == "coordinates" and c.radius_um is None:
            own = next((f for f in found if same_cell(f, b, voxel_size)), None)
            if own is not None:
                bodies[i] = dataclasses.replace(b, radius_um=own.radius_um, mask=own.mask)
    rest = [f for f in found if not any(same_cell(f, b, voxel_size) for b in bodies)]
    labels = [c.label for c in placed]
    if unplaced:
        spec = unplaced[0]
        if not rest:
            raise InputError(f"cell {spec.label}: the cell channel holds no body that the "
                             f"other cells do not already place")
        labels += _labels(spec.label, len(rest), taken=set(labels))
        bodies += rest
        rest = []
    return FieldOfView(labels=labels, bodies=bodies, others=rest)


def _labels(label: str, k: int, *, taken: set[str]) -> list[str]:
    """`k` labels for the bodies one unplaced spec stands for, none of them in `taken`."""
    if k == 1 and label not in taken:
        return [label]
    out, i = [], 1
    while len(out) < k:
        name = str(i) if label == "1" else f"{label}-{i}"
        if name not in taken:
            out.append(name)
        i += 1
    return out


def cells_table(labels: Sequence[str], bodies: Sequence[CellBody]) -> pd.DataFrame:
    """One row per cell: ``label, z_um, y_um, x_um, radius_um, method``.

    Centres in µm from the centre of voxel (0, 0, 0) of the reference stack; the radius of
    the sphere with the body's volume (empty for a bare centre). `read_cells_table` reads
    it back (with the cell channel, each centre takes its body's mask again).
    """
    return pd.DataFrame({
        "label": list(labels),
        "z_um": [float(b.centre_um[0]) for b in bodies],
        "y_um": [float(b.centre_um[1]) for b in bodies],
        "x_um": [float(b.centre_um[2]) for b in bodies],
        "radius_um": [np.nan if b.radius_um is None else float(b.radius_um) for b in bodies],
        "method": [b.method for b in bodies],
    })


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

    The centre columns may also be named ``z_um, y_um, x_um`` (as `cells_table` and
    ``fits.csv`` write them); a ``radius_um`` (or ``radius``) column gives a centre's
    radius, µm. A ``units`` column (``um`` or ``voxel``) may give the centre's units; a
    mask path is relative to the table's directory. A row with neither centre nor mask
    stands for the bodies of the cell channel that no other row places.

    Raises
    ------
    InputError
        Missing file, no ``label`` column, an empty or repeated label, or a row with a
        partial centre. Labels are read as text: ``NA`` is a label, not a missing value.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"cells table not found: {path}")
    try:
        table = pd.read_csv(path)
        if "label" in table.columns:
            # Labels are text: "NA" or "null" name a cell, they do not leave it unnamed.
            table["label"] = pd.read_csv(path, usecols=["label"], dtype=str,
                                         keep_default_na=False)["label"].str.strip()
    except (ValueError, OSError) as exc:
        raise InputError(f"cannot read cells table {path}: {exc}") from None
    if "label" not in table.columns:
        raise InputError(f"{path}: a 'label' column is required (columns: "
                         f"{', '.join(table.columns)})")
    empty = [str(i + 2) for i in table.index[table["label"] == ""]]
    if empty:
        raise InputError(f"{path}: empty cell label at line(s) {', '.join(empty)}; "
                         "give every row a label")
    specs = []
    for i, row in table.iterrows():
        where = f"{path} line {i + 2}"
        coords = [row.get(k, row.get(f"{k}_um")) for k in ("z", "y", "x")]
        given = [v is not None and not pd.isna(v) for v in coords]
        radius = row.get("radius_um", row.get("radius"))
        radius = None if radius is None or pd.isna(radius) or not all(given) else radius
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
            mask=(path.parent / str(mask)).resolve() if has_mask else None,
            radius_um=None if radius is None else float(radius)))
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise InputError(f"{path}: cell labels repeat")
    return specs
