"""dvcpipe.batch: skipping finished tasks, storing results as they arrive, failures, dask."""

import pytest
from _batch_tasks import fail_on, pid, scaled, square

from dvcpipe.batch import BatchError, Task, run_tasks


def test_in_process_results_and_resume():
    stored = {}
    tasks = [Task(f"t{i}", square, (i,)) for i in range(5)]
    out = run_tasks(tasks, workers=1, on_result=stored.__setitem__, progress=False)
    assert out == {f"t{i}": i * i for i in range(5)} == stored
    rerun = run_tasks(tasks, workers=1, is_done=lambda k: k in stored, progress=False)
    assert rerun == {}


def test_failures_reported_together_others_kept():
    stored = {}
    tasks = [Task(f"t{i}", fail_on, (i, 2)) for i in range(4)]
    with pytest.raises(BatchError) as err:
        run_tasks(tasks, workers=1, on_result=stored.__setitem__, progress=False)
    assert list(err.value.failures) == ["t2"]
    assert stored == {"t0": 0, "t1": 1, "t3": 3}


def test_process_pool_runs_elsewhere():
    import os

    out = run_tasks([Task(f"p{i}", pid, (i,)) for i in range(4)], workers=2, progress=False)
    assert len(out) == 4 and os.getpid() not in out.values()


def test_duplicate_keys_rejected():
    with pytest.raises(ValueError, match="unique"):
        run_tasks([Task("a", square, (1,)), Task("a", square, (2,))], progress=False)


def test_dask_local_cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        stored = {}
        out = run_tasks([Task(f"d{i}", square, (i,)) for i in range(6)],
                        scheduler=cluster.scheduler_address, on_result=stored.__setitem__,
                        progress=False)
    assert out == stored == {f"d{i}": i * i for i in range(6)}


def test_dask_task_keywords_reach_the_task():
    # "workers" and "priority" are also options of dask's submit; the task must get them.
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        out = run_tasks([Task(f"k{i}", scaled, (i,), {"workers": 3, "priority": 1})
                         for i in range(3)],
                        scheduler=cluster.scheduler_address, progress=False)
    assert out == {f"k{i}": 3 * i + 1 for i in range(3)}
