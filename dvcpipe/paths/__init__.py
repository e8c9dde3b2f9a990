"""Cell centres, radial paths, sampling of displacement fields, and their noise.

Public surface
--------------
CellBody, centre_from_coordinates, centre_from_channel, centre_from_mask, channel_bodies
    Where the cell is: given (µm or voxels), segmented from the cell channel, or from a mask
    array (mask files are read by `dvcpipe.io.read_mask`; `dvcpipe.workflow.locate_cells`
    does both; `dvcpipe.paths.centre`).
PathSpec
    How paths are placed (number or directions, start, length, step, time points): the one
    validated specification shared by the API, the CLI and pipeline files
    (`dvcpipe.paths.spec`).
RadialPaths, RadialProfile, TABLE_COLUMNS, make_paths, sample_paths, radial_profile,
path_scales, balanced
    Straight paths from the centre, |u| along them, averaged into a u(r) table with columns
    ``cell, r_um, u_um, u_sd, n_samples[, model_valid]``, each radius rescaled for the
    amplitudes of the paths that reach it (`dvcpipe.paths.sample`).
choose_directions, fibonacci_directions
    Automatic directions through well-correlated matrix, spread apart, clear of other cells
    (`dvcpipe.paths.directions`), from nearly uniform candidates on the sphere
    (`dvcpipe.paths.geometry`).
window_extent_um, clearance_box_um, clear_of_cell
    Where a sample's correlation windows miss the cell (its value is the local one;
    `dvcpipe.paths.clearance`, as are the next two rows).
near_other_cells, body_radius_um
    Which paths pass near another cell (within two radii plus a window of its centre).
room_for_paths
    How many directions have room for a path on the grid resolved settings would leave
    (before any correlation: the automatic window is chosen small enough for the paths).
window_shape
    The instrument model of window averaging and grid interpolation along the paths (the
    ``shapes`` hook of `dvcpipe.fit.fit_cells`; `dvcpipe.paths.instrument`).
field_noise, roughness_noise, predicted_noise, profile_noise, signal_reach
    The noise of a field, of several away from the cells, of an averaged table; how far a
    profile stays above it (`dvcpipe.paths.noise`).
"""

from dvcpipe.paths.centre import (
    CellBody,
    centre_from_channel,
    centre_from_coordinates,
    centre_from_mask,
    channel_bodies,
)
from dvcpipe.paths.clearance import (
    body_radius_um,
    clear_of_cell,
    clearance_box_um,
    near_other_cells,
    room_for_paths,
    window_extent_um,
)
from dvcpipe.paths.directions import choose_directions
from dvcpipe.paths.geometry import fibonacci_directions
from dvcpipe.paths.instrument import window_shape
from dvcpipe.paths.noise import (
    field_noise,
    predicted_noise,
    profile_noise,
    roughness_noise,
    signal_reach,
)
from dvcpipe.paths.sample import (
    TABLE_COLUMNS,
    RadialPaths,
    RadialProfile,
    balanced,
    make_paths,
    path_scales,
    radial_profile,
    sample_paths,
)
from dvcpipe.paths.spec import PathSpec

__all__ = [
    "TABLE_COLUMNS",
    "CellBody",
    "PathSpec",
    "RadialPaths",
    "RadialProfile",
    "balanced",
    "body_radius_um",
    "centre_from_channel",
    "centre_from_coordinates",
    "centre_from_mask",
    "channel_bodies",
    "choose_directions",
    "clear_of_cell",
    "clearance_box_um",
    "fibonacci_directions",
    "field_noise",
    "make_paths",
    "near_other_cells",
    "path_scales",
    "profile_noise",
    "radial_profile",
    "room_for_paths",
    "predicted_noise",
    "roughness_noise",
    "sample_paths",
    "signal_reach",
    "window_extent_um",
    "window_shape",
]
