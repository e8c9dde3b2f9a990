"""The subset layout of one correlation pass: windows every `spacing` voxels, centred.

Public surface
--------------
Grid
    First voxel of every subset along each axis and the subsets' centres (voxels).
make_grid(shape, window, spacing) -> Grid
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Grid", "make_grid"]


@dataclass(frozen=True)
class Grid:
    """Subset layout of one pass: first voxel of the subsets and their centres (voxels)."""

    window: tuple[int, int, int]
    spacing: tuple[int, int, int]
    starts: tuple[np.ndarray, np.ndarray, np.ndarray]

    @property
    def centres(self) -> tuple[np.ndarray, ...]:
        """Subset centres per axis (z, y, x), voxels."""
        # The geometric centre of an even window lies between two voxels.
        return tuple(s + (w - 1) / 2.0 for s, w in zip(self.starts, self.window, strict=True))

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape (nz, ny, nx)."""
        return tuple(len(s) for s in self.starts)

    def all_starts(self) -> np.ndarray:
        """Start corner of every subset, shape (nz * ny * nx, 3), int64, C order."""
        z, y, x = np.meshgrid(*self.starts, indexing="ij")
        return np.stack([z.ravel(), y.ravel(), x.ravel()], axis=1).astype(np.int64)


def make_grid(shape: Sequence[int], window: Sequence[int], spacing: Sequence[int]) -> Grid:
    """Subsets of `window` every `spacing` voxels, inside the volume, centred in it."""
    starts = []
    for n, w, s in zip(shape, window, spacing, strict=True):
        span = n - w
        m = span // s + 1
        offset = (span - (m - 1) * s) // 2
        starts.append(offset + s * np.arange(m, dtype=np.int64))
    return Grid(tuple(int(w) for w in window), tuple(int(s) for s in spacing), tuple(starts))
