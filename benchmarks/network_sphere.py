"""Benchmark: the 3D contracting-sphere scene, time and peak memory against size.

The target (issue 5): the 49³ sphere (117 649 nodes, about 350 k DOF in the full cube),
geometrically exact, converged in at most 120 s and within 8 GiB on 2 cores. The scene models
a quarter of the cube by default (mirror planes x = 0 and y = 0, see
`dvcpipe.network.scenes.sphere`); the full cube is the named baseline, and the table gives
the ratio quarter / full of solve time and peak memory at each size where both ran.

Networks below rigidity percolation (C < 14 here: with weak elements) are solved with the
scenes' continuation in the weak elements' rigidity (`Params.continuation`, from 1e-4 down to
1e-6); the direct solve from zero (``continuation = 0``), the named baseline for it, runs at
``--direct-sizes`` and the table gives the ratio continued / direct there.

Each case runs in its own Python process, so its peak resident memory (``ru_maxrss`` of the
child, which includes the sparse factorisation's native memory) and its tracemalloc peak
(numpy and Python allocations only) belong to that case alone. A case that passes
``--timeout`` seconds is recorded as timed out.

Usage::

    python benchmarks/network_sphere.py [--out DIR] [--sizes 17 25 33 41 49]
        [--full-sizes 17 25 33] [--direct-sizes 25 33] [--connectivity 14 3.5] [--rho 0.1]
        [--timeout 900]

Writes ``results.csv`` and ``time_memory.png`` to ``--out`` (default
``benchmarks/results/network_sphere/``) and prints the table.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path


def one(case: dict) -> dict:
    """Run one case in this process; returns its measurements."""
    import resource
    import tracemalloc

    from dvcpipe.network.scenes import sphere

    tracemalloc.start()
    t0 = time.perf_counter()
    params = sphere.Params(nodes=case["nodes"], symmetry=case["symmetry"],
                           connectivity=case["connectivity"], rho=case["rho"], seed=0,
                           continuation=case["continuation"])
    res = sphere.simulate(params)
    wall = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    s = res.scalars
    info = res.solution.info
    return {**case, "model_nodes": s["n_nodes"], "model_elements": s["n_elements"],
            "dof": s["dof"], "converged": s["converged"], "iterations": s["iterations"],
            "load_steps": info["load_steps"], "linear_solver": info["linear_solver"],
            "solve_s": s["solve_s"], "total_s": wall,
            "linear_s": info["timings"]["linear"],
            "assembly_s": info["timings"]["assembly"],
            "tracemalloc_peak_gib": peak / 2**30,
            "maxrss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
            "n_power": s["n_power"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/network_sphere"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[17, 25, 33, 41, 49])
    ap.add_argument("--full-sizes", type=int, nargs="*", default=[17, 25, 33])
    ap.add_argument("--direct-sizes", type=int, nargs="*", default=[25, 33])
    ap.add_argument("--connectivity", type=float, nargs="+", default=[14.0, 3.5])
    ap.add_argument("--rho", type=float, nargs="+", default=[0.1])
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(one(json.loads(args.one))))
        return 0

    import pandas as pd

    cases = [{"nodes": n, "symmetry": sym, "connectivity": c, "rho": rho, "continuation": 1e-4}
             for c in args.connectivity for rho in args.rho
             for sym, sizes in (("quarter", args.sizes), ("full", args.full_sizes))
             for n in sizes]
    cases += [{"nodes": n, "symmetry": "quarter", "connectivity": c, "rho": rho,
               "continuation": 0.0}
              for c in args.connectivity if c < 14.0 for rho in args.rho
              for n in args.direct_sizes]
    rows = []
    args.out.mkdir(parents=True, exist_ok=True)
    for case in cases:
        t0 = time.perf_counter()
        try:
            proc = subprocess.run([sys.executable, __file__, "--one", json.dumps(case)],
                                  capture_output=True, text=True, timeout=args.timeout,
                                  check=False)
        except subprocess.TimeoutExpired:
            row = {**case, "converged": False, "total_s": time.perf_counter() - t0,
                   "status": f"timed out after {args.timeout:g} s"}
        else:
            if proc.returncode == 0:
                row = {**json.loads(proc.stdout.strip().splitlines()[-1]), "status": "ok"}
            else:
                tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
                row = {**case, "converged": False, "status": f"failed: {tail}"}
        rows.append(row)
        print(json.dumps(row), flush=True)
        # Kept as it grows, so an interrupted scan keeps its finished cases.
        pd.DataFrame(rows).to_csv(args.out / "results.csv", index=False)
    table = pd.DataFrame(rows)
    key = ["nodes", "connectivity", "rho"]
    ok = table["status"] == "ok"
    continued = table["continuation"] > 0
    full = table[ok & (table["symmetry"] == "full")].set_index(key)
    direct = table[ok & ~continued].set_index(key)
    for col in ("solve_s", "maxrss_gib"):
        if col in table:
            table[f"{col}_vs_full"] = _ratio(table, full, col,
                                             (table["symmetry"] == "quarter") & continued)
    if "solve_s" in table:
        table["solve_s_vs_direct"] = _ratio(table, direct, "solve_s",
                                            (table["symmetry"] == "quarter") & continued)
    table.to_csv(args.out / "results.csv", index=False)
    cols = [c for c in ("symmetry", "nodes", "connectivity", "rho", "dof", "converged",
                        "iterations", "solve_s", "maxrss_gib", "tracemalloc_peak_gib",
                        "continuation", "solve_s_vs_full", "maxrss_gib_vs_full",
                        "solve_s_vs_direct", "n_power", "status")
            if c in table]
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(table[cols].to_string(index=False, float_format=lambda v: f"{v:.3g}"))
    _figure(table, args.out / "time_memory.png")
    return 0


def _ratio(table, baseline, col: str, rows):
    """table[col] / baseline[col] on the same (nodes, connectivity, rho), where ``rows``."""
    out = []
    for (_, r), use in zip(table.iterrows(), rows, strict=True):
        k = (r["nodes"], r["connectivity"], r["rho"])
        out.append(r[col] / baseline.loc[k, col]
                   if use and r["status"] == "ok" and k in baseline.index else float("nan"))
    return out


def _figure(table, path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, 3.5), layout="constrained")
    ax_t, ax_m = fig.subplots(1, 2)
    ok = table[table["status"] == "ok"]
    for (sym, c, rho, cont), sub in ok.groupby(["symmetry", "connectivity", "rho",
                                                "continuation"]):
        label = f"{sym}, C = {c:g}, ρ = {rho:g}" + ("" if cont or c >= 14 else ", direct")
        ax_t.loglog(sub["dof"], sub["solve_s"], "o-", label=label)
        ax_m.loglog(sub["dof"], sub["maxrss_gib"], "o-", label=label)
    ax_t.axhline(120, color="0.5", ls=":", lw=0.8)
    ax_m.axhline(8, color="0.5", ls=":", lw=0.8)
    ax_t.set(xlabel="free DOF", ylabel="solve time (s)")
    ax_m.set(xlabel="free DOF", ylabel="peak RSS (GiB)")
    ax_t.legend(fontsize=6)
    fig.savefig(path, dpi=130)


if __name__ == "__main__":
    sys.exit(main())
