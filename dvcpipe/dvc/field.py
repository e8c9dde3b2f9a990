"""The result type of digital volume correlation."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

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
        Iterations, convergence history, settings, timings; ``info["converged"]`` says
        whether the iteration met its criterion.
    voxel_size : (dz, dy, dx) float, optional
        Voxel size of the correlated volumes in µm (None for fields built elsewhere).
    volume_shape : (nz, ny, nx) int, optional
        Shape of the correlated volumes in voxels (None for fields built elsewhere).
    """

    grid: tuple[np.ndarray, np.ndarray, np.ndarray]
    u: np.ndarray
    quality: np.ndarray
    valid: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    voxel_size: tuple[float, float, float] | None = None
    volume_shape: tuple[int, int, int] | None = None

    def __post_init__(self) -> None:
        if self.voxel_size is not None:
            vs = tuple(float(v) for v in np.ravel(self.voxel_size))
            if len(vs) != 3 or not all(np.isfinite(v) and v > 0 for v in vs):
                raise ValueError(f"voxel_size must be three positive numbers (dz, dy, dx) "
                                 f"µm, got {self.voxel_size!r}")
            self.voxel_size = vs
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
