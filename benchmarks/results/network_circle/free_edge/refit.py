"""Re-fit the stored free-circle runs of pipelines/free_edge_*.toml under the study's variants.

Usage: ``python refit.py RUN_DIR OUT.csv``, RUN_DIR the ``--out`` of ``dvcpipe simulate`` for
a file with ``store_fields = true``. For every run in RUN_DIR/runs, with the scene's own ring
average and fits (`dvcpipe.network.scenes.circle.simulate`): the stored n_power recomputed
from the fields (a check, equal to the bit), |u| in the cell frame (no removal of the outer
disc's rigid rotation) over ``fit_range``, the stored n_radial (radial component), and over
every ring (1a to 50a): the power law on |u| and on the radial component, and
``A r^-n + B r^n`` on |u|. No new solves.
"""

import csv
import json
import sys
from pathlib import Path

import numpy as np

from dvcpipe.fit import fit_power_law
from dvcpipe.network.analysis import rigid_rotation, ring_average, ring_edges, rotate_frame
from dvcpipe.network.scenes._common import fit_profile


def refit(js: Path) -> dict:
    """One run's row (see the module docstring)."""
    meta = json.loads(js.read_text())
    p, s = meta["params"], meta["scalars"]
    z = np.load(js.with_suffix(".npz"))
    nodes, u = z["nodes"], z["displacement"]
    a, b, h = 1.0, p["outer_ratio"], 1.0 / p["resolution"]
    fr, ffr = tuple(p["fit_range"]), tuple(p["finite_fit_range"])
    omega = rigid_rotation(nodes, u, centre=(0.0, 0.0), r_min=b / 2, r_max=b)
    edges = ring_edges(a, b, h)
    far = ring_average(nodes, rotate_frame(nodes, u, omega, centre=(0.0, 0.0)),
                       centre=(0.0, 0.0), edges=edges)
    cell = ring_average(nodes, u, centre=(0.0, 0.0), edges=edges)
    f_far = fit_profile(far, fr, ffr)
    f_cell = fit_profile(cell, fr, ffr)
    wide = (a, b)
    f_wide = fit_profile(far, wide, wide)
    n_wide_radial = (fit_power_law(far.r, far.u_radial, method="log").n
                     if np.all(far.u_radial > 0) else float("nan"))
    return {
        "key": js.stem, "connectivity": p["connectivity"], "rho": p["rho"], "seed": p["seed"],
        "resolution": p["resolution"], "jitter": p["jitter"], "converged": s["converged"],
        "solve_s": s["solve_s"], "rotation_outer": s["rotation_outer"],
        "n_power": s["n_power"], "n_power_recomputed": f_far["n_power"],
        "n_finite": s["n_finite"], "n_radial": s["n_radial"],
        "n_cell_frame": f_cell["n_power"], "n_cell_frame_finite": f_cell["n_finite"],
        "n_wide": f_wide["n_power"], "n_wide_finite": f_wide["n_finite"],
        "n_wide_radial": n_wide_radial,
        "wide_r_min": float(far.r[0]), "wide_r_max": float(far.r[-1]),
    }


if __name__ == "__main__":
    run_dir, out = Path(sys.argv[1]), sys.argv[2]
    rows = [refit(js) for js in sorted((run_dir / "runs").glob("*.json"))]
    with open(out, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"{len(rows)} runs -> {out}")
