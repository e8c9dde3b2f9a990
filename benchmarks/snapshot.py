"""Output snapshot: digests of what the main commands write, for refactors that must not
change a number.

Runs, on bundled and synthetic data, the demo (correlate -> paths -> decay), the experiment
pipeline on the demo's series, ``dvcpipe correlate --cell-channel`` on a two-cell field,
``dvcpipe decay`` on the bundled table and on that field, ``dvc.correlate`` on two imposed
fields, and a small circle-scene sweep; then writes one line per output array or table
(a SHA-256 of its values, its shape) to ``OUT/snapshot.csv``.

    python benchmarks/snapshot.py --out /tmp/snap_before
    python benchmarks/snapshot.py --out /tmp/snap_after
    python benchmarks/snapshot.py --compare /tmp/snap_before /tmp/snap_after

Timings, paths, dates and versions are left out of the digests; everything else a user
reads (fields, flags, tables, fitted numbers) is in them.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
# Columns and keys that change from run to run by design.
_VOLATILE = ("time", "_s", "seconds", "date", "version", "path", "dir", "file", "host",
             "elapsed", "created", "started")

# A circle-scene sweep of four runs (about 15 s on two cores).
_SCENE = """kind = "simulate"
scene = "circle"
[params]
resolution = 2.0
outer_ratio = 20.0
contraction = 0.1
fit_range = [2.0, 8.0]
finite_fit_range = [2.0, 16.0]
[[sweep]]
connectivity = [3.0, 6.0]
rho = [0.1, 1.0]
seed = [0]
"""


def _digest(values: np.ndarray) -> str:
    a = np.ascontiguousarray(values)
    if a.dtype.kind in "fc":
        a = np.where(np.isnan(a), np.inf, a)
    return hashlib.sha256(a.tobytes() if a.dtype != object else repr(a.tolist()).encode()
                          ).hexdigest()[:16]


def _table_rows(name: str, df: pd.DataFrame) -> list[tuple[str, str, str]]:
    keep = [c for c in df.columns if not any(v in str(c).lower() for v in _VOLATILE)]
    rows = []
    for c in keep:
        col = df[c]
        vals = col.to_numpy(dtype=float) if pd.api.types.is_numeric_dtype(col) else \
            col.astype(str).to_numpy(dtype=object)
        rows.append((f"{name}:{c}", _digest(vals), str(len(col))))
    return rows


def _store_rows(name: str, store: Path) -> list[tuple[str, str, str]]:
    from dvcpipe.io import results

    rows = []
    for t, fld in enumerate(results.read_displacements(store)):
        for k in ("u", "valid", "quality"):
            a = getattr(fld, k)
            rows.append((f"{name}:t{t}:{k}", _digest(a), "x".join(map(str, a.shape))))
        rows.append((f"{name}:t{t}:grid", _digest(np.concatenate(fld.grid)), ""))
    return rows


def _run(*args: str, cwd: Path) -> None:
    subprocess.run([sys.executable, "-m", "dvcpipe.cli", *args], cwd=cwd, check=True,
                   stdout=subprocess.DEVNULL)


def _csvs(name: str, folder: Path) -> list[tuple[str, str, str]]:
    rows = []
    for p in sorted(folder.rglob("*.csv")):
        rows += _table_rows(f"{name}/{p.relative_to(folder)}", pd.read_csv(p))
    return rows


def _correlate_rows() -> list[tuple[str, str, str]]:
    from dvcpipe import dvc, synthetic

    shape, vs = (32, 48, 48), (1.0, 1.0, 1.0)
    fib = synthetic.fibre_network(shape, vs, seed=0)
    ref = synthetic.render(fib, shape, vs, psf_sigma_um=1.0, seed=1)
    rows = []
    fields = {"translation": synthetic.translation((0.3, -1.2, 2.5)),
              "contraction": synthetic.contracting_cell((16.0, 24.0, 24.0), 5.0, 2.0, 0.5)}
    for name, disp in fields.items():
        dfm = synthetic.render(fib, shape, vs, psf_sigma_um=1.0, seed=2, displacement=disp)
        res = dvc.correlate(ref, dfm, voxel_size=vs)
        for k in ("u", "valid", "quality"):
            rows.append((f"correlate:{name}:{k}", _digest(getattr(res, k)), ""))
        rows.append((f"correlate:{name}:iterations", str(res.info["iterations"]), ""))
    return rows


def snapshot(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows: list[tuple[str, str, str]] = []
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        _run("demo", "--out", str(t / "demo"), cwd=t)
        rows += _store_rows("demo/run.zarr", next((t / "demo").rglob("*.zarr")))
        rows += _csvs("demo", t / "demo")
        exp = t / "experiment.toml"
        exp.write_text((ROOT / "pipelines/experiment.toml").read_text()
                       .replace("../out/demo", str(t / "demo")))
        _run("run", str(exp), "--out", str(t / "experiment"), cwd=t)
        rows += _csvs("experiment", t / "experiment")
        _run("decay", str(ROOT / "data/fibroblasts_fibrin_3d.csv"), "--out",
             str(t / "bundled"), cwd=t)
        rows += _csvs("bundled", t / "bundled")
        stacks = sorted(str(p) for p in (t / "demo").rglob("t*.tif"))
        _run("correlate", *stacks, "--channel", "0", "--cell-channel", "1", "--out",
             str(t / "cli.zarr"), cwd=t)
        rows += _store_rows("cli.zarr", t / "cli.zarr")
        _run("decay", str(t / "cli.zarr"), "--out", str(t / "cli_decay"), cwd=t)
        rows += _csvs("cli_decay", t / "cli_decay")
        scene = t / "scene.toml"
        scene.write_text(_SCENE)
        _run("simulate", str(scene), "--out", str(t / "scene"), cwd=t)
        rows += _csvs("scene", t / "scene")
    rows += _correlate_rows()
    pd.DataFrame(rows, columns=["output", "digest", "shape"]).to_csv(out / "snapshot.csv",
                                                                      index=False)
    print(f"{len(rows)} outputs -> {out / 'snapshot.csv'}")


def compare(a: Path, b: Path) -> int:
    x = pd.read_csv(a / "snapshot.csv", dtype=str).set_index("output")["digest"]
    y = pd.read_csv(b / "snapshot.csv", dtype=str).set_index("output")["digest"]
    only_a, only_b = sorted(set(x.index) - set(y.index)), sorted(set(y.index) - set(x.index))
    both = x.index.intersection(y.index)
    differ = [k for k in both if x[k] != y[k]]
    print(json.dumps({"outputs": len(both), "differ": differ, "only_before": only_a,
                      "only_after": only_b}, indent=1))
    return 1 if differ or only_a or only_b else 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path)
    p.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE", "AFTER"))
    a = p.parse_args()
    if a.compare:
        return compare(*a.compare)
    snapshot(a.out or Path("benchmarks/results/snapshot"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
