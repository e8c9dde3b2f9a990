"""Mean ± SE over seeds of every free-edge variant, and paired differences on the same seeds.

Usage: ``python table.py OUT.csv DIR...``, each DIR holding the refit.csv of `refit.py`
and named after its pipeline file (baseline, jitter, resolution).
"""
import sys

import numpy as np
import pandas as pd

frames = []
for d in sys.argv[2:]:
    t = pd.read_csv(f"{d}/refit.csv")
    t["file"] = d.rstrip("/").split("/")[-1]
    frames.append(t)
runs = pd.concat(frames)
runs = runs[runs.converged]
# (label, file, column, the baseline column it is paired with on the same seeds)
variants = [
    ("(a) baseline: |u|, far-field frame, 2a-10a", "baseline", "n_power", "n_power"),
    ("(a2) baseline, A r^-n + B r^n over 2a-40a", "baseline", "n_finite", "n_power"),
    ("(b) cell frame (no rotation removed), 2a-10a", "baseline", "n_cell_frame", "n_power"),
    ("(c) radial component, 2a-10a", "baseline", "n_radial", "n_power"),
    ("(d) |u| over every ring, 1a-50a", "baseline", "n_wide", "n_power"),
    ("(d2) radial component over every ring, 1a-50a", "baseline", "n_wide_radial", "n_radial"),
    ("(d3) A r^-n + B r^n over every ring, 1a-50a", "baseline", "n_wide_finite", "n_finite"),
    ("(e) jitter 0.4", "jitter", "n_power", "n_power"),
    ("(e2) jitter 0.4, radial component", "jitter", "n_radial", "n_radial"),
    ("(e3) jitter 0.4, A r^-n + B r^n over 2a-40a", "jitter", "n_finite", "n_finite"),
    ("(f) a/h = 4", "resolution", "n_power", "n_power"),
    ("(f2) a/h = 4, radial component", "resolution", "n_radial", "n_radial"),
    ("(f3) a/h = 4, A r^-n + B r^n over 2a-40a", "resolution", "n_finite", "n_finite"),
    ("(f4) a/h = 4, cell frame", "resolution", "n_cell_frame", "n_cell_frame"),
]
rows = []
for label, file, col, pair in variants:
    t = runs[runs.file == file]
    for (c, rho), g in t.groupby(["connectivity", "rho"]):
        v = g[col].dropna()
        base = runs[(runs.file == "baseline") & (runs.connectivity == c) & (runs.rho == rho)]
        m = g[["seed", col]].merge(base[["seed", pair]].rename(columns={pair: "base"}),
                                   on="seed").dropna()
        diff = m[col] - m["base"]
        rows.append({"variant": label, "file": file, "column": col, "connectivity": c,
                     "rho": rho, "mean": v.mean(), "se": v.std(ddof=1) / np.sqrt(len(v)),
                     "sd": v.std(ddof=1), "seeds": len(v), "paired_with": pair,
                     "paired_seeds": len(diff), "paired_diff": diff.mean(),
                     "paired_diff_se": diff.std(ddof=1) / np.sqrt(len(diff)),
                     "solve_s_total": g.solve_s.sum(), "solve_s_min": g.solve_s.min(),
                     "solve_s_max": g.solve_s.max()})
out = pd.DataFrame(rows)
out.to_csv(sys.argv[1], index=False)
piv = {}
for r in rows:
    piv.setdefault(r["variant"], {})[(r["connectivity"], r["rho"])] = (
        f"{r['mean']:.3f} ± {r['se']:.3f} ({r['seeds']})")
cells = [(6.0, 0.1), (6.0, 1.0), (8.0, 0.1), (8.0, 1.0)]
print("| variant | " + " | ".join(f"C = {c:g}, ρ = {rho:g}" for c, rho in cells) + " |")
print("|---|" + "---|" * len(cells))
for k, v in piv.items():
    print(f"| {k} | " + " | ".join(v.get(x, "—") for x in cells) + " |")
print()
print("paired differences, same seeds:")
for r in rows:
    if r["variant"].startswith("(a)"):
        continue
    print(f"  {r['variant'][:46]:46s} C={r['connectivity']:g} rho={r['rho']:g}: "
          f"{r['paired_diff']:+.3f} ± {r['paired_diff_se']:.3f} vs {r['paired_with']} "
          f"({r['paired_seeds']})")
