"""What one image file contributes to a stack, and how a channel or scene is picked.

Shared by the TIFF reader (`dvcpipe.io.stacks`) and the microscope-format reader
(`dvcpipe.io.formats`).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dvcpipe.errors import InputError


@dataclass
class _FileVolumes:
    """What one TIFF file contributes: loaders of its ZYX volumes and its metadata."""

    loaders: list[Callable[[], np.ndarray]]
    shape: tuple[int, int, int]
    dtype: np.dtype
    axes: str
    voxel_size: tuple[float, float, float] | None
    voxel_note: str
    reader: str
    channel: int = 0
    channel_name: str | None = None
    scene: str | None = None


def _channel_index(path: Path, channel: int | str | None, n_chan: int,
                   names: Sequence[str]) -> int:
    """The index of `channel` (an index or one of `names`) among the file's channels."""
    listed = f" ({', '.join(repr(n) for n in names)})" if names else ""
    if channel is None:
        if n_chan > 1:
            raise InputError(f"{path}: {n_chan} channels{listed}; pick the matrix channel "
                             f"with channel= / --channel 0..{n_chan - 1} or a name")
        return 0
    if isinstance(channel, str):
        if channel in names:
            return list(names).index(channel)
        folded = [n.casefold() for n in names]
        if folded.count(channel.casefold()) == 1:
            return folded.index(channel.casefold())
        if not names:
            raise InputError(f"{path}: --channel {channel!r}: the file names no channels; "
                             f"give an index 0..{n_chan - 1}")
        raise InputError(f"{path}: no channel named {channel!r}; the file's channels are"
                         f"{listed}")
    c = int(channel)
    if not 0 <= c < n_chan:
        raise InputError(f"{path}: channel {channel} out of range: the file has {n_chan} "
                         f"channel(s){listed}")
    return c


def _scene_index(path: Path, scene: int | str | None, names: Sequence[str]) -> int:
    """The index of `scene` (an index or one of `names`) among the file's scenes."""
    listed = ", ".join(repr(n) for n in names)
    if scene is None:
        if len(names) > 1:
            raise InputError(f"{path}: {len(names)} scenes ({listed}); pick one with "
                             "scene= / --scene NAME or index")
        return 0
    if isinstance(scene, str) and not re.fullmatch(r"\d+", scene.strip()):
        if scene in names:
            return list(names).index(scene)
        raise InputError(f"{path}: no scene named {scene!r}; the file's scenes are {listed}")
    index = int(scene)
    if not 0 <= index < len(names):
        raise InputError(f"{path}: scene {scene} out of range: the file's scenes are "
                         f"{listed}")
    return index
