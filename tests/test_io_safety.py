"""A store's own safety: one writer at a time (lock), checksums per time point, geometry.

The lock is exercised with real second processes (a writer started with subprocess, then
left running, ended normally, or killed with SIGKILL) and with hand-written lock files.
Damage is made by deleting or overwriting the chunk files of a finished store, and by
rewriting an npz with one time point altered; every read must then refuse, naming the time
point, where before it returned NaN or the altered numbers.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest

from dvcpipe.dvc.field import DisplacementField
from dvcpipe.errors import InputError
from dvcpipe.io.lock import StoreLock, lock_path
from dvcpipe.io.results import DisplacementStore, read_displacements, write_displacements

FORMATS = ["zarr", "npz"]
REPO = Path(__file__).resolve().parents[1]


def make_field(seed: int, shape=(3, 4, 5)) -> DisplacementField:
    rng = np.random.default_rng(seed)
    grid = tuple(np.arange(n) * 4.0 for n in shape)
    u = rng.normal(size=(3, *shape)).astype(np.float32)
    valid = rng.random(shape) > 0.2
    u[:, ~valid] = np.nan
    return DisplacementField(grid=grid, u=u, quality=rng.random(shape).astype(np.float32),
                             valid=valid, info={"converged": True, "iterations": 2})


WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from dvcpipe.dvc.field import DisplacementField
    from dvcpipe.io.results import DisplacementStore
    store = DisplacementStore(sys.argv[1], 2, attrs={"run": "child"})
    g = tuple(np.arange(n) * 4.0 for n in (3, 4, 5))
    store.write(0, DisplacementField(grid=g, u=np.zeros((3, 3, 4, 5)),
                                     quality=np.ones((3, 4, 5)), valid=np.ones((3, 4, 5))))
    print("ready", flush=True)
    if sys.argv[2] == "wait":
        sys.stdin.readline()   # hold the lock until the parent says so
    # else: exit at once, without close(): the lock must go at interpreter exit
""")


def start_writer(path: Path, mode: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "NUMBA_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), mode],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env=env)
    line = proc.stdout.readline()
    assert line.strip() == "ready", f"writer failed to start (rc={proc.poll()})"
    return proc


@pytest.mark.parametrize("fmt", FORMATS)
def test_second_writer_is_refused_by_process(tmp_path, fmt):
    path = tmp_path / f"s.{fmt}"
    proc = start_writer(path, "wait")
    try:
        with pytest.raises(InputError, match=rf"in use by process {proc.pid} \(host "
                                             rf"{socket.gethostname()}\)"):
            DisplacementStore(path, 2, attrs={"run": "child"})
        with pytest.raises(InputError, match=f"in use by process {proc.pid}"):
            write_displacements(path, [make_field(0)], overwrite=True)
        # Readers need no lock: the finished time point reads while the writer lives.
        part = read_displacements(path, partial=True)
        assert len(part) == 1 and np.all(part[0].u == 0)
    finally:
        proc.communicate("go\n", timeout=60)
    assert proc.returncode == 0
    assert not lock_path(path).exists()  # released at the writer's normal exit
    with DisplacementStore(path, 2, attrs={"run": "child"}) as store:
        assert store.done == (0,)


def test_lock_released_at_exit_without_close(tmp_path):
    path = tmp_path / "s.zarr"
    proc = start_writer(path, "exit")
    proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert not lock_path(path).exists()


@pytest.mark.parametrize("fmt", FORMATS)
def test_killed_writer_leaves_a_stale_lock_that_is_taken_over(tmp_path, fmt, caplog):
    path = tmp_path / f"s.{fmt}"
    proc = start_writer(path, "wait")
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stdin.close()
    proc.stdout.close()
    owner = json.loads(lock_path(path).read_text())
    assert owner["pid"] == proc.pid  # the killed run's lock is still on disk
    with caplog.at_level(logging.WARNING, logger="dvcpipe.io"):
        store = DisplacementStore(path, 2, attrs={"run": "child"})
    assert store._lock.took_over["pid"] == proc.pid
    lines = [r.getMessage() for r in caplog.records if "stale lock" in r.getMessage()]
    assert len(lines) == 1 and f"process {proc.pid}" in lines[0]
    assert store.done == (0,)  # what the killed run finished is kept
    assert json.loads(lock_path(path).read_text())["pid"] == os.getpid()
    store.close()
    assert not lock_path(path).exists()


def dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_hand_written_stale_lock_file(tmp_path, caplog):
    path = tmp_path / "s.npz"
    pid = dead_pid()
    lock_path(path).write_text(json.dumps({"pid": pid, "host": socket.gethostname()}))
    with caplog.at_level(logging.WARNING, logger="dvcpipe.io"):
        with DisplacementStore(path, 2) as store:
            store.write(0, make_field(0))
    assert any(f"stale lock of process {pid}" in r.getMessage() for r in caplog.records)
    assert not lock_path(path).exists()


def test_lock_of_another_host_is_not_guessed_at(tmp_path):
    path = tmp_path / "s.zarr"
    lock_path(path).write_text(json.dumps({"pid": 12345, "host": "elsewhere.example"}))
    with pytest.raises(InputError, match=r"process 12345 \(host elsewhere\.example\).*"
                                         r"delete .*s\.zarr\.lock"):
        DisplacementStore(path, 2)
    assert lock_path(path).exists()  # left alone


def test_lock_released_on_error_and_close(tmp_path):
    path = tmp_path / "s.zarr"
    with pytest.raises(RuntimeError), DisplacementStore(path, 2) as store:
        store.write(0, make_field(0))
        raise RuntimeError("a failing time point")
    assert not lock_path(path).exists()
    with pytest.raises(ValueError, match="closed"):
        store.write(1, make_field(1))
    # In one process the newer store wins and the older can no longer write: a store kept
    # alive by a stored traceback must not block a rerun in the same session.
    first = DisplacementStore(path, 2)
    second = DisplacementStore(path, 2)
    with pytest.raises(ValueError, match="closed"):
        first.write(1, make_field(1))
    second.write(1, make_field(1))
    first.close()  # closing the older one leaves the newer one's lock alone
    assert lock_path(path).exists()
    assert json.loads(lock_path(path).read_text())["pid"] == os.getpid()
    second.close()
    second.close()  # idempotent
    # An attribute error in the constructor must not leave the lock behind.
    with pytest.raises(InputError, match="different run"):
        DisplacementStore(path, 2, attrs={"other": 1})
    assert not lock_path(path).exists()


def test_lock_object_alone(tmp_path):
    target = tmp_path / "x.npz"
    with StoreLock(target) as lock:
        assert lock.held and lock_path(target).exists()
    assert not lock.held and not lock_path(target).exists()


# ---------------------------------------------------------------------------- checksums

def finished_store(path: Path, n: int = 3) -> list[DisplacementField]:
    fields = [make_field(s) for s in range(n)]
    with DisplacementStore(path, n) as store:
        for k, f in enumerate(fields):
            store.write(k, f)
    return fields


def test_checksums_recorded_match_an_independent_hash(tmp_path):
    import hashlib

    path = tmp_path / "s.zarr"
    fields = finished_store(path)
    import zarr

    sums = zarr.open_group(path, mode="r").attrs["checksums"]
    for k, f in enumerate(fields):
        assert sums[str(k)]["u"] == hashlib.sha256(f.u.astype("<f4").tobytes()).hexdigest()
        assert sums[str(k)]["valid"] == hashlib.sha256(f.valid.tobytes()).hexdigest()


def test_zarr_deleted_chunk_is_damage_not_nan(tmp_path):
    path = tmp_path / "s.zarr"
    fields = finished_store(path)
    chunk = path / "u" / "c" / "1" / "0" / "0" / "0" / "0"
    assert chunk.is_file()
    chunk.unlink()
    with pytest.raises(InputError, match=r"store .*s\.zarr is damaged: time point 1 \(u "
                                         r"differs.*rerun with --overwrite or delete it"):
        read_displacements(path)
    with DisplacementStore(path, 3) as store:
        np.testing.assert_array_equal(store.read(0).u, fields[0].u)  # the others are fine
        with pytest.raises(InputError, match="time point 1"):
            store.finished()


def test_zarr_corrupted_chunk(tmp_path):
    path = tmp_path / "s.zarr"
    finished_store(path)
    # Garbage bytes: the codec fails to decode them.
    (path / "quality" / "c" / "2" / "0" / "0" / "0").write_bytes(b"\x00garbage" * 10)
    with pytest.raises(InputError, match=r"damaged: time point 2 \(cannot read quality"):
        read_displacements(path)


def test_zarr_chunk_swapped_between_time_points(tmp_path):
    # Valid, decodable bytes from another time point: only the checksum can tell.
    path = tmp_path / "s.zarr"
    finished_store(path)
    base = path / "valid" / "c"
    (base / "0" / "0" / "0" / "0").write_bytes((base / "1" / "0" / "0" / "0").read_bytes())
    with pytest.raises(InputError, match=r"time point 0 \(valid differs"):
        read_displacements(path)


def test_npz_altered_time_point(tmp_path):
    path = tmp_path / "s.npz"
    finished_store(path)
    with np.load(path, allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files}
    arrays["u"] = arrays["u"].copy()
    arrays["u"][1, 0, 0, 0] += 1.0
    np.savez_compressed(path, **arrays)
    with pytest.raises(InputError, match=r"damaged: time point 1 \(u differs"):
        read_displacements(path)


def test_npz_missing_and_corrupted_member(tmp_path):
    path = tmp_path / "s.npz"
    finished_store(path)
    with np.load(path, allow_pickle=False) as npz:
        arrays = {name: npz[name] for name in npz.files if name != "quality"}
    np.savez_compressed(path, **arrays)
    with pytest.raises(InputError, match=r"damaged: time point 0 \(array\(s\) quality "
                                         "missing"):
        read_displacements(path)
    with pytest.raises(InputError, match="damaged"):
        DisplacementStore(path, 3)
    assert not lock_path(path).exists()

    path2 = tmp_path / "t.npz"
    finished_store(path2)
    with zipfile.ZipFile(path2) as z:
        info = z.getinfo("u.npy")
    raw = bytearray(path2.read_bytes())
    # Flip bytes inside u.npy's compressed data (past its local header).
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 20
    raw[start:start + 8] = bytes(b ^ 0xFF for b in raw[start:start + 8])
    path2.write_bytes(bytes(raw))
    with pytest.raises(InputError, match=r"store .*t\.npz is damaged: time point 0"):
        read_displacements(path2)


@pytest.mark.parametrize("fmt", FORMATS)
def test_geometry_round_trip_and_older_stores(tmp_path, fmt):
    path = tmp_path / f"s.{fmt}"
    f = make_field(0)
    f.voxel_size = (2.0, 0.5, 0.25)
    f.volume_shape = (40, 64, 80)
    write_displacements(path, [f, make_field(1)])
    back = read_displacements(path)
    assert back[0].voxel_size == (2.0, 0.5, 0.25)
    assert back[0].volume_shape == (40, 64, 80)
    assert getattr(back[1], "voxel_size", None) is None  # written without one

    # A store of format version 1 (no checksums, no geometry) still reads.
    old = tmp_path / f"old.{fmt}"
    write_displacements(old, [f])
    if fmt == "zarr":
        import zarr

        group = zarr.open_group(old, mode="r+")
        meta = dict(group.attrs)
        del meta["checksums"], meta["geometry"]
        meta["dvcpipe"] = {**meta["dvcpipe"], "format": "dvcpipe.displacements/1"}
        group.attrs.put(meta)
    else:
        with np.load(old, allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
        meta = json.loads(str(arrays.pop("attrs_json")))
        del meta["checksums"], meta["geometry"]
        meta["dvcpipe"]["format"] = "dvcpipe.displacements/1"
        np.savez_compressed(old, attrs_json=np.array(json.dumps(meta)), **arrays)
    (got,) = read_displacements(old)
    np.testing.assert_array_equal(got.u, f.u)
    assert getattr(got, "voxel_size", None) is None
