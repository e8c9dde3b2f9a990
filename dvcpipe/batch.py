"""Run many independent tasks (time points, cells, model runs) locally or on dask.distributed.

Every stage that fans work out goes through `run_tasks`: tasks already finished are skipped
(`is_done`), each result is handed to `on_result` in the calling process the moment it
arrives, so the caller stores it before the next one and an interrupted batch resumes where it
stopped. A failing task does not stop the others; the failures are raised together at the end.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import ctypes
import functools
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from tqdm.auto import tqdm

__all__ = ["BatchError", "Task", "default_workers", "run_tasks", "thread_limit",
           "threads_per_worker"]


@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(*args, **kwargs)``, identified by `key`.

    `fn` must be importable at module level (it is pickled to worker processes).
    """

    key: str
    fn: Callable[..., Any]
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)


class BatchError(RuntimeError):
    """Some tasks failed; `failures` maps each task key to its exception."""

    def __init__(self, failures: dict[str, BaseException]):
        self.failures = failures
        lines = [f"{k}: {type(e).__name__}: {e}" for k, e in failures.items()]
        super().__init__(f"{len(failures)} task(s) failed:\n  " + "\n  ".join(lines))


def default_workers() -> int:
    """Number of local worker processes: the CPUs this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def threads_per_worker(workers: int | None, n_tasks: int) -> int | None:
    """Threads each local worker may run so that they share the usable CPUs.

    None (no limit) when the tasks run in this process one after the other.
    """
    local = min(workers or default_workers(), max(n_tasks, 1))
    return max(1, default_workers() // local) if local > 1 else None


@contextlib.contextmanager
def thread_limit(threads: int | None) -> Iterator[None]:
    """Run the block with at most `threads` compute threads (numba kernels and scipy.fft).

    None leaves the process as it is. The previous limits are restored afterwards.
    """
    if threads is None:
        yield
        return
    # Slow to import, and the fan-out needs them only to limit threads.
    import numba
    import scipy.fft

    threads = max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS))
    before = numba.get_num_threads()
    numba.set_num_threads(threads)
    try:
        with scipy.fft.set_workers(threads):
            yield
    finally:
        numba.set_num_threads(before)


def run_tasks(
    tasks: Iterable[Task],
    *,
    is_done: Callable[[str], bool] | None = None,
    on_result: Callable[[str, Any], None] | None = None,
    scheduler: str | None = None,
    workers: int | None = None,
    progress: bool = True,
    desc: str = "tasks",
) -> dict[str, Any]:
    """Run `tasks`, skipping finished ones, and return ``{key: result}`` of those run.

    Parameters
    ----------
    tasks : iterable of Task
        Keys must be unique.
    is_done : callable, optional
        ``is_done(key)`` true means the task's result is already stored: it is not run.
    on_result : callable, optional
        Called as ``on_result(key, result)`` in this process as each task finishes, before the
        next result is taken, e.g. to write it to disk atomically.
    scheduler : str, optional
        Address of a dask.distributed scheduler (``tcp://host:8786``). Without it tasks run on
        local processes.
    workers : int, optional
        Local worker processes (default: the usable CPUs). 1 runs in this process, which keeps
        numba caches warm and tracebacks plain.
    progress : bool
        Show a progress bar over the batch.
    desc : str
        Label of the progress bar.

    Raises
    ------
    BatchError
        After every other task has finished, if any task raised.
    """
    tasks = list(tasks)
    keys = [t.key for t in tasks]
    if len(set(keys)) != len(keys):
        raise ValueError("task keys must be unique")
    todo = [t for t in tasks if not (is_done and is_done(t.key))]
    results: dict[str, Any] = {}
    failures: dict[str, BaseException] = {}
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=desc,
               disable=not progress, unit="task")

    def finish(key: str, fut_result: Callable[[], Any]) -> None:
        try:
            value = fut_result()
        except Exception as exc:  # collected, re-raised together below
            failures[key] = exc
        else:
            results[key] = value
            if on_result is not None:
                on_result(key, value)
        bar.update(1)

    try:
        if scheduler is not None:
            _run_dask(todo, scheduler, finish)
        elif (workers or default_workers()) == 1 or len(todo) <= 1:
            for t in todo:
                finish(t.key, lambda t=t: t.fn(*t.args, **t.kwargs))
        else:
            _run_local(todo, workers or default_workers(), finish)
    finally:
        bar.close()
    if failures:
        raise BatchError(failures)
    return results


# prctl option: the signal the kernel sends this process when its parent dies (Linux).
_PR_SET_PDEATHSIG = 1
# Seconds between a worker's checks that its parent is alive, where prctl is missing.
_PARENT_POLL_S = 1.0


def _die_with_parent(parent: int) -> None:
    """Pool initializer: end this worker when the process that started it dies.

    A parent killed by SIGKILL runs no cleanup, and its pool's workers would go on
    computing (and holding memory and cores) with no one to take their results. On Linux
    the kernel sends SIGKILL to the worker (``prctl(PR_SET_PDEATHSIG)``); elsewhere a
    daemon thread polls the parent's pid.
    """
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0:
                # The parent may have died before prctl took effect.
                if os.getppid() != parent:
                    os._exit(1)
                return
        except (OSError, AttributeError):  # no usable libc: fall back to polling
            pass

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(_PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="dvcpipe-parent-watch", daemon=True).start()


def _run_local(todo: Sequence[Task], workers: int, finish) -> None:
    # spawn, not fork: the parent may hold numba/BLAS threads that a fork would deadlock on.
    ctx = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx,
                                initializer=_die_with_parent,
                                initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(t.fn, *t.args, **t.kwargs): t.key for t in todo}
        try:
            for fut in cf.as_completed(futures):
                finish(futures[fut], fut.result)
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _run_dask(todo: Sequence[Task], scheduler: str, finish) -> None:
    try:  # dask.distributed is an optional extra
        from distributed import Client, as_completed
    except ImportError as exc:
        raise RuntimeError(
            "--scheduler needs dask.distributed: pip install 'dvcpipe[distributed]'"
        ) from exc
    with Client(scheduler) as client:
        futures = {
            # The task's keywords go inside a partial: given to submit, one named like a
            # submit option (workers, resources, retries, priority) would be taken by dask.
            client.submit(functools.partial(t.fn, **t.kwargs), *t.args,
                          key=f"dvcpipe-{t.key}", pure=False): t.key
            for t in todo
        }
        try:
            for fut in as_completed(list(futures)):
                finish(futures[fut], fut.result)
        except BaseException:
            client.cancel(list(futures))
            raise
