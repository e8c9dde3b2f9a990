"""How radial paths are placed: one validated specification for the API, the CLI and pipelines.

Public surface
--------------
PathSpec
    Number or directions of the paths, their start, length and step (µm), truncation, and
    the time points averaged (stack numbering: 1 is the first stack after the reference).

The same names are used everywhere:

=================  ======================  ==========================================
PathSpec field     ``dvcpipe decay``       pipeline file (``[paths]``)
=================  ======================  ==========================================
``n_paths``        ``--paths N``           ``n_paths``
``directions``     ``--direction DZ DY DX``  ``directions``
``start_um``       ``--path-start UM``     ``start_um``
``length_um``      ``--path-length UM``    ``length_um``
``step_um``        ``--path-step UM``      ``step_um``
``truncate``       ``--truncate-paths``    ``truncate``
``times``          ``--times T ...``       ``times``
=================  ======================  ==========================================
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dvcpipe.errors import InputError

__all__ = ["PathSpec"]


def _positive(value, name: str) -> None:
    if value is not None and not (isinstance(value, int | float) and np.isfinite(value)
                                  and value > 0):
        raise InputError(f"'{name}' must be a positive number of µm, got {value!r}")


@dataclass(frozen=True)
class PathSpec:
    """Straight radial paths from a cell centre.

    Attributes
    ----------
    n_paths : int
        Number of automatically chosen directions (ignored with `directions`).
    directions : list of (dz, dy, dx), optional
        Given directions (normalised when used); default: chosen through well-correlated
        matrix, spread apart (`dvcpipe.paths.choose_directions`).
    start_um : float, optional
        First sampled radius, µm. Default: from the data, the first radius at which the
        correlation windows (and the grid cell interpolated) clear the cell body on every
        path, which is where the displacement measured is the local one.
    length_um : float, optional
        Path length, µm. Default: as far as the displacement grid reaches, each path ending
        at the grid's edge.
    step_um : float, optional
        Distance between samples, µm. Default: the smallest grid spacing.
    truncate : bool
        With a given `length_um`: end a path that leaves the grid at the grid's edge
        instead of raising.
    times : list of int, optional
        Time points averaged, numbered like the stacks: 1 is the first stack after the
        reference (field 0 of a store). Default: all.
    """

    n_paths: int = 8
    directions: list[tuple[float, float, float]] | None = None
    start_um: float | None = None
    length_um: float | None = None
    step_um: float | None = None
    truncate: bool = False
    times: list[int] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.n_paths, bool) or not isinstance(self.n_paths, int | np.integer) \
                or self.n_paths < 1:
            raise InputError(f"'n_paths' (--paths) must be a positive integer, "
                             f"got {self.n_paths!r}")
        if self.directions is not None:
            dirs = np.asarray(self.directions, dtype=np.float64)
            if dirs.ndim == 1:
                dirs = dirs[None, :]
            if dirs.ndim != 2 or dirs.shape[1] != 3 or len(dirs) == 0 \
                    or not np.all(np.isfinite(dirs)):
                raise InputError(f"'directions' must be (z, y, x) triples, "
                                 f"got {self.directions!r}")
            if np.any(np.linalg.norm(dirs, axis=1) < 1e-12):
                raise InputError("a path direction is the zero vector")
            object.__setattr__(self, "directions", [tuple(map(float, d)) for d in dirs])
        _positive(self.length_um, "length_um")
        _positive(self.step_um, "step_um")
        if self.start_um is not None:
            if not (isinstance(self.start_um, int | float) and np.isfinite(self.start_um)
                    and self.start_um >= 0):
                raise InputError(f"'start_um' (--path-start) must be >= 0 µm, "
                                 f"got {self.start_um!r}")
            if self.length_um is not None and self.start_um >= self.length_um:
                raise InputError(f"'start_um' {self.start_um:g} µm must be below "
                                 f"'length_um' {self.length_um:g} µm")
        if self.times is not None:
            times = list(self.times)
            bad = [t for t in times
                   if isinstance(t, bool) or not isinstance(t, int | np.integer) or t < 1]
            if bad or not times:
                raise InputError(f"'times' must be stack time points >= 1 (0 is the "
                                 f"reference), got {self.times!r}")
            if len(set(times)) != len(times):
                raise InputError(f"'times' repeat: {times}")
            object.__setattr__(self, "times", [int(t) for t in times])

    def field_indices(self, n_fields: int) -> tuple[int, ...]:
        """Indices into a sequence of `n_fields` fields (field k is stack k + 1).

        Raises
        ------
        InputError
            A chosen time point is beyond the last stack.
        """
        if self.times is None:
            return tuple(range(n_fields))
        bad = [t for t in self.times if t > n_fields]
        if bad:
            raise InputError(f"'times' {bad} out of range: the fields are time points "
                             f"1..{n_fields} (0 is the reference)")
        return tuple(t - 1 for t in self.times)
