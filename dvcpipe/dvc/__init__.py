"""Digital volume correlation (DVC).

Public surface
--------------
correlate(reference, deformed, *, voxel_size, preset, window, spacing, ...) -> DisplacementField
    Iterative FFT correlation with symmetric warping; see `dvcpipe.dvc.engine`.
correlate_series(stacks, *, mode="cumulative" | "incremental", ...) -> list[DisplacementField]
PRESETS
    Named settings: "fast", "balanced", "accurate".
DisplacementField
    The result: grid (µm), u (3, nz, ny, nx) µm, quality, valid, info.
sample_field(field, points_um) -> displacement at arbitrary points (trilinear, NaN outside).
estimate_noise(volume), cramer_rao_bound(volume, noise_sd, starts, window)
    The image noise and the noise floor of subset correlation.
"""

from dvcpipe.dvc.engine import PRESETS, correlate
from dvcpipe.dvc.field import DisplacementField
from dvcpipe.dvc.noise import cramer_rao_bound, estimate_noise
from dvcpipe.dvc.series import correlate_series, sample_field

__all__ = [
    "PRESETS",
    "DisplacementField",
    "correlate",
    "correlate_series",
    "cramer_rao_bound",
    "estimate_noise",
    "sample_field",
]
