"""Below percolation: n of |u| and of its radial component at C = 2.5, 3, 3.5, and a/h = 3.

Usage: ``python table.py OUT.csv [RESOLUTION_RUNS.csv ...]``. The a/h = 2 runs are the
scorecard's (`benchmarks/scorecard.py`, ``Results.runs("percolation_below")``: fig3_circle's
seeds 0-1 completed by ``below/runs.csv``); each RESOLUTION_RUNS is a ``runs.csv`` of
pipelines/percolation_resolution.toml (``resolution/``, C = 3 at a/h = 3) or
percolation_resolution_4.toml (``resolution_4/``, a/h = 4), compared with the a/h = 2 runs
of the same C and seeds. Mean ± SE over the converged
seeds (unconverged runs counted, left out), drops paired by seed, the resolution shift as
the difference of the means (a seed makes another network at another a/h).
"""
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
import scorecard

COLUMNS = ("n_power", "n_finite", "n_radial")


def stat(values: pd.Series, n_run: int) -> dict:
    s = scorecard.Stat.of(values.to_numpy(float), n_run)
    return {"mean": s.mean, "se": s.se, "sd": s.sd, "seeds": s.n, "runs": n_run,
            "half_width_95": s.half_width}


def cells(runs: pd.DataFrame, label: str) -> list[dict]:
    rows = []
    ok = runs[runs["converged"].astype(bool)]
    for (c, rho), g in runs.groupby(["connectivity", "rho"]):
        good = ok[(ok.connectivity == c) & (ok.rho == rho)]
        for col in COLUMNS:
            rows.append({"set": label, "quantity": col, "connectivity": c, "rho": rho,
                         **stat(good[col], len(g)),
                         "solve_s_total": g.solve_s.sum(), "solve_s_max": g.solve_s.max()})
    for c, g in runs.groupby("connectivity"):
        for col in COLUMNS:
            piv = ok[ok.connectivity == c].pivot_table(index="seed", columns="rho",
                                                       values=col)
            if {0.1, 1.0} <= set(piv.columns):
                d = (piv[1.0] - piv[0.1]).dropna()
                n_run = len(set(g.seed))
                rows.append({"set": label, "quantity": f"drop {col}", "connectivity": c,
                             "rho": np.nan, **stat(d, n_run)})
    return rows


def main() -> None:
    res = scorecard.Results(Path("results/all"), None)
    below = res.runs(scorecard.BELOW)
    rows = cells(below, "a/h = 2")
    for path in sys.argv[2:]:
        fine = pd.read_csv(path)
        config = json.loads((Path(path).parent / "config.resolved.json").read_text())
        ah = f"a/h = {config['params']['resolution']:g}"
        rows += cells(fine, ah)
        coarse = below[below.seed.isin(fine.seed.unique())
                       & below.connectivity.isin(fine.connectivity.unique())]
        rows += cells(coarse, f"a/h = 2, the seeds and C of {ah}")
    out = pd.DataFrame(rows)
    out.to_csv(sys.argv[1], index=False)
    for label, g in out.groupby("set", sort=False):
        print(f"\n{label}")
        for _, r in g.iterrows():
            rho = "" if np.isnan(r.rho) else f" rho={r.rho:g}"
            print(f"  C={r.connectivity:g}{rho} {r.quantity:16s} {r['mean']:.3f} ± "
                  f"{r.se:.3f} (SD {r.sd:.3f}; {r.seeds}/{r.runs}) ±95 {r.half_width_95:.3f}")


if __name__ == "__main__":
    main()
