"""Where joblib's parallel jobs run: local processes/threads, or a dask.distributed cluster.

The protocol (one job per test subject) and the grid search (one job per grid cell and subject-grouped
fold) call joblib; :func:`scheduler_context` routes every ``joblib.Parallel`` inside it:

* ``None``: joblib's own backends (loky processes, threads where a job asks for them);
* ``"local:N"``: a ``dask.distributed.LocalCluster`` of ``N`` single-threaded worker processes, started
  for the run and closed after it (``local:1``: joblib runs a one-worker pool's jobs in the caller);
* an address (``tcp://host:8786``): the running scheduler there;
* a ``dask.distributed.Client`` (tests: a ``LocalCluster(processes=False)``).

Each job runs its own inner joblib calls sequentially (:func:`in_one_worker`). dask is an optional
dependency (``pip install "forestgen[dask]"``); without it a scheduler is refused with one line. The results do not depend on where the jobs ran: every job is seeded on its own.
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

from .errors import ForestgenError

LOCAL_PREFIX = "local:"


def check_scheduler(value: str) -> str:
    """``value`` if it is ``local:N`` (N >= 1) or a scheduler address, else ForestgenError (argparse type)."""
    if value.startswith(LOCAL_PREFIX):
        n = value[len(LOCAL_PREFIX):]
        if not n.isdigit() or int(n) < 1:
            raise ForestgenError(f"--scheduler local:N needs N >= 1 worker processes, got {value!r}")
    elif "://" not in value and ":" not in value:
        raise ForestgenError(f"--scheduler takes local:N or a dask scheduler address such as tcp://host:8786, got {value!r}")
    return value


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ForestgenError('a dask scheduler needs dask.distributed: pip install "forestgen[dask]"') from None
    return distributed


@contextlib.contextmanager
def scheduler_context(scheduler: Any = None) -> Iterator[int]:
    """Run the ``joblib.Parallel`` calls inside on ``scheduler`` (the module doc); yields the number of
    parallel jobs to ask for (-1, every worker, on a cluster; 0 without one: keep the caller's own)."""
    if scheduler is None:
        yield 0
        return
    import joblib

    distributed = _distributed()
    with contextlib.ExitStack() as stack:
        if isinstance(scheduler, distributed.Client):
            client = scheduler
        elif isinstance(scheduler, str) and scheduler.startswith(LOCAL_PREFIX):
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=int(check_scheduler(scheduler)[len(LOCAL_PREFIX):]), threads_per_worker=1,
                processes=True, dashboard_address=None))
            client = stack.enter_context(distributed.Client(cluster))
        else:
            try:
                client = stack.enter_context(distributed.Client(check_scheduler(str(scheduler)), timeout=30))
            except OSError as exc:
                raise ForestgenError(f"cannot reach the dask scheduler at {scheduler}: {exc}") from None
        stack.enter_context(joblib.parallel_config(backend="dask", wait_for_workers_timeout=60))
        stack.enter_context(_as_default(client))
        yield -1


def in_one_worker(function: Any) -> Any:
    """``function`` as one job: the joblib calls inside it (scikit-learn's tree fits) run in its own
    worker, one after the other, instead of going back to the scheduler as jobs of their own (joblib's
    dask backend would otherwise nest: every tree a task)."""
    import functools

    @functools.wraps(function)
    def job(*args: Any, **kwargs: Any) -> Any:
        import joblib

        with joblib.parallel_config(backend="sequential"):
            return function(*args, **kwargs)

    return job


@contextlib.contextmanager
def _as_default(client: Any) -> Iterator[None]:
    """``client`` as the default dask client inside (joblib's dask backend submits to it)."""
    with client.as_current():
        yield


__all__ = ["scheduler_context", "in_one_worker", "check_scheduler", "LOCAL_PREFIX"]
