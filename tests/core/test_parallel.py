"""Where the parallel jobs run: the scheduler names checked, ``local:N`` really starts worker processes, a
cluster job's inner joblib calls stay in its worker."""

import os

import joblib
import pytest

from forestgen.core.errors import ForestgenError
from forestgen.core.parallel import check_scheduler, in_one_worker, scheduler_context


@pytest.mark.parametrize("bad", ["local:0", "local:-2", "local:two", "local:"])
def test_bad_local_schedulers_are_refused(bad):
    with pytest.raises(ForestgenError, match="local:N"):
        check_scheduler(bad)


def test_no_scheduler_keeps_the_callers_jobs():
    with scheduler_context(None) as n_jobs:
        assert n_jobs == 0


def test_local_n_runs_the_jobs_in_worker_processes():
    """``--scheduler local:N`` (the CLI's path: processes, not the tests' in-process cluster). With one worker
    joblib runs the calls in the caller itself (one job needs no pool), so two."""
    pytest.importorskip("distributed")
    with scheduler_context("local:2") as n_jobs:
        pids = joblib.Parallel(n_jobs=n_jobs)(joblib.delayed(os.getpid)() for _ in range(8))
    assert n_jobs == -1 and os.getpid() not in pids and 1 <= len(set(pids)) <= 2


def test_a_cluster_job_runs_its_inner_joblib_calls_sequentially():
    def inner_backend() -> str:
        backend, _ = joblib.parallel.get_active_backend()
        return type(backend).__name__

    assert in_one_worker(inner_backend)() == "SequentialBackend"
    assert inner_backend() != "SequentialBackend"
