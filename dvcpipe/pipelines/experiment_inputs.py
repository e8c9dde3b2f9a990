"""The inputs of an experiment run: every check before anything is written, and the plan.

`prepare` reads the stacks' (or a stored correlation's) voxel size and shape, places every
cell of the field of view (listed, or found in the cell channel: `dvcpipe.workflow.
field_of_view`), checks the noise source and that each cell's paths can start clear of it,
and builds the mask of the cells for the correlation. Nothing is written; every problem is
an `InputError`.

Public surface
--------------
Plan : what the run works on (source or stored fields, voxel size, shape, cells, mask)
prepare(config) -> Plan
reference_volume(config, plan, fields) -> ndarray or None : the reference's matrix channel
cells_text(plan) -> str : the cells found, for the terminal
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dvcpipe.errors import InputError
from dvcpipe.io.results import read_displacements
from dvcpipe.pipelines.experiment_config import Config
from dvcpipe.workflow import SeriesSource, cells_mask, field_of_view
from dvcpipe.workflow.profiles import with_voxel_size

__all__ = ["Plan", "cells_text", "prepare", "reference_volume"]


@dataclass
class Plan:
    """What an experiment run works on: its stacks or stored fields, and its cells.

    ``source`` is the stacks' `dvcpipe.workflow.SeriesSource` (None for a stored
    correlation, whose ``fields`` are then given); ``voxel_size`` (dz, dy, dx) µm and
    ``shape`` (nz, ny, nx) are the stacks'; ``labels`` and ``bodies`` the analysed cells
    (`dvcpipe.paths.CellBody`); ``mask`` the cells left out of the subsets.
    """

    fields: Any
    voxel_size: tuple[float, float, float]
    shape: tuple[int, int, int]
    labels: list[str]
    bodies: list
    mask: np.ndarray | None
    source: Any
    #: Bodies of the cell channel that no listed cell is (`dvcpipe.paths.CellBody`): not
    #: analysed, but their fields are in the model and their paths are avoided.
    others: list = field(default_factory=list)

    @property
    def model_bodies(self) -> list:
        """Every cell whose field is in the data, the analysed ones first."""
        return [*self.bodies, *self.others]


def prepare(config: Config) -> Plan:
    """Every check that needs no correlation; raises `InputError` before anything is written."""
    inp, noise = config.input, config.noise
    if (not inp.stacks) == (inp.store is None):
        raise InputError("give 'input.stacks' (stack files, reference first) or "
                         "'input.store' (a finished correlation), not both or neither")
    source = None
    if inp.stacks:
        source = SeriesSource(tuple(str(p) for p in inp.stacks), channel=inp.channel,
                              voxel_size=inp.voxel_size, axes=inp.axes, scene=inp.scene)
        stack = source.open()
        if len(stack) < 2:
            raise InputError(f"'input.stacks' hold {len(stack)} time point; correlation "
                             f"needs a reference and at least one later stack")
        vs, shape = tuple(map(float, stack.voxel_size)), tuple(stack.shape[1:])
    else:
        fields = read_displacements(inp.store)
        vs, shape = _store_geometry(fields[0], inp)
        # Fields that recorded no voxel size take it; one that differs is an error.
        fields = with_voxel_size(fields, vs)

    # Read once: the cell is segmented from it, and its other bodies are listed from it.
    @functools.cache
    def cell_volume() -> np.ndarray:
        if inp.cell_channel is None:
            raise InputError("no 'input.cell_channel' (--cell-channel) to segment")
        files = [inp.cell_stack] if inp.cell_stack is not None else (inp.stacks[:1] or [])
        if not files:
            raise InputError("'input.cell_stack' (--cell-stack) is needed to segment the "
                             "cell of a stored correlation")
        src = SeriesSource(tuple(map(str, files)), channel=inp.cell_channel,
                           voxel_size=vs, axes=inp.axes, scene=inp.scene)
        vol = np.asarray(src.open().data[0])
        if vol.shape != shape:
            raise InputError(f"cell channel has volume shape {vol.shape}, the stacks {shape}")
        return vol

    view = field_of_view(config.cells, voxel_size=vs, shape=shape,
                         cell_volume=cell_volume if inp.cell_channel is not None else None)
    extra = [p.label for p in config.placed if p.label not in view.labels]
    if extra:
        raise InputError(f"'placed' names unknown cell(s) {extra}")
    if noise.method == "repeat" and inp.repeat is None:
        raise InputError("'noise.method' = 'repeat' needs 'input.repeat' (a repeat scan of "
                         "the reference)")
    if noise.method == "repeat" and inp.store is not None:
        raise InputError("'noise.method' = 'repeat' needs the stacks, not a store")
    placed = {p.label: p.paths for p in config.placed}
    for label, body in zip(view.labels, view.bodies, strict=True):
        if body.radius_um is None and placed.get(label, config.paths).start_um is None:
            raise InputError(
                f"cell {label}: a centre alone does not say where the correlation windows "
                f"clear the cell, so the paths could start inside it: give its radius (a "
                f"radius_um column in --cells), a mask, the cell channel, or --path-start")
    # Cells left out of the list are still cells: out of the subsets too.
    mask = cells_mask(view.all_bodies, shape) if config.dvc.mask_cells else None
    bodies = view.bodies
    return Plan(fields=None if source else fields, voxel_size=vs, shape=shape,
                 labels=view.labels, bodies=bodies, mask=mask, source=source,
                 others=view.others)




def _store_geometry(first, inp) -> tuple[tuple[float, float, float], tuple[int, int, int]]:
    """Voxel size (µm) and volume shape (voxels) of a stored correlation.

    The field's own, or (a store whose fields carry none) the store's attributes;
    ``input.voxel_size`` overrides the voxel size.
    """
    attrs = first.info.get("attrs", {})
    vs = inp.voxel_size or first.voxel_size or attrs.get("voxel_size")
    if vs is None:
        raise InputError(f"{inp.store}: the store records no voxel size")
    vs = tuple(map(float, vs))
    shape = first.volume_shape or (tuple(attrs["stack_shape"][1:]) if "stack_shape" in attrs
                                   else None)
    if shape is None:
        raise InputError(f"{inp.store}: the store records no volume shape")
    return vs, tuple(int(n) for n in shape)


def reference_volume(config: Config, plan: Plan, fields) -> np.ndarray | None:
    """The reference stack's matrix channel: the stacks', or the file a store records."""
    if plan.source is not None:
        return np.asarray(plan.source.open().data[0])
    attrs = fields[0].info.get("attrs", {})
    files = attrs.get("files") or []
    if not files or not Path(files[0]).exists():
        return None
    src = SeriesSource((files[0],), channel=config.input.channel or attrs.get("channel"),
                       voxel_size=plan.voxel_size, axes=attrs.get("axes"),
                       scene=attrs.get("scene"))
    vol = np.asarray(src.open().data[0])
    return vol if vol.shape == plan.shape else None



def cells_text(plan: Plan) -> str:
    """The cells found, one line each, for the terminal."""
    lines = [f"cells ({len(plan.bodies)} analysed"
             + (f", {len(plan.others)} in the cell channel not listed" if plan.others else "")
             + "): label, centre (z, y, x) µm, radius µm, placed by"]
    for label, b in [*zip(plan.labels, plan.bodies, strict=True),
                     *(("(not listed)", b) for b in plan.others)]:
        radius = "-" if b.radius_um is None else f"{b.radius_um:.1f}"
        lines.append(f"  {label}: ({', '.join(f'{v:.1f}' for v in b.centre_um)}), "
                     f"{radius}, {b.method}")
    return "\n".join(lines)


