"""Digital volume correlation (DVC).

Public surface
--------------
correlate(reference, deformed, *, voxel_size, settings=None, mask, initial, workers,
          progress, **overrides) -> DisplacementField
    Iterative correlation with symmetric warping (an FFT search, then direct sums next to
    zero lag); `settings` a `Settings` or a preset name, any setting as an override
    keyword; see `dvcpipe.dvc.engine`.
correlate_series(stacks, *, mode="cumulative" | "incremental", ...) -> list[DisplacementField]
Settings
    Every knob, frozen: ``Settings.from_preset(name, **overrides)``, and
    ``settings.with_overrides(mapping, **more)``, the one way to change some; window and
    spacing in voxels, in µm (``window_um``, ``spacing_um``) or automatic;
    ``settings.resolve(reference, voxel_size, *, mask, room) -> (ResolvedSettings,
    WindowChoice)``. See `dvcpipe.dvc.settings`.
ResolvedSettings
    The settings of one correlation, window and spacing in voxels (z, y, x), with the
    voxel size, their µm extents and the box a sample depends on (``clearance_box_um``);
    carried by `DisplacementField.settings`.
WindowChoice
    The window and spacing used and why (predicted error, target, volume, grid).
PRESETS, describe_presets()
    Named settings "fast", "balanced", "accurate", and their description in words.
MIN_WINDOW, MIN_GRID_POINTS
    The smallest window (voxels per axis) and the fewest grid points per axis accepted.
DisplacementField
    The result: grid (µm), u (3, nz, ny, nx) µm, quality, valid, info, voxel_size,
    volume_shape, settings (its `ResolvedSettings`), sd (3, nz, ny, nx) µm (the predicted
    standard deviation of u per point; None for fields built elsewhere).
sample_field(field, points_um) -> displacement at arbitrary points (trilinear, NaN outside).
interpolate_field, interpolate_field_reference, NAN_POLICIES
    Trilinear interpolation of a gridded field at arbitrary points, invalid grid points
    skipped or propagated (numba kernel and numpy twin); see `dvcpipe.dvc.interp`.
estimate_noise(volume), cramer_rao_bound(volume, noise_sd, starts, window)
    The image noise and the noise floor of subset correlation.
residual_sd(warped_ref, warped_def, starts, window, *, factor, block) -> (nb, 3) voxels
    The predicted standard deviation of each subset's displacement from its residual
    (`DisplacementField.sd`).
preregister(reference, deformed) -> Preregistration
    The dominant translation of two volumes (phase correlation) and whether it stands out
    of the noise; `correlate` starts from it. See `dvcpipe.dvc.register`.
"""

from dvcpipe.dvc.engine import correlate
from dvcpipe.dvc.field import DisplacementField
from dvcpipe.dvc.interp import NAN_POLICIES, interpolate_field, interpolate_field_reference
from dvcpipe.dvc.noise import cramer_rao_bound, estimate_noise, residual_sd
from dvcpipe.dvc.register import Preregistration, preregister
from dvcpipe.dvc.series import correlate_series, sample_field
from dvcpipe.dvc.settings import (
    MIN_GRID_POINTS,
    MIN_WINDOW,
    PRESETS,
    ResolvedSettings,
    Settings,
    WindowChoice,
    describe_presets,
)

__all__ = [
    "MIN_GRID_POINTS",
    "MIN_WINDOW",
    "NAN_POLICIES",
    "PRESETS",
    "DisplacementField",
    "Preregistration",
    "ResolvedSettings",
    "Settings",
    "WindowChoice",
    "correlate",
    "correlate_series",
    "cramer_rao_bound",
    "describe_presets",
    "estimate_noise",
    "interpolate_field",
    "interpolate_field_reference",
    "residual_sd",
    "preregister",
    "sample_field",
]
