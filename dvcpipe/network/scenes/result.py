"""What one scene run returns.

Public surface: `SceneResult`. Storing it on disk is the I/O stage's job
(`dvcpipe.io.scenes`); the simulator only builds it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["SceneResult"]


@dataclass
class SceneResult:
    """Outputs of one scene run.

    Attributes
    ----------
    scene : str
        Scene name (a key of `dvcpipe.network.scenes.SCENES`).
    params : dict
        The run's parameters as plain (JSON-ready) values.
    scalars : dict
        Named numbers, flags and short strings (exponents, convergence, timings).
    arrays : dict of ndarray
        Named arrays (profiles, strain histograms, optionally full fields).
    network, solution : optional
        The network and the solver's `NetworkSolution`, kept in memory only.
    """

    scene: str
    params: dict[str, Any]
    scalars: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    network: Any = None
    solution: Any = None

    def stripped(self) -> SceneResult:
        """A copy without the in-memory network and solution (small to send and store)."""
        return SceneResult(self.scene, self.params, self.scalars, self.arrays)
