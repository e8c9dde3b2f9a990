"""Constitutive robustness of the microbuckling drop: WLC stiffening early, a finite
buckling strain, and ρ well below 1 at C = 3 and 5.

Usage: ``python table.py OUT.csv`` from this directory's parent's parent's parent (the
repository root does too): reads ``wlc/``, ``buckling_001/``, ``buckling_005/``,
``buckling_025/`` and ``rho/`` (each a ``runs.csv``), and pairs them by seed with the
bilinear runs of the same networks: ``../free_edge/baseline/runs.csv`` (C = 6, 8) and the
scorecard's below-percolation runs (C = 3: fig3_circle's seeds 0-1 and
percolation_below.toml's). Mean ± SE over converged seeds; unconverged runs counted.
"""
import sys
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))
import scorecard

HERE = Path(__file__).resolve().parent

COLUMNS = ("n_power", "n_finite", "n_radial")


def load(name: str) -> pd.DataFrame | None:
    path = HERE / name / "runs.csv"
    return pd.read_csv(path) if path.exists() else None


def bilinear() -> pd.DataFrame:
    """The default-law runs, one per (C, ρ, seed)."""
    base = pd.read_csv(HERE.parent / "free_edge" / "baseline" / "runs.csv")
    below = scorecard.Results(Path("results/all"), None).runs(scorecard.BELOW)
    both = pd.concat([base, below], ignore_index=True)
    return both.drop_duplicates(["connectivity", "rho", "seed"])


def stat(v: pd.Series, n_run: int) -> dict:
    s = scorecard.Stat.of(v.to_numpy(float), n_run)
    return {"mean": s.mean, "se": s.se, "sd": s.sd, "seeds": s.n, "runs": n_run}


def ok(t: pd.DataFrame) -> pd.DataFrame:
    return t[t["converged"].astype(bool)]


def values(t: pd.DataFrame, c: float, rho: float, col: str) -> pd.Series:
    g = ok(t)
    g = g[np.isclose(g.connectivity, c) & np.isclose(g.rho, rho)]
    return g.set_index("seed")[col]


def n_run(t: pd.DataFrame, c: float, rho: float) -> int:
    return int((np.isclose(t.connectivity, c) & np.isclose(t.rho, rho)).sum())


def main() -> None:
    base = bilinear()
    rows = []

    def add(study, law, c, rho, col, what, v, runs, **extra):
        rows.append({"study": study, "law": law, "connectivity": c, "rho": rho,
                     "quantity": col, "what": what, **stat(v, runs), **extra})

    variants = [("wlc", "wlc eps_c = 0.1")] + [
        (f"buckling_{t}", f"bilinear eps_b = 0.{t}") for t in ("001", "005", "025")]
    for name, law in variants:
        t = load(name)
        if t is None:
            continue
        for (c, rho), g in t.groupby(["connectivity", "rho"]):
            seeds = sorted(g.seed)
            for col in COLUMNS:
                v = values(t, c, rho, col)
                b = values(base, c, rho, col).reindex(seeds)
                add(name, law, c, rho, col, "n", v, len(g),
                    solve_s_total=g.solve_s.sum(), solve_s_max=g.solve_s.max())
                add(name, law, c, rho, col, "n - bilinear (same seeds)", (v - b).dropna(),
                    len(g))
                own = bool((np.isclose(t.connectivity, c) & np.isclose(t.rho, 1.0)).any())
                hi = t if own else base
                one = values(hi, c, 1.0, col).reindex(seeds)
                if rho == 0.1:
                    add(name, law, c, rho, col, "drop: n(rho = 1) - n(rho = 0.1)",
                        (one - v).dropna(), len(g),
                        rho1_from="this law" if hi is t else "bilinear (same seeds)")
    t = load("rho")
    if t is not None:
        t = pd.concat([t, base[base.connectivity.isin(t.connectivity.unique())
                               & np.isclose(base.rho, 1.0)]], ignore_index=True)
        for (c, rho), g in t.groupby(["connectivity", "rho"]):
            seeds = sorted(g.seed)
            for col in COLUMNS:
                v = values(t, c, rho, col)
                add("rho", "bilinear", c, rho, col, "n", v, len(g),
                    solve_s_total=g.solve_s.sum(), solve_s_max=g.solve_s.max())
                ref = values(t, c, 0.1, col).reindex(seeds)
                if rho != 0.1:
                    add("rho", "bilinear", c, rho, col, "n(rho) - n(0.1) (same seeds)",
                        (v - ref).dropna(), len(g))
    out = pd.DataFrame(rows)
    out.to_csv(sys.argv[1], index=False)
    for _, r in out.iterrows():
        print(f"{r.study:13s} C={r.connectivity:g} rho={r.rho:g} {r.quantity:9s} "
              f"{r.what:34s} {r['mean']:+.3f} ± {r.se:.3f} (SD {r.sd:.3f}; "
              f"{r.seeds}/{r.runs})")


if __name__ == "__main__":
    main()
