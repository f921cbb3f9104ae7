"""Where a study's independent tasks run: in this process, in local worker processes, or on a
Dask cluster.

A task is one picklable argument of a module-level function. It carries its own seeds (derive
them with :func:`task_seed` from the study's root seed and the task's key, never from a shared
generator or the position in a queue), so its result does not depend on the executor, the
number of workers or the order of execution; :func:`run_tasks` returns the results in the order
of the tasks. Dask is imported only when a client is given.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from . import StudyUsageError

__all__ = [
    "check_scheduler_address",
    "connect_scheduler",
    "executor_name",
    "run_tasks",
    "task_seed",
]


def task_seed(root: int, *key: int) -> np.random.SeedSequence:
    """The seed of the task ``key`` (a tuple of non-negative integers) of a study with root seed
    ``root``: ``SeedSequence(root, spawn_key=key)``, independent of every other key."""
    return np.random.SeedSequence(int(root), spawn_key=tuple(int(k) for k in key))


def executor_name(workers: int, client=None) -> str:
    """``"dask"``, ``"processes"`` or ``"in-process"``: where :func:`run_tasks` runs."""
    if client is not None:
        return "dask"
    return "processes" if workers > 1 else "in-process"


def _worker_init(threads: int) -> None:
    # Before the first call into the core: the Rust thread pool reads this once. Results do not
    # depend on the thread count (fixed reduction order in the core).
    os.environ.setdefault("RAYON_NUM_THREADS", str(threads))


def run_tasks(
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    *,
    workers: int = 1,
    client=None,
    on_done: Callable[[], None] | None = None,
    order: Sequence[int] | None = None,
    submit: Callable[[Any, Any], Any] | None = None,
    threads_per_worker: int | None = None,
) -> list:
    """``[fn(t) for t in tasks]``, computed in this process, in local processes or on Dask.

    Parameters
    ----------
    fn : module-level function (it must pickle by reference for processes and Dask)
    tasks : list of picklable arguments
    workers : int
        Local processes (``spawn``); 1 runs in this process. Ignored with ``client``.
    client : dask.distributed.Client, optional
        Run on this cluster instead.
    on_done : callable, optional
        Called once per finished task (progress bars).
    order : list of int, optional
        Submission order (e.g. largest first for load balancing); the results are in the
        order of ``tasks`` whatever it is.
    submit : callable ``(client, task) -> Future``, optional
        Builds a task's Dask graph (several tasks per study task); default ``client.submit(fn,
        task)``. The future's result must equal ``fn(task)``.
    threads_per_worker : int, optional
        Rust threads of each local worker process (default: the cores divided among them).

    Returns
    -------
    list, one result per task, in the order of ``tasks``. On an exception or an interrupt the
    pending tasks are cancelled and the exception propagates.
    """
    n_tasks = len(tasks)
    order = list(range(n_tasks)) if order is None else list(order)
    if sorted(order) != list(range(n_tasks)):
        raise ValueError("order must be a permutation of the task indices")
    results: list = [None] * n_tasks

    def done(i: int, value) -> None:
        results[i] = value
        if on_done:
            on_done()

    if client is not None:
        from distributed import as_completed

        sub = submit or (lambda cl, t: cl.submit(fn, t, pure=False))
        futs = {sub(client, tasks[i]): i for i in order}
        try:
            for f in as_completed(list(futs)):
                done(futs[f], f.result())
        except BaseException:
            client.cancel(list(futs))
            raise
    elif workers <= 1 or n_tasks <= 1:
        for i in order:
            done(i, fn(tasks[i]))
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        n = min(workers, n_tasks)
        threads = threads_per_worker or max(1, (os.cpu_count() or 1) // n)
        pool = cf.ProcessPoolExecutor(
            n, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(threads,)
        )
        try:
            futs = {pool.submit(fn, tasks[i]): i for i in order}
            for f in cf.as_completed(futs):
                done(futs[f], f.result())
        except BaseException:
            # Interrupted (or SIGTERM, which the CLI turns into an exception): stop the workers
            # too, so that none is left running its task after this process exits.
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
    return results


_ADDRESS = re.compile(r"^(tcp|tls|inproc|ucx|ws|wss)://\S+$|^[A-Za-z0-9_.\-\[\]:]+:\d+$")


def check_scheduler_address(address: str) -> None:
    """:class:`StudyUsageError` unless ``address`` looks like a scheduler address (checked with
    the other options, before any folder is created)."""
    if not _ADDRESS.match(address):
        raise StudyUsageError(
            f"--scheduler: {address!r} is not a scheduler address like tcp://HOST:PORT"
        )


def connect_scheduler(address: str, timeout: float = 10.0):
    """A ``dask.distributed.Client`` for ``address``; :class:`StudyUsageError` if dask is not
    installed, the address is malformed or the scheduler does not answer within ``timeout``."""
    check_scheduler_address(address)
    try:
        from distributed import Client
    except ImportError:
        raise StudyUsageError("--scheduler needs Dask: pip install 'koopfast[dask]'") from None
    try:
        return Client(address, timeout=f"{timeout}s")
    except Exception as e:  # OSError, TimeoutError, ValueError from the comm layer
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise StudyUsageError(f"--scheduler: cannot connect to {address}: {msg}") from None
