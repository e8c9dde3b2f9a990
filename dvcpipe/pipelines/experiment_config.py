"""The sections of an experiment pipeline file (``kind = "experiment"``).

Each section is a frozen dataclass whose checks raise `InputError` naming the dotted key;
`dvcpipe.pipelines.config.from_mapping` builds them from the TOML file. The run itself is in
`dvcpipe.pipelines.experiment`.

Public surface
--------------
Config : the whole file (input, dvc, cells, paths, placed, noise, drift, neighbours,
    transfer, fit, decay_dir)
InputConfig, DVCConfig, NoiseConfig, TransferConfig, DriftConfig, NeighboursConfig,
CellPaths : its sections
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from dvcpipe.dvc import Settings
from dvcpipe.errors import InputError
from dvcpipe.fit import FitOptions
from dvcpipe.paths import PathSpec
from dvcpipe.workflow import CellSpec

__all__ = ["CellPaths", "Config", "DVCConfig", "DriftConfig", "InputConfig",
           "NeighboursConfig", "NoiseConfig", "TransferConfig"]

#: Default `NeighboursConfig.max_share` by method.
_MAX_SHARE = {"subtract": 1.0, "none": 0.05}


@dataclass(frozen=True)
class InputConfig:
    """The stacks, or a finished correlation of them.

    ``stacks``: one file per time point (or files holding several), stack 0 the reference.
    ``store``: instead, a ``dvcpipe correlate`` output (``.zarr`` or ``.npz``) to analyse.
    ``channel`` is the matrix channel; ``cell_channel`` the cell's, read from ``cell_stack``
    (default: the first stack file). ``voxel_size`` (dz, dy, dx) µm overrides the files'
    calibration. ``repeat`` is a second scan of the reference, unchanged gel
    (``noise.method = "repeat"``). ``axes`` is passed to the reader for bare TIFFs, ``scene``
    picks the position of files that hold several.
    """

    stacks: list[Path] = field(default_factory=list)
    store: Path | None = None
    channel: int | str | None = None
    cell_channel: int | str | None = None
    cell_stack: Path | None = None
    voxel_size: tuple[float, float, float] | None = None
    repeat: Path | None = None
    axes: str | None = None
    scene: int | str | None = None


def _settings(self) -> Settings:
    """The `dvcpipe.dvc.Settings` these options give (the preset plus what is set)."""
    return Settings.from_preset(self.preset).with_overrides(
        {f.name: getattr(self, f.name) for f in dataclasses.fields(Settings)
         if f.name != "preset"})


# Every field of `dvcpipe.dvc.Settings` is a key of [dvc] (unset: the preset's value, and an
# automatic window), so the file reaches every setting the API does; windows, spacings and
# presmoothing take one number or three (z, y, x).
_ONE_OR_THREE = {"window": int | tuple[int, int, int], "spacing": int | tuple[int, int, int],
                 "presmooth": float | tuple[float, float, float],
                 "passes": tuple[int, ...]}
_SETTING_TYPES = typing.get_type_hints(Settings)
DVCConfig = dataclasses.make_dataclass(
    "DVCConfig",
    [("preset", str, field(default="balanced")),
     *[(f.name, _ONE_OR_THREE.get(f.name, _SETTING_TYPES[f.name]) | None, field(default=None))
       for f in dataclasses.fields(Settings) if f.name != "preset"],
     ("mode", Literal["cumulative", "incremental"], field(default="cumulative")),
     ("mask_cells", bool, field(default=True))],
    frozen=True, namespace={"settings": _settings, "__module__": __name__},
)
DVCConfig.__doc__ = """The [dvc] section: a preset, any `dvcpipe.dvc.Settings` field to override it,
the series ``mode`` ("cumulative" or "incremental") and ``mask_cells`` (leave the segmented or
given cell bodies out of the subsets). ``.settings()`` gives the `Settings`."""


@dataclass(frozen=True)
class NoiseConfig:
    """The noise of one displacement component at one grid point, µm (SD).

    ``"repeat"``: the spread of the correlation of the reference with ``input.repeat``;
    ``"roughness"``: the fields' second differences away from the cells; ``"predicted"``:
    the fields' own predicted SD per point away from the cells (`field.sd`); ``"given"``:
    ``point_sd_um``. Profiles end before |u| falls below ``snr`` times it.
    """

    method: Literal["roughness", "repeat", "predicted", "given"] = "roughness"
    point_sd_um: float | None = None
    snr: float = 5.0

    def __post_init__(self) -> None:
        if (self.method == "given") != (self.point_sd_um is not None):
            raise InputError("'noise.point_sd_um' (--noise-sd, µm per grid point) is given "
                             "exactly when 'noise.method' (--noise-from) = 'given'")
        if self.point_sd_um is not None and not self.point_sd_um > 0:
            raise InputError(f"'noise.point_sd_um' must be > 0, got {self.point_sd_um}")
        if not self.snr >= 0:
            raise InputError(f"'noise.snr' must be >= 0, got {self.snr}")


@dataclass(frozen=True)
class TransferConfig:
    """The [transfer] section: correct the fields for what the correlation does to u(r).

    ``"calibrate"``: the reference is moved by the fitted cell fields, correlated with the
    run's settings, and the fields are scaled by the ratio of the model to what came back
    (`dvcpipe.workflow.transfer`), until no cell's n changes by more than ``tolerance``,
    at most ``max_rounds`` correlations. ``"none"``: the fields as measured; u(r) then
    reads low next to the cells.
    """

    method: Literal["calibrate", "none"] = "calibrate"
    tolerance: float = 0.01
    max_rounds: int = 3

    def __post_init__(self) -> None:
        if not self.tolerance > 0:
            raise InputError(f"'transfer.tolerance' must be > 0, got {self.tolerance}")
        if not (isinstance(self.max_rounds, int) and self.max_rounds >= 1):
            raise InputError(f"'transfer.max_rounds' must be an integer >= 1, got "
                             f"{self.max_rounds}")


@dataclass(frozen=True)
class DriftConfig:
    """The [drift] section: the stage's uniform translation of each time point.

    ``"fit"``: estimated per time point from the field around the cells
    (`dvcpipe.workflow.drift`) and removed before u(r) is sampled; ``"none"``: the fields as
    measured (a drift then adds ``D · d`` to every path and the power reads low).
    """

    method: Literal["fit", "none"] = "fit"


@dataclass(frozen=True)
class NeighboursConfig:
    """The [neighbours] section: the other cells' fields in each cell's u(r).

    Fields of slowly decaying powers reach across the volume, so with several cells each
    path of one also holds the others' fields. ``"subtract"``: each cell's u(r) is sampled
    from the field minus the other cells' fields as fitted with the drift (`dvcpipe.
    workflow.drift.without_neighbours`; their near fields left out), and the spread of n
    over ``replicates`` bootstrap replicates of that fit widens the cell's interval.
    ``"none"``: every cell sampled from the field as measured. Only with two cells or more
    (listed, or found in the cell channel).

    ``max_share`` bounds the share of the other cells' fitted fields along a cell's paths
    (their sum over its profile over its own u(r)); a cell above it is not ok. Default
    (None): 1.0 with ``"subtract"``, where above it superposition of the cells' fields is
    not trusted (fibrous gels are nonlinear), and 0.05 with ``"none"``, where a field of
    about constant size added to u(r) moves n by about that share times n.
    """

    method: Literal["subtract", "none"] = "subtract"
    replicates: int = 16
    max_share: float | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.replicates, int) and 3 <= self.replicates <= 1000):
            raise InputError(f"'neighbours.replicates' must be an integer in [3, 1000], got "
                             f"{self.replicates}")
        if self.max_share is not None and not self.max_share > 0:
            raise InputError(f"'neighbours.max_share' must be > 0, got {self.max_share}")

    @property
    def share_limit(self) -> float:
        """`max_share`, or its default for `method`."""
        return _MAX_SHARE[self.method] if self.max_share is None else float(self.max_share)


@dataclass(frozen=True)
class CellPaths:
    """Paths placed for one cell (what `resolve` records; overrides [paths] for it)."""

    label: str
    paths: PathSpec


@dataclass(frozen=True)
class Config:
    """An experiment pipeline file (``kind = "experiment"``)."""

    input: InputConfig
    kind: Literal["experiment"] = "experiment"
    dvc: DVCConfig = field(default_factory=DVCConfig)
    cells: list[CellSpec] = field(default_factory=lambda: [CellSpec()])
    paths: PathSpec = field(default_factory=PathSpec)
    placed: list[CellPaths] = field(default_factory=list)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    drift: DriftConfig = field(default_factory=DriftConfig)
    neighbours: NeighboursConfig = field(default_factory=NeighboursConfig)
    transfer: TransferConfig = field(default_factory=TransferConfig)
    fit: FitOptions = field(default_factory=FitOptions)
    #: Where the fits go inside the output directory ("." for the directory itself).
    decay_dir: str = "decay"

