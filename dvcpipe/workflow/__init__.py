"""The steps the command line and the pipelines share, so each is done one way.

Public surface
--------------
SeriesSource, correlate_to_store, correlate_pair, file_id
    The one correlation runner: stacks into a resumable, provenance-stamped store
    (`dvcpipe.workflow.correlation`).
CellSpec, locate_cells, cells_mask, read_cells_table
    Where the cells are, from coordinates, mask files or the cell channel
    (`dvcpipe.workflow.cells`).
CellProfile, sample_cells, rescaled, point_noise, profiles_table, paths_record
    Every cell's u(r), the noise floor and the records written beside the fits
    (`dvcpipe.workflow.profiles`).

The correction of u(r) for the correlation's transfer, measured on the reference stack
(`CellModel`, `move_volume`, `sample_gain`, `calibrate`), is the module
`dvcpipe.workflow.transfer`.

This floor sits above `dvcpipe.io`, `dvcpipe.dvc` and `dvcpipe.paths` and below
`dvcpipe.pipelines` and `dvcpipe.cli`.
"""

from dvcpipe.workflow.cells import CellSpec, cells_mask, locate_cells, read_cells_table
from dvcpipe.workflow.correlation import (
    SeriesSource,
    correlate_pair,
    correlate_to_store,
    file_id,
)
from dvcpipe.workflow.profiles import (
    CellProfile,
    paths_record,
    point_noise,
    profiles_table,
    rescaled,
    sample_cells,
)

__all__ = [
    "CellProfile",
    "CellSpec",
    "SeriesSource",
    "cells_mask",
    "correlate_pair",
    "correlate_to_store",
    "file_id",
    "locate_cells",
    "paths_record",
    "point_noise",
    "profiles_table",
    "rescaled",
    "read_cells_table",
    "sample_cells",
]
