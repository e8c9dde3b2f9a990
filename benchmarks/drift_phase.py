"""How a stage drift's sub-voxel part moves the fitted n of one cell, defaults only.

One scene of ``benchmarks/e2e_fov.py`` (layout ``single``, isotropic 1 µm voxels, PSF SD 0.6
voxel in-plane, 200 photons, seed 2: one cell with n = 0.8), the same fibres and noise
seeds, rendered again with several stage drifts per time point: none, two whole-voxel
drifts, one of about a third of a voxel, and the 3 µm drift of the benchmark's seed 2
(its whole-voxel part plus that third). Each series goes through the command line as a new
user would (``dvcpipe correlate … --channel 0 --cell-channel 1``, ``dvcpipe decay``); the
table gives n before the transfer calibration, n and its interval
(docs/experiment.md, "The sub-voxel phase").

    python benchmarks/drift_phase.py

Writes ``benchmarks/results/drift_phase.csv`` and prints the table (about a minute).
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
from e2e_fov import case_truth, write_case

from dvcpipe.cli import main as cli

OUT = Path(__file__).resolve().parent / "results" / "drift_phase.csv"
SEED = 2
# Drift per time point, µm (z, y, x).
DRIFTS = {
    "none": (0.0, 0.0, 0.0),
    "whole voxels (-2, 2, 0)": (-2.0, 2.0, 0.0),
    "whole voxels (0, 2, 2)": (0.0, 2.0, 2.0),
    "a third of a voxel": (-0.33, -0.11, 0.12),
    "3 µm (seed 2 of e2e_fov)": None,
}


def run_one(work: Path, drift) -> dict:
    truth = case_truth("single", "iso", 3.0, SEED)
    if drift is not None:
        truth["drift_um"] = list(drift)
    files = write_case(work / "stacks", truth, SEED)
    with contextlib.redirect_stdout(io.StringIO()):
        status = cli(["correlate", *files, "--channel", "0", "--cell-channel", "1",
                      "--out", str(work / "run.zarr"), "--no-progress", "--workers", "1"])
        if status == 0:
            status = cli(["decay", str(work / "run.zarr"), "--out", str(work / "fits")])
    if status != 0:
        raise RuntimeError(f"the series with drift {truth['drift_um']} failed")
    summary = json.loads((work / "fits" / "summary.json").read_text())
    fit = pd.read_csv(work / "fits" / "fits.csv").iloc[0]
    return {"drift_um": " ".join(f"{v:.2f}" for v in truth["drift_um"]),
            "n_true": truth["powers"][0],
            "n_uncalibrated": summary["transfer"]["powers"][0][str(fit["cell"])],
            "n": float(fit["n"]), "n_ci_low": float(fit["n_ci_low"]),
            "n_ci_high": float(fit["n_ci_high"]), "ok": bool(fit["ok"])}


def main() -> None:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, drift) in enumerate(DRIFTS.items()):
            rows.append({"case": name, **run_one(Path(tmp) / str(k), drift)})
            print(rows[-1], flush=True)
    table = pd.DataFrame(rows)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = OUT.with_suffix(".csv.tmp")
    table.to_csv(tmp_out, index=False, float_format="%.4f")
    tmp_out.replace(OUT)
    with pd.option_context("display.width", 200):
        print(table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    whole = table[table["case"].str.startswith(("none", "whole"))]["n"]
    print(f"whole-voxel drifts: n {whole.min():.3f}-{whole.max():.3f}; "
          f"with a sub-voxel part: {', '.join(f'{v:.3f}' for v in table['n'].iloc[3:])} "
          f"(truth {table['n_true'].iloc[0]}); spread {np.ptp(table['n']):.3f}")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
