"""The result type of digital volume correlation."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dvcpipe.dvc.settings import ResolvedSettings
from dvcpipe.errors import check_voxel_size

__all__ = ["DisplacementField"]


@dataclass
class DisplacementField:
    """A 3D displacement field on a regular grid, axis order (z, y, x).

    Attributes
    ----------
    grid : tuple of three 1D float64 arrays
        Grid-point positions (z, y, x) in µm, in the reference configuration, measured from
        the centre of voxel (0, 0, 0).
    u : ndarray, float32, shape (3, nz, ny, nx)
        Displacement (uz, uy, ux) in µm: position in the deformed volume minus position in
        the reference volume. NaN where `valid` is false.
    quality : ndarray, float32, shape (nz, ny, nx)
        Correlation peak height (zero-normalised, 1 is a perfect match); NaN where no subset
        could be formed.
    valid : ndarray, bool, shape (nz, ny, nx)
        True where the displacement is a measurement (textured subset, peak above threshold,
        passed the outlier test).
    info : dict
        Iterations, convergence history, how the window was chosen, timings;
        ``info["converged"]`` says whether the iteration met its criterion.
    voxel_size : (dz, dy, dx) float, optional
        Voxel size of the correlated volumes in µm (None for fields built elsewhere; taken
        from `settings` when only that is given).
    volume_shape : (nz, ny, nx) int, optional
        Shape of the correlated volumes in voxels (None for fields built elsewhere).
    settings : dvcpipe.dvc.settings.ResolvedSettings, optional
        The settings the field was measured with: window and spacing in voxels, with
        their extents in µm (``window_um``, ``spacing_um``) and the box a sample depends
        on (``clearance_box_um``). None for fields built elsewhere.
    sd : ndarray, float32, shape (3, nz, ny, nx), optional
        Predicted standard deviation of (uz, uy, ux) at each grid point in µm, from the
        subset's own texture and residual (`dvcpipe.dvc.noise.residual_sd`); NaN where
        `valid` is false. None for fields built elsewhere.
    """

    grid: tuple[np.ndarray, np.ndarray, np.ndarray]
    u: np.ndarray
    quality: np.ndarray
    valid: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    voxel_size: tuple[float, float, float] | None = None
    volume_shape: tuple[int, int, int] | None = None
    settings: ResolvedSettings | None = None
    sd: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.voxel_size is not None:
            self.voxel_size = check_voxel_size(np.ravel(self.voxel_size))
        if self.settings is not None:
            if not isinstance(self.settings, ResolvedSettings):
                raise ValueError(f"settings must be a ResolvedSettings, got "
                                 f"{type(self.settings).__name__}")
            if self.voxel_size is None:
                self.voxel_size = self.settings.voxel_size
            elif self.voxel_size != self.settings.voxel_size:
                raise ValueError(f"voxel_size {self.voxel_size} differs from the settings' "
                                 f"{self.settings.voxel_size}")
        if self.volume_shape is not None:
            shape = tuple(int(n) for n in np.ravel(self.volume_shape))
            if len(shape) != 3 or min(shape) < 1:
                raise ValueError(f"volume_shape must be three positive ints (nz, ny, nx), "
                                 f"got {self.volume_shape!r}")
            self.volume_shape = shape
        self.grid = tuple(np.asarray(g, dtype=np.float64) for g in self.grid)
        shape = tuple(len(g) for g in self.grid)
        if len(shape) != 3:
            raise ValueError("grid must hold three 1D arrays (z, y, x)")
        self.u = np.asarray(self.u, dtype=np.float32)
        if self.u.shape != (3, *shape):
            raise ValueError(f"u has shape {self.u.shape}, expected {(3, *shape)}")
        self.quality = np.asarray(self.quality, dtype=np.float32)
        self.valid = np.asarray(self.valid, dtype=bool)
        for name in ("quality", "valid"):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, "
                                 f"expected {shape}")
        if self.sd is not None:
            self.sd = np.asarray(self.sd, dtype=np.float32)
            if self.sd.shape != self.u.shape:
                raise ValueError(f"sd has shape {self.sd.shape}, expected {self.u.shape}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape (nz, ny, nx)."""
        return tuple(len(g) for g in self.grid)

    @property
    def converged(self) -> bool:
        """Whether the correlation met its convergence criterion."""
        return bool(self.info.get("converged", False))

    @property
    def magnitude(self) -> np.ndarray:
        """|u| in µm, shape (nz, ny, nx), float32; NaN where invalid."""
        return np.sqrt(np.sum(self.u.astype(np.float64) ** 2, axis=0)).astype(np.float32)
