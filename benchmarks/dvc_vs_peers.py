"""dvcpipe's DVC against peers on the same synthetic fibre volumes, in one run.

Peers, on the same node grid and window:

* spam's local DVC, ``spam.DIC.ldic`` (subset-wise Gauss-Newton registration with a linear
  shape function). spam is GPL: it is never imported by dvcpipe; it runs in its own
  environment (``--spam-python``, default the environment variable
  ``DVCPIPE_SPAM_PYTHON``) through a subprocess, and is reported unavailable when neither
  is given or that interpreter or package is missing.
* pyALDVC (PyPI ``al-dvc``, ``al_dvc.run_aldvc``: NCC pyramid start after a phase-correlation
  pre-shift, 12-parameter inverse-compositional Gauss-Newton per subset, then the ADMM
  global step), with its default Keys cubic interpolation and with ``interp_method=
  "bspline"`` (prefiltered cubic B-spline). It runs in its own environment too
  (``--aldvc-python``, default ``$DVCPIPE_ALDVC_PYTHON``; left out with a note without
  either): one worker process for the whole run, which compiles its numba kernels
  (``al_dvc.warmup``) before the first timed job. Its subsets span ``2 winsize/2 + 1``
  voxels around integer nodes, so ``winsize = 2 hws`` covers the same voxels as spam's and
  dvcpipe's ``2 hws + 1`` window; its volume of interest is set so that its nodes are
  ours. It reports (N, 3) displacements in (x, y, z) order on a (z, y, x) C-ordered node
  grid; they are reordered to (z, y, x) here. Nodes it cannot reach (its subsets keep 5
  voxels from every face: 3 for the gradient stencil, 2 for the interpolation) count as
  flagged; so do nodes whose last local pass did not converge and the median test's
  outliers (it replaces both by the global field). The rows ending ", local pass" are its
  first 12-parameter pass alone, before the global step (their time: its reference set-up,
  initial guess and that pass).
* scikit-image ``phase_cross_correlation`` per subset (upsample factor 100; no warping), on
  a random sample of at most ``--pcc-nodes`` nodes (its time per node is what it costs).
* scikit-image ``optical_flow_ilk`` (iterative Lucas-Kanade, dense; sampled at the nodes;
  its time covers every voxel, so its time per node is the dense cost shared out).

Volumes: 64x128x128 voxels (``--shape``) of (1.0, 0.5, 0.5) µm, PSF sd (1.5, 0.5, 0.5) µm, 200
photons, read noise 2 (as in ``dvc_accuracy.py``). Fields (``--cases``, voxels (z, y, x)):
``shift`` the translations (f, 1 + f, 2 + f) for each ``--shifts`` f (the default);
``translation-small`` (0.3, -0.45, 1.2); ``translation-large`` (3.2, -11.6, 14.3); ``radial``
a contraction towards the node nearest the volume's centre, u = -u0 (a/r)^0.5 outside
r = a = 8 µm, linear to zero inside, u0 = 1 µm (2 voxels along y and x at r = a), fibres
everywhere; ``affine`` a homogeneous displacement gradient (rows uz, uy, ux; columns z, y, x)
of [[3, 0, 0], [0, -2, 1], [0, 1, 5]] % about the volume's centre. The truth is the field at
the nodes. There is no real image pair in this benchmark.

Window half-size (10, 15, 15) voxels by default (a 21 x 31 x 31-voxel window, 21 x 15.5 x
15.5 µm), node spacing 8 voxels. Reports per case and method the bias, the RMS error and
the random error per axis (voxels), the largest error length over the nodes, the fraction
of nodes flagged (invalid, not converged, outliers), the random error against the
Cramér–Rao bound (``random_over_crb``: per axis, the standard deviation of the error over
the nodes against the RMS over them of each window's bound, `dvcpipe.dvc.cramer_rao_bound`
with the exact derivative of the noise-free reference and every voxel's noise variance;
mean over the axes), time per node (numba compilation and pyALDVC's warm-up excluded;
dvcpipe's ``workers`` and pyALDVC's ``n_threads`` both ``--threads``), and ratios: to
dvcpipe (accurate preset) in total time and 3-D RMS error, to spam in total time, and per
axis RMS error and time per node to the pyALDVC setting with the smaller 3-D RMS error in
that case. dvcpipe also runs with ``refine="gauss-newton"`` and ``"hybrid"``. dvcpipe's
cost is mostly per volume (warping), spam's per node, so time ratios depend on the node
spacing: pass ``--spacing`` to see it. Writes ``--csv`` (default ``results.csv``) to ``--out``
(default benchmarks/results/dvc_vs_peers/).

    python benchmarks/dvc_vs_peers.py                      # ~3-5 minutes on 2 cores
    python benchmarks/dvc_vs_peers.py --spacing 16 24 24   # sparser grid
    python benchmarks/dvc_vs_peers.py --hws 16 16 16 --repeats 3   # spam's 33^3 grid
    python benchmarks/dvc_vs_peers.py --shape 80 128 128 --hws 16 16 16 --spacing 16 16 16 \\
        --cases translation-small translation-large radial affine \\
        --aldvc-python /tmp/aldvc-venv/bin/python --csv aldvc.csv   # the pyALDVC table
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd

from dvcpipe import synthetic as sy
from dvcpipe.atomic import atomic_path
from dvcpipe.dvc import Settings, correlate, cramer_rao_bound
from dvcpipe.dvc.grid import make_grid

VOXEL = (1.0, 0.5, 0.5)
PSF = (1.5, 0.5, 0.5)
PHOTONS = 200.0
READ_NOISE = 2.0
# (preset, refine): the default FFT refinement and the Gauss-Newton ones (dvcpipe.dvc.refine).
DVCPIPE_RUNS = [("balanced", "fft"), ("accurate", "fft"), ("balanced", "gauss-newton"),
                ("accurate", "hybrid"), ("accurate", "gauss-newton")]
# The fields of --cases besides "shift" (voxels, z, y, x).
TRANSLATIONS = {"translation-small": (0.3, -0.45, 1.2), "translation-large": (3.2, -11.6, 14.3)}
RADIAL = {"radius_um": 8.0, "u0_um": 1.0, "n": 0.5}
AFFINE_GRADIENT = np.array([[0.03, 0.0, 0.0], [0.0, -0.02, 0.01], [0.0, 0.01, 0.05]])
CASES = ("shift", *TRANSLATIONS, "radial", "affine")
# pyALDVC settings: its default (Keys cubic convolution) and its B-spline interpolation.
ALDVC_RUNS = [("pyALDVC default (cubic)", "cubic"), ("pyALDVC bspline", "bspline")]
# Suffix of the rows with pyALDVC's local pass alone (before the ADMM global step).
LOCAL = ", local pass"
# al_dvc 1.2.1 keeps every subset voxel this far from the faces (mesh.grid_mesh:
# GRADIENT_BORDER 3 + INTERP_MARGIN 2).
ALDVC_BORDER = 5

SPAM_RUNNER = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    import spam.DIC
    data = np.load(sys.argv[1])
    t0 = time.perf_counter()
    phi, status, error, iterations, _ = spam.DIC.ldic(
        data["im1"], data["im2"], data["nodes"], data["hws"], processes=int(sys.argv[3]))
    elapsed = time.perf_counter() - t0
    np.savez(sys.argv[2], u=phi[:, :3, 3], status=status, iterations=iterations,
             seconds=elapsed)
    print(json.dumps({"seconds": elapsed, "version": getattr(spam, "__version__", "?")}))
""")

# One job per stdin line (JSON), one JSON reply per job on the original stdout; everything
# else the package prints is sent to stderr so that it cannot corrupt the replies.
ALDVC_RUNNER = textwrap.dedent("""
    import json, os, sys, time
    reply = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    import numpy as np
    import al_dvc
    from al_dvc import VOIRange, dvcpara_default, run_aldvc, warmup
    warmup_s = warmup()
    reply.write(json.dumps({"version": al_dvc.__version__, "warmup_s": warmup_s}) + "\\n")
    reply.flush()
    for line in sys.stdin:
        job = json.loads(line)
        data = np.load(job["input"])
        para = dvcpara_default(
            winsize=job["winsize"], winstepsize=job["step"], voi=VOIRange(**job["voi"]),
            interp_method=job["interp"], n_threads=job["threads"], backend="numba",
            verbose=False)
        t0 = time.perf_counter()
        res = run_aldvc(para, [data["ref"], data["dfm"]], compute_strain=False)
        seconds = time.perf_counter() - t0
        frame, mesh = res.result_disp[0], res.dvc_mesh
        np.savez(job["output"], u_xyz=frame.U, status=frame.status, outlier=frame.outlier,
                 u_local_xyz=frame.U_local, status_local=frame.admm.local_info[0].status,
                 node_valid=mesh.node_valid, x0=mesh.x0, y0=mesh.y0, z0=mesh.z0)
        local_s = sum(res.timings.get(k, 0.0)
                      for k in ("reference_precompute", "init_guess", "local_icgn"))
        reply.write(json.dumps({"seconds": seconds, "local_seconds": local_s}) + "\\n")
        reply.flush()
""")


def peer_missing(python: Path | None, module: str, flag: str, variable: str) -> str | None:
    """Why the peer `module` cannot run from `python` (None when it can)."""
    if python is None:
        return f"no {flag} or {variable} given"
    python = Path(python)
    if not python.exists():
        return f"{python} not found"
    probe = subprocess.run([str(python), "-c", f"import {module}"], capture_output=True,
                           text=True, timeout=300)
    return None if probe.returncode == 0 else probe.stderr.strip().splitlines()[-1]


def run_spam(python, ref, dfm, nodes, hws, processes, workdir):
    inp, out = workdir / "spam_in.npz", workdir / "spam_out.npz"
    np.savez(inp, im1=ref, im2=dfm, nodes=nodes, hws=np.asarray(hws))
    script = workdir / "spam_runner.py"
    script.write_text(SPAM_RUNNER)
    proc = subprocess.run([str(python), str(script), str(inp), str(out), str(processes)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"spam failed: {proc.stderr[-2000:]}")
    res = np.load(out)
    # Converged (2) or stopped at the iteration cap (1) count as answers; others do not.
    ok = np.isin(res["status"], (1, 2))
    return res["u"], ok, float(res["seconds"])


class AldvcWorker:
    """A pyALDVC process that stays up for the whole run (its kernels compile once).

    Parameters
    ----------
    python : Path
        Interpreter of an environment with ``al-dvc`` installed.
    workdir : Path
        Folder for the volumes handed over and the results returned.
    threads : int
        Numba threads of the worker (``n_threads`` of every job).
    """

    def __init__(self, python: Path, workdir: Path, threads: int):
        self.workdir, self.threads = workdir, threads
        script = workdir / "aldvc_runner.py"
        script.write_text(ALDVC_RUNNER)
        env = dict(os.environ, NUMBA_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads),
                   OPENBLAS_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        self.log = open(workdir / "aldvc_stderr.log", "w")  # closed in close()
        self.proc = subprocess.Popen([str(python), str(script)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.log, text=True,
                                     env=env)
        self.info = self._reply()

    def _reply(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            self.log.flush()
            tail = (self.workdir / "aldvc_stderr.log").read_text()[-2000:]
            raise RuntimeError(f"pyALDVC worker stopped: {tail}")
        return json.loads(line)

    def run(self, ref, dfm, grid_centres, hws, spacing, interp):
        """pyALDVC on our nodes, after the ADMM global step and after its local pass alone.

        `grid_centres` are our node positions per axis (z, y, x), integers (odd windows).
        pyALDVC runs on the block of them whose subsets keep `ALDVC_BORDER` voxels from
        every face; the others are returned as NaN and not reached.

        Returns
        -------
        final, local : (u, ok, seconds)
            u (n, 3) voxels (z, y, x) on our n nodes, ok (n,) the nodes that answered, and
            the time: the whole run for `final`; its reference set-up, initial guess and
            12-parameter local pass for `local`.
        reached : ndarray of bool, shape (n,)
        """
        shape = ref.shape
        keep = [(c - h >= ALDVC_BORDER) & (c + h <= n - 1 - ALDVC_BORDER)
                for c, h, n in zip(grid_centres, hws, shape, strict=True)]
        if not all(k.any() for k in keep):
            raise RuntimeError("pyALDVC cannot reach any node on some axis")
        inner = [c[k] for c, k in zip(grid_centres, keep, strict=True)]
        # Its grid starts at lo + winsize/2 and is centred in the span left, so a VOI reaching
        # as far beyond the first subset as beyond the last, by under half a spacing, puts its
        # nodes exactly on ours. It reaches as far as it can: pyALDVC wants a VOI 11 voxels
        # longer than a subset.
        voi = {}
        for ax, c, h, s, n in zip("zyx", inner, hws, spacing, shape, strict=True):
            e = min((s - 1) // 2, c[0] - h - ALDVC_BORDER, n - 1 - ALDVC_BORDER - c[-1] - h)
            voi[ax] = (int(c[0] - h - e), int(c[-1] + h + e))
        inp, out = self.workdir / "aldvc_in.npz", self.workdir / "aldvc_out.npz"
        np.savez(inp, ref=ref, dfm=dfm)
        job = {"input": str(inp), "output": str(out), "interp": interp,
               "threads": self.threads, "voi": voi,
               "winsize": [2 * int(h) for h in hws[::-1]],  # pyALDVC's triples are (x, y, z)
               "step": [int(s) for s in spacing[::-1]]}
        self.proc.stdin.write(json.dumps(job) + "\n")
        self.proc.stdin.flush()
        times = self._reply()
        res = np.load(out)
        for c, got in zip(inner, (res["z0"], res["y0"], res["x0"]), strict=True):
            if not np.array_equal(c, got):
                raise RuntimeError(f"pyALDVC placed its nodes at {got}, not at {c}")
        sub, full = tuple(len(c) for c in inner), tuple(len(c) for c in grid_centres)
        block = np.ix_(*keep)

        def on_our_grid(u_xyz, ok_nodes, seconds):
            u = np.full((*full, 3), np.nan)
            u[block] = u_xyz[:, ::-1].reshape(*sub, 3)  # (x, y, z) -> (z, y, x)
            ok = np.zeros(full, bool)
            ok[block] = ok_nodes.reshape(sub)
            return u.reshape(-1, 3), ok.ravel(), float(seconds)

        final = on_our_grid(res["u_xyz"], res["node_valid"] & (res["status"] == 0)
                            & ~res["outlier"], times["seconds"])
        local = on_our_grid(res["u_local_xyz"], res["node_valid"] & (res["status_local"] == 0),
                            times["local_seconds"])
        reached = np.zeros(full, bool)
        reached[block] = True
        return final, local, reached.ravel()

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=60)
        self.log.close()


def run_pcc(ref, dfm, nodes, window):
    from skimage.registration import phase_cross_correlation

    h = (np.asarray(window) - 1) // 2
    u = np.full((len(nodes), 3), np.nan)
    t0 = time.perf_counter()
    for k, c in enumerate(nodes):
        sl = tuple(slice(c[a] - h[a], c[a] + h[a] + 1) for a in range(3))
        shift, _, _ = phase_cross_correlation(ref[sl], dfm[sl], upsample_factor=100,
                                              normalization=None)
        u[k] = -shift  # skimage returns the shift that registers moving onto reference
    return u, np.ones(len(nodes), bool), time.perf_counter() - t0


def run_ilk(ref, dfm, nodes, radius):
    from skimage.registration import optical_flow_ilk

    t0 = time.perf_counter()
    flow = optical_flow_ilk(ref, dfm, radius=radius, num_warp=10, prefilter=False)
    elapsed = time.perf_counter() - t0
    u = flow[:, nodes[:, 0], nodes[:, 1], nodes[:, 2]].T
    return u, np.ones(len(nodes), bool), elapsed


def case_fields(names, shifts, shape, nodes):
    """(case, description, displacement callable in µm) for every case asked for."""
    vs = np.array(VOXEL)
    centre = (np.array(shape) - 1) / 2 * vs
    # A node at the centre of the contraction: every tool then sees the same symmetric core.
    core = nodes[np.argmin(np.sum((nodes * vs - centre) ** 2, axis=1))] * vs
    out = []
    for name in names:
        if name == "shift":
            for f in shifts:
                shift = np.array([0.0, 1.0, 2.0]) + f
                out.append((f"shift {f:g}", _describe_translation(shift),
                            sy.translation(shift * vs)))
        elif name in TRANSLATIONS:
            shift = np.array(TRANSLATIONS[name])
            out.append((name, _describe_translation(shift), sy.translation(shift * vs)))
        elif name == "radial":
            out.append((name, "contraction to {} µm, u0 {u0_um} µm (a/r)^{n}, a = {radius_um} "
                        "µm".format(json.dumps(core.tolist()), **RADIAL),
                        sy.contracting_cell(core, **RADIAL)))
        else:
            out.append((name, f"displacement gradient {json.dumps(AFFINE_GRADIENT.tolist())} "
                        "about the centre", sy.uniform_strain(AFFINE_GRADIENT, centre)))
    return out


def _describe_translation(shift_vox):
    return "translation " + json.dumps([round(v, 3) for v in shift_vox.tolist()]) + " vox"


def stats(name, u_vox, ok, seconds, true_vox, n_nodes, bound):
    """Error and time figures of one method; `true_vox` (n, 3) or (3,), voxels (z, y, x)."""
    err = (u_vox - true_vox)[ok]
    any_ok = bool(ok.any())
    row = {"method": name, "valid_fraction": float(ok.mean()),
           "flagged_fraction": 1.0 - float(ok.mean()), "n_nodes": n_nodes,
           "time_s": seconds, "ms_per_node": 1e3 * seconds / n_nodes,
           "rms_3d": float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))) if any_ok else np.nan,
           "max_err": float(np.sqrt(np.sum(err ** 2, axis=1)).max()) if any_ok else np.nan}
    for a, ax in enumerate("zyx"):
        row[f"bias_{ax}"] = float(err[:, a].mean()) if any_ok else np.nan
        row[f"rms_{ax}"] = float(np.sqrt(np.mean(err[:, a] ** 2))) if any_ok else np.nan
        row[f"random_{ax}"] = float(err[:, a].std()) if any_ok else np.nan
        row[f"crb_{ax}"] = float(np.sqrt(np.mean(bound[ok, a] ** 2))) if any_ok else np.nan
    row["random_over_crb"] = float(np.mean([row[f"random_{ax}"] / row[f"crb_{ax}"]
                                            for ax in "zyx"]))
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/dvc_vs_peers"))
    p.add_argument("--csv", default="results.csv", help="file name of the table in --out")
    p.add_argument("--shape", type=int, nargs=3, default=(64, 128, 128))
    p.add_argument("--hws", type=int, nargs=3, default=(10, 15, 15),
                   help="window half-size (z, y, x), voxels: window = 2 hws + 1")
    p.add_argument("--spacing", type=int, nargs=3, default=(8, 8, 8))
    p.add_argument("--pcc-nodes", type=int, default=60)
    p.add_argument("--cases", nargs="+", choices=CASES, default=["shift"],
                   help="displacement fields (see the module's docstring)")
    p.add_argument("--shifts", type=float, nargs="+", default=(0.3,),
                   help="case 'shift': fractional part of the translation, voxels (same on "
                   "every axis)")
    p.add_argument("--spam-python", type=Path,
                   default=os.environ.get("DVCPIPE_SPAM_PYTHON"),
                   help="python of a virtual environment with spam installed (default: "
                   "$DVCPIPE_SPAM_PYTHON; without either, spam is left out)")
    p.add_argument("--aldvc-python", type=Path,
                   default=os.environ.get("DVCPIPE_ALDVC_PYTHON"),
                   help="python of a virtual environment with al-dvc (pyALDVC) installed "
                   "(default: $DVCPIPE_ALDVC_PYTHON; without either, pyALDVC is left out)")
    p.add_argument("--processes", type=int, default=2, help="spam worker processes")
    p.add_argument("--threads", type=int, default=2,
                   help="threads of dvcpipe (workers) and of pyALDVC (n_threads)")
    p.add_argument("--repeats", type=int, default=1,
                   help="alternating runs of dvcpipe and the peers; times are their medians")
    args = p.parse_args(argv)
    shape, vs = tuple(args.shape), np.array(VOXEL)
    window = tuple(2 * h + 1 for h in args.hws)
    grid = make_grid(shape, window, args.spacing)
    centres = [c.astype(np.int64) for c in grid.centres]
    nodes = np.stack([g.ravel() for g in np.meshgrid(*centres, indexing="ij")], axis=1)
    spam_missing = peer_missing(args.spam_python, "spam.DIC", "--spam-python",
                                "DVCPIPE_SPAM_PYTHON")
    aldvc_missing = peer_missing(args.aldvc_python, "al_dvc", "--aldvc-python",
                                 "DVCPIPE_ALDVC_PYTHON")
    print(f"{len(nodes)} nodes, window {window}, spacing {tuple(args.spacing)}, "
          f"{args.threads} threads; " + "; ".join(
              f"{peer}: {'available' if why is None else 'UNAVAILABLE (' + why + ')'}"
              for peer, why in (("spam", spam_missing), ("pyALDVC", aldvc_missing))))

    fib = sy.fibre_network(shape, VOXEL, density=0.05, seed=0)
    ref = sy.render(fib, shape, VOXEL, psf_sigma_um=PSF, photons=PHOTONS,
                    read_noise=READ_NOISE, seed=1)
    clean = PHOTONS * sy.render(fib, shape, VOXEL, psf_sigma_um=PSF,
                                photons=None).astype(np.float64)
    grads = [PHOTONS * g for g in sy.image_gradients(fib, shape, VOXEL, psf_sigma_um=PSF)]
    bound = cramer_rao_bound(clean, np.sqrt(clean + READ_NOISE ** 2), nodes - np.asarray(args.hws),
                             window, gradients=grads)
    # compile outside the timings
    correlate(ref, ref, voxel_size=VOXEL, settings=Settings.from_preset("fast"))
    nodes_um = nodes * vs
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        aldvc = None
        if aldvc_missing is None:
            aldvc = AldvcWorker(args.aldvc_python, Path(tmp), args.threads)
            print(f"pyALDVC {aldvc.info['version']}: warm-up {aldvc.info['warmup_s']:.1f} s "
                  "(not timed)", flush=True)
        for case, description, field in case_fields(args.cases, args.shifts, shape, nodes):
            true_vox = np.stack(np.broadcast_arrays(*field(*nodes_um.T)), axis=1) / vs
            dfm = sy.render(fib, shape, VOXEL, psf_sigma_um=PSF, photons=PHOTONS,
                            read_noise=READ_NOISE, seed=2, displacement=field)
            results, seconds, reached = {}, {}, {}
            # dvcpipe and the peers alternate; each time is the median over the repeats
            # (the answers do not change between repeats).
            for _ in range(args.repeats):
                for preset, refine in DVCPIPE_RUNS:
                    settings = Settings.from_preset(preset, window=window,
                                                    spacing=args.spacing, refine=refine)
                    res = correlate(ref, dfm, voxel_size=VOXEL, settings=settings,
                                    workers=args.threads)
                    u = (res.u / vs[:, None, None, None]).reshape(3, -1).T
                    name = f"dvcpipe {preset}" + ("" if refine == "fft" else f" + {refine}")
                    results[name] = (u, res.valid.ravel())
                    seconds.setdefault(name, []).append(res.info["timings"]["total_s"])
                if spam_missing is None:
                    *spam, sec = run_spam(args.spam_python, ref, dfm, nodes, args.hws,
                                          args.processes, Path(tmp))
                    results["spam ldic"] = tuple(spam)
                    seconds.setdefault("spam ldic", []).append(sec)
                for name, interp in ALDVC_RUNS if aldvc is not None else ():
                    final, local, reach = aldvc.run(ref, dfm, centres, args.hws,
                                                    args.spacing, interp)
                    for key, (u, ok, sec) in ((name, final), (name + LOCAL, local)):
                        results[key], reached[key] = (u, ok), reach
                        seconds.setdefault(key, []).append(sec)
            results = {name: (*r, float(np.median(seconds[name])))
                       for name, r in results.items()}
            pick = np.sort(np.random.default_rng(0).permutation(len(nodes))[:args.pcc_nodes])
            u_p, ok_p, sec_p = run_pcc(ref, dfm, nodes[pick], window)
            # Errors over the sampled nodes; time scaled to all (its cost is per node).
            results["skimage phase_cross_correlation"] = (u_p, ok_p,
                                                          sec_p * len(nodes) / len(pick))
            results["skimage optical_flow_ilk"] = run_ilk(ref, dfm, nodes, max(args.hws))
            case_rows = []
            for name, (u, ok, sec) in results.items():
                sampled = name.endswith("phase_cross_correlation")
                n_run = int(reached[name].sum()) if name in reached else len(nodes)
                row = stats(name, u, ok, sec, true_vox[pick] if sampled else true_vox,
                            n_run, bound[pick] if sampled else bound)
                row.update(case=case, field=description, repeats=args.repeats,
                           threads=args.threads)
                case_rows.append(row)
            by_name = {r["method"]: r for r in case_rows}
            base = by_name["dvcpipe accurate"]
            spam_s = by_name["spam ldic"]["time_s"] if "spam ldic" in by_name else np.nan
            aldvc_rows = [by_name[n] for n, _ in ALDVC_RUNS if n in by_name]
            best = min(aldvc_rows, key=lambda r: r["rms_3d"]) if aldvc_rows else None
            for row in case_rows:
                row["time_ratio_to_dvcpipe"] = row["time_s"] / base["time_s"]
                row["rms_ratio_to_dvcpipe"] = row["rms_3d"] / base["rms_3d"]
                row["time_ratio_to_spam"] = row["time_s"] / spam_s
                row["aldvc_best"] = best["method"] if best else ""
                for ax in "zyx":
                    row[f"rms_{ax}_ratio_to_aldvc"] = (row[f"rms_{ax}"] / best[f"rms_{ax}"]
                                                       if best else np.nan)
                row["ms_per_node_ratio_to_aldvc"] = (row["ms_per_node"] / best["ms_per_node"]
                                                     if best else np.nan)
                rows.append(row)
                print(f"{case:18s} {row['method']:34s} "
                      f"rms z,y,x=({row['rms_z']:.4f},{row['rms_y']:.4f},{row['rms_x']:.4f}) "
                      f"bias=({row['bias_z']:+.4f},{row['bias_y']:+.4f},{row['bias_x']:+.4f}) "
                      f"max={row['max_err']:.3f} flagged={row['flagged_fraction']:.2f} "
                      f"random/CRB={row['random_over_crb']:.2f} "
                      f"{row['ms_per_node']:.2f} ms/node", flush=True)
        if aldvc is not None:
            aldvc.close()
    columns = ["case", "method", "field", "n_nodes", "valid_fraction", "flagged_fraction",
               *(f"{k}_{ax}" for k in ("bias", "rms", "random", "crb") for ax in "zyx"),
               "rms_3d", "max_err", "random_over_crb", "time_s", "ms_per_node", "repeats",
               "threads", "time_ratio_to_dvcpipe", "rms_ratio_to_dvcpipe",
               "time_ratio_to_spam", "aldvc_best",
               *(f"rms_{ax}_ratio_to_aldvc" for ax in "zyx"), "ms_per_node_ratio_to_aldvc"]
    table = pd.DataFrame(rows)[columns]
    args.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out / args.csv) as tmp_csv:
        table.to_csv(tmp_csv, index=False, float_format="%.6g")
    pd.set_option("display.width", 250)
    pd.set_option("display.max_columns", 40)
    show = ["rms_z", "rms_y", "rms_x", "bias_z", "bias_y", "bias_x", "max_err",
            "flagged_fraction", "ms_per_node", "rms_ratio_to_dvcpipe"]
    if spam_missing is None:
        show.append("time_ratio_to_spam")
    if aldvc_missing is None:
        show += [*(f"rms_{ax}_ratio_to_aldvc" for ax in "zyx"), "ms_per_node_ratio_to_aldvc"]
    print("\nPer case (voxels; ratios: method / dvcpipe accurate, / spam, / pyALDVC's setting "
          "with the smaller RMS; same run, same machine):")
    print(table.set_index(["case", "method"])[show].round(4).to_string())
    for peer, why in (("spam", spam_missing), ("pyALDVC", aldvc_missing)):
        if why is not None:
            print(f"\n{peer} unavailable, its rows left out: {why}")
    print(f"wrote {args.out / args.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
