"""Correlation settings: presets, physical units, and the window chosen from the data.

A `Settings` holds every knob of `dvcpipe.dvc.correlate`. The subset window and the grid
spacing may be given in voxels, in µm, or left automatic; `Settings.resolve` turns them into
voxel triples (z, y, x) for one volume and says why (`WindowChoice`).

The automatic window is the smallest one, near-cubic in µm, whose predicted random error
meets `target_error` (voxels, worst axis). The prediction is the Cramér–Rao bound of subset
correlation (`dvcpipe.dvc.noise.cramer_rao_bound`: the reference's own intensity gradients
and noise, over subsets outside the mask) times `EFFICIENCY`, the measured ratio of the
engine's random error to that bound. The search starts at `AUTO_MIN_EDGE` voxels along the
coarsest axis and stops where the grid would keep fewer than `AUTO_GRID_POINTS` points along
an axis (`MIN_GRID_POINTS` in volumes too small for that), or at ``max_window_um`` (which
`Settings.resolve` sets where a caller's ``room`` test needs a smaller window). The spacing
is half the window.
See docs/dvc.md for the measurements behind the constants.

Public surface
--------------
Settings(window, spacing, window_um, spacing_um, target_error, passes, ...) : frozen
    Settings.from_preset(name="balanced", **overrides) -> Settings
    Settings.with_overrides(overrides=None, /, **more) -> Settings: the one way to change
        settings (None keeps a value; a window or spacing in one unit clears the other)
    Settings.resolve(reference, voxel_size, *, mask=None, room=None)
        -> (ResolvedSettings, WindowChoice)
ResolvedSettings : the settings of one volume, window and spacing in voxels (z, y, x), the
    voxel size; ``window_um``, ``spacing_um``, ``clearance_box_um`` (half-edges of the box a
    sample depends on), ``as_settings()``, ``ResolvedSettings.from_record(mapping)``
WindowChoice : the window and spacing used, their source, the predicted error, the target,
    the volume and the grid; ``str()`` is one or two lines
PRESETS : dict name -> the preset's values ("fast", "balanced", "accurate")
describe_presets() -> text: each preset's window/spacing rule and its other numbers
predicted_error(volume, noise_sd, window, spacing, *, mask, texture) -> (error, n_subsets)
MIN_WINDOW, MIN_GRID_POINTS, AUTO_GRID_POINTS, AUTO_MIN_EDGE, EFFICIENCY : the limits and
    the measured factor
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dvcpipe.dvc import subpixel as _subpixel
from dvcpipe.dvc import warp as _warp
from dvcpipe.dvc.grid import make_grid
from dvcpipe.dvc.noise import bound_from_moments, estimate_noise, subset_moments
from dvcpipe.errors import InputError, check_voxel_size

__all__ = [
    "AUTO_GRID_POINTS",
    "AUTO_MIN_EDGE",
    "EFFICIENCY",
    "MIN_GRID_POINTS",
    "MIN_WINDOW",
    "PRESETS",
    "REFINEMENTS",
    "ResolvedSettings",
    "Settings",
    "WindowChoice",
    "describe_presets",
    "predicted_error",
]

#: Smallest subset edge (voxels, every axis) accepted anywhere: the narrowest FFT search
#: after the first iteration is two voxels, a quarter of the window.
MIN_WINDOW = 4
#: Fewest grid points along any axis: every interior point then has a neighbour on both
#: sides (the median test, the field's gradient in the midpoint mapping, sampling along
#: paths). A volume that cannot hold that many is an error, never a coarser grid.
MIN_GRID_POINTS = 3
#: Grid points per axis the automatic window leaves where the volume allows (else
#: `MIN_GRID_POINTS`): a field with an interior, and room for paths from a cell to reach
#: twice the distance at which their windows clear it. In a 40 µm thick volume at low
#: photon counts a larger window left no such path (docs/experiment.md).
AUTO_GRID_POINTS = 5
#: Smallest automatic subset edge along the coarsest voxel axis (voxels): smaller windows
#: lose many grid points to the validity tests on fibre volumes (docs/dvc.md, section
#: "Settings, physical units and the automatic window").
AUTO_MIN_EDGE = 8
#: Random error of `correlate` (FFT increments, worst axis, RMS over grid points) over the
#: Cramér–Rao bound as `predicted_error` computes it (global noise estimate, median over
#: subsets). The value is the top of the range found on synthetic fibre volumes, so the
#: predicted error is an upper estimate in all but the most blurred, dimmest case
#: (the table is in docs/dvc.md, section "Settings, physical units and the automatic window").
EFFICIENCY = 1.5
# Subsets of the reference on which the error is predicted (spread evenly over the grid).
_MAX_SUBSETS = 256

#: Increment estimators once the warp is within capture range (the ``refine`` option):
#: "fft" (the default) the FFT correlation in every iteration; "gauss-newton" a step of the
#: zero-lag ZNCC per subset from image gradients (`dvcpipe.dvc.refine`); "hybrid"
#: Gauss-Newton until converged, then one FFT iteration. docs/dvc.md compares them.
REFINEMENTS = ("gauss-newton", "hybrid", "fft")

_COMMON: dict[str, Any] = {
    "window": None,
    "spacing": None,
    "window_um": None,
    "spacing_um": None,
    "coarse_iterations": 3,
    "min_quality": 0.3,
    "texture": 1.5,
    "min_coverage": 0.5,
    "max_saturated": 0.25,
    "median_eps": 0.1,
    "median_threshold": 2.0,
    "memory_mb": 256.0,
    "refine": "fft",
    "presmooth": 0.0,
    "predictor_passes": 1,
    "preregister": True,
    "capture": 20.0,
    "min_significance": 4.0,
}

#: Named settings. Window and spacing automatic in every preset (they differ in the error
#: target, voxels); `passes` are the window multiples of the coarse-to-fine passes (the last
#: is 1, the final window); `tolerance` in voxels.
PRESETS: dict[str, dict[str, Any]] = {
    "fast": {**_COMMON, "target_error": 0.04, "passes": (2, 1), "max_iterations": 3,
             "tolerance": 0.02, "interpolation": "linear", "subpixel": "gaussian"},
    "balanced": {**_COMMON, "target_error": 0.02, "passes": (2, 1), "max_iterations": 8,
                 "tolerance": 0.005, "interpolation": "omoms", "subpixel": "gaussian"},
    "accurate": {**_COMMON, "target_error": 0.01, "passes": (4, 2, 1), "max_iterations": 15,
                 "tolerance": 0.001, "interpolation": "quintic", "subpixel": "quadratic"},
}


def _voxel_triple(value: Any, name: str, minimum: int) -> tuple[int, int, int]:
    arr = np.asarray(value, dtype=object)
    if arr.ndim > 1 or arr.size not in (1, 3):
        raise InputError(f"{name} must be an int or three ints (z, y, x), got {value!r}")
    try:
        f = np.broadcast_to(np.asarray(arr.ravel(), dtype=float), (3,))
    except (TypeError, ValueError):
        raise InputError(f"{name} must be an int or three ints (z, y, x), got {value!r}") from None
    if not np.all(np.isfinite(f)):
        raise InputError(f"{name} must be finite, got {value!r}")
    if np.any(f != np.round(f)):
        raise InputError(f"{name} must be whole voxels, got {value!r}")
    out = tuple(int(v) for v in f)
    if min(out) < minimum:
        raise InputError(f"{name} must be at least {minimum} voxel(s) on every axis, got "
                         f"{out}")
    return out


def _positive_um(value: Any, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be one number of µm, got {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise InputError(f"{name} must be a positive number of µm, got {value!r}")
    return v


@dataclass(frozen=True)
class Settings:
    """Every knob of `dvcpipe.dvc.correlate`, checked once; immutable.

    Build one with `Settings.from_preset` (a preset plus overrides) or directly (the
    defaults are the "balanced" preset's).

    Parameters
    ----------
    window, spacing : int or (z, y, x) ints, optional
        Final subset edge and grid spacing in voxels.
    window_um, spacing_um : float, optional
        The same in µm, one number: per axis ``round(value / voxel size)`` voxels (at least
        `MIN_WINDOW`, resp. 1), i.e. near-cubic in µm. Give at most one of `window` and
        `window_um` (and of `spacing` and `spacing_um`). With neither, the window is chosen
        from the data (see the module docstring) and the spacing is half the window.
    target_error : float
        Random error (voxels, worst axis) the automatic window aims at.
    max_window_um : float, optional
        Largest edge of an automatic window, µm (per axis at least `MIN_WINDOW` voxels),
        below `AUTO_MIN_EDGE` voxels where needed; ignored when the window is given.
        Unset, `Settings.resolve` given a ``room`` requirement sets it where the window
        must be smaller (e.g. for paths from the cells, `dvcpipe.paths.room_for_paths`).
    passes : tuple of int
        Window multiples of the coarse-to-fine passes, ending with 1.
    coarse_iterations, max_iterations : int
        Iteration caps of the coarse passes and of the final pass.
    tolerance : float
        Convergence threshold on the estimated distance of the field from the iteration's
        fixed point (the RMS change, scaled up for a slow contraction), voxels.
    interpolation : {"quintic", "cubic", "omoms", "linear"}
        Image interpolation of the warp: quintic or cubic B-spline, cubic O-MOMS (the
        cubic's cost, a smaller interpolation error), or trilinear.
    subpixel : {"gaussian", "quadratic"}
    min_quality : float
        Smallest accepted ZNCC peak, in [-1, 1].
    texture : float
        A subset needs a standard deviation above `texture` times the image noise.
    min_coverage, max_saturated : float
        Least usable and most saturated fraction of a subset's voxels, in [0, 1].
    median_eps, median_threshold : float
        Normalised median test: noise level (voxels) and threshold.
    memory_mb : float
        Memory budget of one FFT batch, MiB.
    refine : {"fft", "hybrid", "gauss-newton"}
        Increment estimator after the first iterations (`REFINEMENTS`).
    presmooth : float or (z, y, x) floats
        Gaussian sd (voxels) applied to both volumes before correlating; 0 for none.
    predictor_passes : int or None
        Binomial passes (per grid axis) that smooth the field warping the volumes between
        iterations. One pass removes the grid-Nyquist mode, which overlapping windows cannot
        see; more smooth the steep field next to a cell, which the measured increments then
        inherit (docs/experiment.md measures it). None: one pass per window/spacing, about
        one window.
    preregister : bool
        Find the dominant translation of the whole volumes first (phase correlation,
        `dvcpipe.dvc.register.preregister`) and start every point from it; with an
        `initial` field, move the guess by a drift it misses by more than two blocks.
        Recorded in ``info["preregistration"]``.
    capture : float
        Largest displacement (voxels, per axis) the passes are sized to find without a
        guess, capped at a quarter of the volume's extent along each axis: the first
        pass's window is at least three times what remains to be found (all of it
        without a confident pre-registration; after one, a quarter of it, at least two
        of the pre-registration's blocks), doublings of the `passes` in front until it
        is. 0: the passes are the `passes` multiples of the final window alone.
    min_significance : float
        A ZNCC peak must also exceed this many standard deviations of the ZNCC that two
        unrelated subsets of the volumes' textures reach by chance
        (`dvcpipe.dvc.register.chance_correlation`), in Fisher's z = atanh(ZNCC) (the peak
        must exceed tanh(min_significance · SD)); 0 leaves `min_quality` alone.
    preset : str
        The preset these settings started from (recorded in the result).
    """

    window: tuple[int, int, int] | None = None
    spacing: tuple[int, int, int] | None = None
    window_um: float | None = None
    spacing_um: float | None = None
    target_error: float = 0.02
    max_window_um: float | None = None
    passes: tuple[int, ...] = (2, 1)
    coarse_iterations: int = 3
    max_iterations: int = 8
    tolerance: float = 0.005
    interpolation: str = "omoms"
    subpixel: str = "gaussian"
    min_quality: float = 0.3
    texture: float = 1.5
    min_coverage: float = 0.5
    max_saturated: float = 0.25
    median_eps: float = 0.1
    median_threshold: float = 2.0
    memory_mb: float = 256.0
    refine: str = "fft"
    presmooth: tuple[float, float, float] = (0.0, 0.0, 0.0)
    predictor_passes: int | None = 1
    preregister: bool = True
    capture: float = 20.0
    min_significance: float = 4.0
    preset: str = "balanced"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if self.window is not None and self.window_um is not None:
            raise InputError("give window (voxels) or window_um (µm), not both")
        if self.spacing is not None and self.spacing_um is not None:
            raise InputError("give spacing (voxels) or spacing_um (µm), not both")
        if self.window is not None:
            set_(self, "window", _voxel_triple(self.window, "window", MIN_WINDOW))
        if self.spacing is not None:
            set_(self, "spacing", _voxel_triple(self.spacing, "spacing", 1))
        if self.window_um is not None:
            set_(self, "window_um", _positive_um(self.window_um, "window_um"))
        if self.spacing_um is not None:
            set_(self, "spacing_um", _positive_um(self.spacing_um, "spacing_um"))
        if not float(self.target_error) > 0:
            raise InputError(f"target_error must be > 0 voxels, got {self.target_error!r}")
        if self.max_window_um is not None:
            set_(self, "max_window_um", _positive_um(self.max_window_um, "max_window_um"))
        try:
            passes = tuple(int(p) for p in np.atleast_1d(self.passes))
        except (TypeError, ValueError):
            passes = ()
        if not passes or min(passes) < 1 or passes[-1] != 1:
            raise InputError(f"passes must be window multiples ending with 1, got "
                             f"{self.passes!r}")
        set_(self, "passes", passes)
        for name, low in (("coarse_iterations", 0), ("max_iterations", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not float(v) == int(v) or int(v) < low:
                raise InputError(f"{name} must be an integer >= {low}, got {v!r}")
            set_(self, name, int(v))
        if not float(self.tolerance) > 0:
            raise InputError(f"tolerance must be > 0 voxels, got {self.tolerance!r}")
        if self.interpolation not in _warp.INTERPOLATIONS:
            raise InputError(f"interpolation must be one of {sorted(_warp.INTERPOLATIONS)}, "
                             f"got {self.interpolation!r}")
        if self.subpixel not in _subpixel.ESTIMATORS:
            raise InputError(f"subpixel must be one of {_subpixel.ESTIMATORS}, "
                             f"got {self.subpixel!r}")
        if not -1.0 <= float(self.min_quality) <= 1.0:
            raise InputError(f"min_quality must be in [-1, 1], got {self.min_quality!r}")
        for name in ("min_coverage", "max_saturated"):
            if not 0.0 <= float(getattr(self, name)) <= 1.0:
                raise InputError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        for name in ("texture", "median_eps", "median_threshold", "memory_mb"):
            if not float(getattr(self, name)) >= 0 or (name == "memory_mb"
                                                        and not self.memory_mb > 0):
                raise InputError(f"{name} must be {'> 0' if name == 'memory_mb' else '>= 0'}"
                                 f", got {getattr(self, name)!r}")
        if self.refine not in REFINEMENTS:
            raise InputError(f"refine must be one of {REFINEMENTS}, got {self.refine!r}")
        p = np.asarray(self.presmooth, dtype=object)
        try:
            ps = np.broadcast_to(np.asarray(p.ravel(), dtype=float), (3,)) if (
                p.ndim <= 1 and p.size in (1, 3)) else None
        except (TypeError, ValueError):
            ps = None
        if ps is None or not np.all(np.isfinite(ps)) or np.any(ps < 0):
            raise InputError(f"presmooth must be one or three Gaussian sds >= 0 (voxels, "
                             f"z, y, x), got {self.presmooth!r}")
        set_(self, "presmooth", tuple(float(v) for v in ps))
        pp = self.predictor_passes
        if pp is not None:
            if isinstance(pp, bool) or not float(pp) == int(pp) or int(pp) < 1:
                raise InputError(f"predictor_passes must be an integer >= 1 or None, got "
                                 f"{pp!r}")
            set_(self, "predictor_passes", int(pp))
        if not isinstance(self.preregister, bool | np.bool_):
            raise InputError(f"preregister must be True or False, got {self.preregister!r}")
        set_(self, "preregister", bool(self.preregister))
        for name in ("capture", "min_significance"):
            try:
                v = float(getattr(self, name))
            except (TypeError, ValueError):
                v = float("nan")
            if not (np.isfinite(v) and v >= 0):
                raise InputError(f"{name} must be a number >= 0, got {getattr(self, name)!r}")
        for name in ("target_error", "tolerance", "min_quality", "texture", "min_coverage",
                     "max_saturated", "median_eps", "median_threshold", "memory_mb",
                     "capture", "min_significance"):
            set_(self, name, float(getattr(self, name)))

    @classmethod
    def from_preset(cls, name: str = "balanced", **overrides: Any) -> Settings:
        """A preset's settings with some replaced (`Settings.with_overrides`).

        Parameters
        ----------
        name : {"fast", "balanced", "accurate"}
        **overrides
            Any field of `Settings` but ``preset``; None keeps the preset's value.

        Raises
        ------
        InputError
            Unknown preset or setting, or a value out of range.

        Examples
        --------
        >>> s = Settings.from_preset("accurate", window_um=8.0, refine="hybrid")
        >>> s.interpolation, s.window_um, s.window
        ('quintic', 8.0, None)
        """
        if name not in PRESETS:
            raise InputError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
        return cls(**PRESETS[name], preset=name).with_overrides(overrides)

    def with_overrides(self, overrides: Mapping[str, Any] | None = None, /,
                       **more: Any) -> Settings:
        """A copy with the settings in `overrides` (and `more`) replaced, checked again.

        None keeps a value. A window given in one unit clears the other unit's value
        (``window`` and ``window_um``; ``spacing`` and ``spacing_um``), so that a given
        window replaces an automatic or physical one; both units of one at once is an error.

        Parameters
        ----------
        overrides : mapping, optional
            Field name -> value; any field of `Settings` but ``preset``.
        **more
            More of the same.

        Raises
        ------
        InputError
            An unknown setting (the message lists the valid ones), or a value out of range.

        Examples
        --------
        >>> s = Settings.from_preset("fast", window_um=8.0)
        >>> s.with_overrides({"window": 12, "tolerance": None}).window, s.tolerance
        ((12, 12, 12), 0.02)
        """
        if overrides is not None and not isinstance(overrides, Mapping):
            raise InputError(f"settings overrides must be a mapping of names to values, got "
                             f"{type(overrides).__name__}")
        merged = {**(overrides or {}), **more}
        fields = {f.name for f in dataclasses.fields(self)} - {"preset"}
        unknown = sorted(set(merged) - fields)
        if unknown:
            raise InputError(f"unknown setting(s) {unknown}; choose from {sorted(fields)}")
        given = {k: v for k, v in merged.items() if v is not None}
        if not given:
            return self
        for vox, um in (("window", "window_um"), ("spacing", "spacing_um")):
            if vox in given and um not in given:
                given[um] = None
            if um in given and vox not in given:
                given[vox] = None
        return dataclasses.replace(self, **given)

    def resolve(self, reference: np.ndarray, voxel_size: Sequence[float], *,
                mask: np.ndarray | None = None,
                room: Callable[[ResolvedSettings], bool] | None = None
                ) -> tuple[ResolvedSettings, WindowChoice]:
        """Window and spacing in voxels for one volume, and why.

        Parameters
        ----------
        reference : array_like, shape (nz, ny, nx)
            The reference volume (its texture and noise choose an automatic window).
        voxel_size : (dz, dy, dx)
            Voxel size in µm.
        mask : array_like of bool, shape (nz, ny, nx), optional
            True marks voxels left out (e.g. the cell): subsets touching it are not used
            to predict the error.
        room : callable, optional
            ``room(candidate) -> bool``: whether a window and spacing (a `ResolvedSettings`)
            leave what the caller needs, e.g. room for paths from the cells
            (`dvcpipe.paths.room_for_paths`). An automatic window without a given
            `max_window_um` that fails it is capped: ``max_window_um`` is lowered, one
            finest voxel edge at a time, to the largest edge whose window (of the chosen
            one's shape, at most it along every axis) passes, and the window is chosen
            again under that cap (and checked again, lowering the cap further where it
            still fails). Where no smaller window passes, the first choice stays.
            ``max_window_um`` of the result is the cap used.

        Returns
        -------
        ResolvedSettings, WindowChoice

        Raises
        ------
        InputError
            The volume is too small for the settings (the message names the option to
            change), or the voxel size is not three positive numbers.
        """
        ref = np.asarray(reference, dtype=np.float32)
        if ref.ndim != 3:
            raise InputError(f"reference must be a 3D (z, y, x) array, got shape {ref.shape}")
        vs = _voxel_size(voxel_size)
        if any(self.presmooth):
            from scipy.ndimage import gaussian_filter

            ref = gaussian_filter(ref, self.presmooth, output=np.float32, mode="nearest")
        return resolve_for(self, ref, vs, mask=mask, room=room)


def _voxel_size(voxel_size: Sequence[float]) -> np.ndarray:
    return np.asarray(check_voxel_size(voxel_size), dtype=np.float64)


@dataclass(frozen=True)
class ResolvedSettings:
    """The settings of one correlation: window and spacing resolved in voxels, per axis.

    Every field of `Settings` but ``window_um`` and ``spacing_um``, which are resolved into
    `window` and `spacing`, plus the `voxel_size` they were resolved with. Made by
    `Settings.resolve`; `dvcpipe.dvc.correlate` records it as
    `DisplacementField.settings`.

    Attributes
    ----------
    window, spacing : (z, y, x) ints
        Final subset edge and grid spacing, voxels.
    voxel_size : (dz, dy, dx) floats
        µm.
    max_window_um : float or None
        The cap the automatic window had (given, or set to leave `room` in
        `Settings.resolve`); None without one.
    target_error, passes, ..., preset
        As in `Settings`.
    """

    window: tuple[int, int, int]
    spacing: tuple[int, int, int]
    voxel_size: tuple[float, float, float]
    target_error: float
    max_window_um: float | None
    passes: tuple[int, ...]
    coarse_iterations: int
    max_iterations: int
    tolerance: float
    interpolation: str
    subpixel: str
    min_quality: float
    texture: float
    min_coverage: float
    max_saturated: float
    median_eps: float
    median_threshold: float
    memory_mb: float
    refine: str
    presmooth: tuple[float, float, float]
    predictor_passes: int | None
    preregister: bool
    capture: float
    min_significance: float
    preset: str

    @property
    def window_um(self) -> tuple[float, float, float]:
        """The window's edges (z, y, x), µm."""
        return tuple(float(w * d) for w, d in zip(self.window, self.voxel_size, strict=True))

    @property
    def spacing_um(self) -> tuple[float, float, float]:
        """The grid spacing (z, y, x), µm."""
        return tuple(float(s * d) for s, d in zip(self.spacing, self.voxel_size, strict=True))

    @property
    def clearance_box_um(self) -> tuple[float, float, float]:
        """Half-edges (z, y, x) µm of the box a sample's measured value depends on.

        A sample between grid points is interpolated from the 8 around it, and each of
        those is the displacement of a correlation window: the value depends on the image
        within half a window plus one grid spacing of the sample.
        """
        return tuple(float(w) for w in np.asarray(self.window, dtype=np.float64)
                     * np.asarray(self.voxel_size) / 2.0
                     + np.asarray(self.spacing, dtype=np.float64) * np.asarray(self.voxel_size))

    def as_settings(self) -> Settings:
        """These settings as `Settings` with the window and spacing given in voxels.

        Correlating with them lays out the same subsets on a volume of the same shape
        (e.g. another pair of the same series, or a calibration pair).
        """
        knobs = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                 if f.name != "voxel_size"}
        return Settings(**knobs)

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> ResolvedSettings:
        """Resolved settings from a mapping of their fields (a store's JSON record).

        Needs ``window``, ``spacing`` and ``voxel_size``; the other fields of `Settings`
        default to `Settings`' own defaults where the record lacks them (records of
        older versions); other keys are ignored.

        Raises
        ------
        InputError
            A missing or bad window, spacing or voxel size, or a value out of range.
        """
        missing = [k for k in ("window", "spacing", "voxel_size") if record.get(k) is None]
        if missing:
            raise InputError(f"a settings record needs {', '.join(missing)}")
        names = {f.name for f in dataclasses.fields(Settings)} - {"window_um", "spacing_um"}
        settings = Settings(**{k: v for k, v in record.items() if k in names})
        return _resolved(settings, settings.window, settings.spacing,
                         _voxel_size(record["voxel_size"]))


def _resolved(settings: Settings, window: Sequence[int], spacing: Sequence[int],
              vs: np.ndarray) -> ResolvedSettings:
    """`settings` with `window` and `spacing` (voxels) resolved on voxels of `vs` µm."""
    knobs = {f.name: getattr(settings, f.name) for f in dataclasses.fields(ResolvedSettings)
             if f.name not in ("window", "spacing", "voxel_size")}
    return ResolvedSettings(window=tuple(int(w) for w in window),
                            spacing=tuple(int(x) for x in spacing),
                            voxel_size=tuple(float(d) for d in vs), **knobs)


@dataclass(frozen=True)
class WindowChoice:
    """How the window and spacing of one correlation were chosen.

    Attributes
    ----------
    window, spacing : (z, y, x) voxels
    window_um : (z, y, x) µm, the window's physical size
    source : "automatic", "voxels" or "µm" (how the window was given)
    predicted_error : float
        Predicted random error of one grid point, voxels, worst axis (`EFFICIENCY` times the
        median Cramér–Rao bound over subsets of the reference); NaN without texture.
    target_error : float
        The automatic window's target, voxels.
    met : bool
        Whether the predicted error meets the target.
    volume_shape, grid_shape : (z, y, x)
    noise : float
        Noise standard deviation of the reference (its units).
    n_subsets : int
        Textured subsets the prediction used.
    reason : str
        Why this window, in words.
    """

    window: tuple[int, int, int]
    spacing: tuple[int, int, int]
    window_um: tuple[float, float, float]
    source: str
    predicted_error: float
    target_error: float
    met: bool
    volume_shape: tuple[int, int, int]
    grid_shape: tuple[int, int, int]
    noise: float
    n_subsets: int
    reason: str

    def __str__(self) -> str:
        w = "x".join(map(str, self.window))
        s = "x".join(map(str, self.spacing))
        um = "x".join(f"{v:.3g}" for v in self.window_um)
        g = "x".join(map(str, self.grid_shape))
        return (f"window {w} voxels ({um} µm, {self.source}), spacing {s}, grid {g} of a "
                f"{'x'.join(map(str, self.volume_shape))} volume\n"
                f"predicted random error {self.predicted_error:.3g} voxel (target "
                f"{self.target_error:.3g}): {self.reason}")


def predicted_error(volume: np.ndarray, noise_sd: float, window: Sequence[int],
                    spacing: Sequence[int], *, mask: np.ndarray | None = None,
                    texture: float = 1.5,
                    max_subsets: int = _MAX_SUBSETS) -> tuple[float, int]:
    """Predicted random error of correlation with these subsets, worst axis, voxels.

    `EFFICIENCY` times the median, over textured subsets of the grid (standard deviation
    above `texture` times the noise, not touching `mask`), of the Cramér–Rao bound along
    the worst axis.

    Parameters
    ----------
    volume : ndarray, shape (nz, ny, nx)
        The reference volume (carrying its noise).
    noise_sd : float
        Its noise standard deviation (`estimate_noise`).
    window, spacing : (z, y, x) voxels
    mask : ndarray of bool, optional
        Excluded voxels.
    texture : float
        The engine's texture threshold.
    max_subsets : int
        At most this many subsets, spread evenly over the grid.

    Returns
    -------
    error : float
        Voxels; NaN when no subset is textured.
    n_subsets : int
        Subsets used.
    """
    v = np.asarray(volume)
    starts = make_grid(v.shape, window, spacing).all_starts()
    if len(starts) > max_subsets:
        starts = starts[np.linspace(0, len(starts) - 1, max_subsets).round().astype(int)]
    w = tuple(int(x) for x in window)
    moments = subset_moments(v, starts, w, variance=float(noise_sd) ** 2, mask=mask)
    keep = (moments[:, 6] == 0) & (np.sqrt(moments[:, 1]) > texture * noise_sd)
    if not keep.any() or not noise_sd > 0:
        return (float("nan") if not keep.any() else 0.0), int(keep.sum())
    bound = bound_from_moments(moments[keep], w)
    return EFFICIENCY * float(np.median(np.max(bound, axis=1))), int(keep.sum())


def grid_points(n: int, window: int, spacing: int) -> int:
    """Grid points along one axis of `n` voxels (0 when the window does not fit)."""
    return (n - window) // spacing + 1 if window <= n else 0


def _half(window: Sequence[int]) -> tuple[int, int, int]:
    return tuple(max(1, round(w / 2)) for w in window)


def _largest_window(n: int, spacing: int | None, points: int = MIN_GRID_POINTS) -> int:
    """Largest window along an axis of `n` voxels that keeps `points` grid points."""
    for w in range(n, 0, -1):
        if grid_points(n, w, spacing or max(1, round(w / 2))) >= points:
            return w
    return 0


def _auto_cap(n: int, spacing: int | None) -> int:
    """Largest automatic window along an axis: `AUTO_GRID_POINTS` points where possible."""
    cap = _largest_window(n, spacing, AUTO_GRID_POINTS)
    return cap if cap >= min(AUTO_MIN_EDGE, n) else _largest_window(n, spacing)


def _fixed_spacing(settings: Settings, vs: np.ndarray) -> tuple[int, int, int] | None:
    """The spacing in voxels the settings give, or None where it follows the window."""
    if settings.spacing is not None:
        return settings.spacing
    if settings.spacing_um is not None:
        return tuple(max(1, round(settings.spacing_um / d)) for d in vs)
    return None


def _too_small(axis: int, shape, window, spacing, vs, settings: Settings) -> InputError:
    n, w, s = shape[axis], window[axis], spacing[axis]
    name = "zyx"[axis]
    have = grid_points(n, w, s)
    fixed = _fixed_spacing(settings, vs)
    fixed_spacing = None if fixed is None else fixed[axis]
    best = _largest_window(n, fixed_spacing)
    what = (f"window {w} voxels and spacing {s} leave {have} grid point(s) along {name} of "
            f"a {n} voxel volume (at least {MIN_GRID_POINTS} needed)")
    if best < MIN_WINDOW:
        return InputError(f"{what}; the volume is too small along {name} for correlation "
                          f"(a window of {MIN_WINDOW} needs "
                          f"{MIN_WINDOW + (MIN_GRID_POINTS - 1) * (fixed_spacing or 2)} "
                          "voxels)" + ("; use a smaller --spacing" if fixed_spacing else ""))
    if settings.window_um is not None:
        hint = f"use --window-um {np.floor(best * vs[axis] * 10) / 10:g} or smaller"
    elif settings.window is not None:
        hint = f"use --window {best} or smaller along {name}"
    else:
        hint = f"the automatic window is at least {w} voxels; use --window {best} or smaller"
    if fixed_spacing is not None and grid_points(n, min(w, best), fixed_spacing) < \
            MIN_GRID_POINTS:
        hint += " or a smaller --spacing"
    return InputError(f"{what}; {hint}")


def resolve_for(settings: Settings, ref: np.ndarray, vs: np.ndarray, *,
                mask: np.ndarray | None = None, noise: float | None = None,
                room: Callable[[ResolvedSettings], bool] | None = None
                ) -> tuple[ResolvedSettings, WindowChoice]:
    """`Settings.resolve` on a prepared (float32, presmoothed) reference; for the engine.

    `noise` is ``estimate_noise(ref)`` when the caller already has it; `room` as in
    `Settings.resolve`.
    """
    shape = tuple(int(n) for n in ref.shape)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != shape:
            raise InputError(f"mask shape {mask.shape} differs from the volumes' {shape}")
    noise = estimate_noise(ref) if noise is None else noise
    resolved, choice = _choose(settings, ref, vs, mask, noise)
    if room is None or settings.window is not None or settings.window_um is not None \
            or settings.max_window_um is not None:
        return resolved, choice
    # A capped choice is smaller than the window tested for room along every axis, but
    # is checked again all the same; each round lowers the cap.
    fits, limit = _room_limit(room, resolved, settings, vs)
    while not fits and limit is not None:
        settings = settings.with_overrides(max_window_um=limit)
        trial = _choose(settings, ref, vs, mask, noise)
        fits, lower = _room_limit(room, trial[0], settings, vs)
        if fits:
            resolved, choice = trial
        limit = lower
    return resolved, choice


def _room_limit(room: Callable[[ResolvedSettings], bool], resolved: ResolvedSettings,
                settings: Settings, vs: np.ndarray) -> tuple[bool, float | None]:
    """Whether `resolved` passes `room`, and else the largest smaller edge (µm) that does.

    The candidates are the chosen window with every axis cut to the edge (at least
    `MIN_WINDOW`), the edge lowered by one finest voxel at a time; the edge is None when
    none passes.
    """
    if room(resolved):
        return True, None
    fixed = _fixed_spacing(settings, vs)
    chosen = resolved.window
    step = float(vs.min())
    edge = float(np.max(np.asarray(chosen) * vs)) - step
    while edge >= MIN_WINDOW * step - 1e-9:
        trial = tuple(min(c, max(MIN_WINDOW, int(edge / d + 1e-9)))
                      for c, d in zip(chosen, vs, strict=True))
        if room(dataclasses.replace(resolved, window=trial,
                                    spacing=fixed if fixed is not None else _half(trial))):
            return False, edge
        if all(w == MIN_WINDOW for w in trial):
            break
        edge -= step
    return False, None


def _choose(settings: Settings, ref: np.ndarray, vs: np.ndarray, mask: np.ndarray | None,
            noise: float) -> tuple[ResolvedSettings, WindowChoice]:
    """The window and spacing of `settings` on `ref`: given, or automatic."""
    shape = tuple(int(n) for n in ref.shape)
    fixed_spacing = _fixed_spacing(settings, vs)

    def spacing_for(window):
        return fixed_spacing if fixed_spacing is not None else _half(window)

    def error_of(window):
        return predicted_error(ref, noise, window, spacing_for(window), mask=mask,
                               texture=settings.texture)

    if settings.window is not None or settings.window_um is not None:
        window, source, err, n_sub, reason = _given_window(settings, shape, vs, spacing_for,
                                                           error_of)
    else:
        window, source, err, n_sub, reason = _automatic_window(settings, shape, vs,
                                                               spacing_for, error_of)
    spacing = spacing_for(window)
    grid_shape = tuple(grid_points(n, w, s) for n, w, s in zip(shape, window, spacing,
                                                                 strict=True))
    choice = WindowChoice(
        window=tuple(int(w) for w in window), spacing=tuple(int(s) for s in spacing),
        window_um=tuple(float(w * d) for w, d in zip(window, vs, strict=True)),
        source=source, predicted_error=float(err), target_error=float(settings.target_error),
        met=bool(err <= settings.target_error), volume_shape=shape, grid_shape=grid_shape,
        noise=float(noise), n_subsets=n_sub, reason=reason)
    return _resolved(settings, choice.window, choice.spacing, vs), choice


def _given_window(settings: Settings, shape, vs: np.ndarray, spacing_for, error_of):
    """A window given in voxels or µm: (window, source, error, n_subsets, reason)."""
    if settings.window is not None:
        window, source = settings.window, "voxels"
    else:
        window = tuple(max(MIN_WINDOW, round(settings.window_um / d)) for d in vs)
        source = "µm"
    spacing = spacing_for(window)
    for a in range(3):
        if grid_points(shape[a], window[a], spacing[a]) < MIN_GRID_POINTS:
            raise _too_small(a, shape, window, spacing, vs, settings)
    err, n_sub = error_of(window)
    return window, source, err, n_sub, f"given in {source}"


def _automatic_window(settings: Settings, shape, vs: np.ndarray, spacing_for, error_of):
    """The smallest near-cubic window meeting the target: (window, source, error, ...)."""
    fixed_spacing = _fixed_spacing(settings, vs)
    caps = [_auto_cap(n, None if fixed_spacing is None else fixed_spacing[a])
            for a, n in enumerate(shape)]
    coarse = float(np.max(vs))
    for a in range(3):
        if caps[a] < min(AUTO_MIN_EDGE, shape[a]) or caps[a] < MIN_WINDOW:
            raise _too_small(a, shape, (AUTO_MIN_EDGE,) * 3, spacing_for(
                (AUTO_MIN_EDGE,) * 3), vs, settings)
    limit = settings.max_window_um
    capped = limit is not None and any(
        int(limit / d + 1e-9) < c for c, d in zip(caps, vs, strict=True))
    if limit is not None:
        caps = [min(c, max(MIN_WINDOW, int(limit / d + 1e-9)))
                for c, d in zip(caps, vs, strict=True)]

    def window_at(edge_um):
        return tuple(min(c, max(AUTO_MIN_EDGE, round(edge_um / d)))
                     for c, d in zip(caps, vs, strict=True))

    target = settings.target_error
    # Grow the edge by one voxel of the coarsest axis at a time: the error falls about as
    # edge^-1.5, so the first window that meets the target is the smallest one.
    window, edge = window_at(AUTO_MIN_EDGE * coarse), AUTO_MIN_EDGE * coarse
    err, n_sub = error_of(window)
    while not err <= target:
        edge += coarse
        nxt = window_at(edge)
        # The window stays near-cubic: once one axis reaches its cap, the others stop too
        # (a window long in-plane over a thin volume leaves cells no room for paths).
        if nxt == window or any(round(edge / d) > c for c, d in zip(caps, vs, strict=True)):
            break
        window = nxt
        err, n_sub = error_of(window)
    if err <= target:
        reason = "the smallest near-cubic window that meets the target"
    elif np.isnan(err):
        reason = "no textured subset: the smallest window"
    elif capped and any(w >= c for w, c in zip(window, caps, strict=True)):
        reason = f"target NOT met: the window is capped at {limit:.3g} µm (max_window_um)"
    else:
        reason = (f"target NOT met: the window is capped to leave {AUTO_GRID_POINTS} grid "
                  f"points per axis (or {MIN_GRID_POINTS} where the volume is smaller)")
    return window, "automatic", err, n_sub, reason


def describe_presets() -> str:
    """The presets in words: window/spacing rule and the other numbers (for --help)."""
    lines = [f"window: automatic unless given; the smallest near-cubic window (µm) whose "
             f"predicted random error meets the preset's target, at least {AUTO_MIN_EDGE} "
             f"voxels along the coarsest axis, at most what leaves {AUTO_GRID_POINTS} grid "
             f"points per axis ({MIN_GRID_POINTS} in small volumes); spacing: half the "
             f"window"]
    for name, p in PRESETS.items():
        lines.append(
            f"{name}: target {p['target_error']:g} voxel, passes "
            f"{'/'.join(f'{x}x' for x in p['passes'])}, {p['max_iterations']} iterations, "
            f"tolerance {p['tolerance']:g} voxel, {p['interpolation']} interpolation, "
            f"{p['subpixel']} sub-voxel, refine {p['refine']}")
    return "\n".join(lines)
