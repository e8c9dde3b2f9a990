"""Cell centres and radial sampling of displacement fields.

Public surface
--------------
CellBody, centre_from_coordinates, centre_from_channel, centre_from_mask
    Where the cell is: given (µm or voxels), segmented from the cell channel, or from a mask
    array (files are read by `dvcpipe.io.read_mask`).
RadialPaths, RadialProfile, make_paths, choose_directions, fibonacci_directions,
sample_paths, radial_profile
    Straight paths from the centre, |u| along them, averaged into a u(r) table with columns
    ``cell, r_um, u_um, u_sd, n_samples``.
estimate_noise, profile_noise
    The noise floor of a field and of an averaged table.
interpolate_field, interpolate_field_reference
    Trilinear interpolation over valid grid points only (numba kernel and numpy twin).
"""

from dvcpipe.paths._interp import interpolate_field, interpolate_field_reference
from dvcpipe.paths.centre import (
    CellBody,
    centre_from_channel,
    centre_from_coordinates,
    centre_from_mask,
)
from dvcpipe.paths.sample import (
    TABLE_COLUMNS,
    RadialPaths,
    RadialProfile,
    choose_directions,
    estimate_noise,
    fibonacci_directions,
    make_paths,
    profile_noise,
    radial_profile,
    sample_paths,
)

__all__ = [
    "TABLE_COLUMNS",
    "CellBody",
    "RadialPaths",
    "RadialProfile",
    "centre_from_channel",
    "centre_from_coordinates",
    "centre_from_mask",
    "choose_directions",
    "estimate_noise",
    "fibonacci_directions",
    "interpolate_field",
    "interpolate_field_reference",
    "make_paths",
    "profile_noise",
    "radial_profile",
    "sample_paths",
]
