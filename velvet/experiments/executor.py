"""Where the reproduction's independent tasks run: this process, a local process pool, or a Dask cluster.

Engine: **Dask distributed** (the ``cluster`` extra: ``pip install velvet-grasp[cluster]``), not Ray. Why:
its :meth:`distributed.Client.get_executor` is a ``concurrent.futures.Executor``, so the cluster and the
default local process pool run the *same* code (``submit`` a top-level task function, collect with
``as_completed``); it is pure Python wheels (~10 MB with its dependencies, installed here in seconds),
where Ray is a ~60 MB binary wheel with its own object store and dashboard processes; a laptop or a
lab's machines join with ``dask scheduler`` / ``dask worker tcp://HOST:8786`` (or dask-jobqueue on a
batch system), and ``--cluster local:N`` runs a LocalCluster of N single-threaded worker processes on
this machine, which is how the Dask path is tested and measured here. Our tasks are coarse (seconds
each, a pybullet world and OMPL per task) and exchange only small JSON-able specs and results, so
neither engine's data-plane features (Ray's shared-memory object store) would be used.

The default install needs none of it: without ``--cluster`` tasks run on a
``concurrent.futures.ProcessPoolExecutor`` (spawned workers, one thread each) or, with one worker, in
this process.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import multiprocessing
import os
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

from ..errors import ConfigError

__all__ = ["ExecutorSpec", "SerialExecutor", "open_executor", "run_tasks", "CLUSTER_EXTRA_HINT"]

log = logging.getLogger(__name__)

#: What to install when --cluster is given without Dask distributed.
CLUSTER_EXTRA_HINT = "pip install 'velvet-grasp[cluster]' (Dask distributed)"
#: Prefix of a --cluster value that starts a LocalCluster of this many worker processes here.
LOCAL_CLUSTER_PREFIX = "local:"
#: Environment set in every worker before numeric libraries load: one thread per process (the tasks
#: are parallel already; numba/BLAS threads on top would oversubscribe the cores).
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                     "NUMBA_NUM_THREADS": "1"}


@dataclass(frozen=True)
class ExecutorSpec:
    """Where tasks run.

    Attributes:
        workers: local worker processes (1: in this process, no pool).
        cluster: a Dask scheduler address (``tcp://host:8786``), ``local:N`` for a LocalCluster of N
            worker processes here, or None for the local pool.
    """

    workers: int = 1
    cluster: str | None = None

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.cluster is not None and self.cluster.startswith(LOCAL_CLUSTER_PREFIX):
            count = self.cluster[len(LOCAL_CLUSTER_PREFIX):]
            if not count.isdigit() or int(count) < 1:
                raise ConfigError(f"--cluster {self.cluster}: expected local:N with N >= 1 workers, or a scheduler "
                                  "address such as tcp://host:8786")

    def describe(self) -> str:
        if self.cluster is not None:
            return f"dask cluster {self.cluster}"
        return "this process" if self.workers == 1 else f"a local pool of {self.workers} processes"


class SerialExecutor(cf.Executor):
    """Runs each task at submit time in this process (one worker: easy to debug, no pickling)."""

    def submit(self, fn, /, *args, **kwargs):
        future: cf.Future = cf.Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except BaseException as error:  # delivered through the future, like a pool would
            future.set_exception(error)
        return future


def _single_thread_worker() -> None:
    os.environ.update(SINGLE_THREAD_ENV)


@contextmanager
def open_executor(spec: ExecutorSpec) -> Iterator[cf.Executor]:
    """A ``concurrent.futures.Executor`` for ``spec`` (closed, and a LocalCluster stopped, on exit)."""
    if spec.cluster is None:
        if spec.workers == 1:
            yield SerialExecutor()
            return
        pool = cf.ProcessPoolExecutor(max_workers=spec.workers, mp_context=multiprocessing.get_context("spawn"),
                                      initializer=_single_thread_worker)
        try:
            yield pool
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError as error:
        raise ConfigError(f"--cluster {spec.cluster} needs Dask distributed: {CLUSTER_EXTRA_HINT}") from error
    cluster = None
    if spec.cluster.startswith(LOCAL_CLUSTER_PREFIX):
        n = int(spec.cluster[len(LOCAL_CLUSTER_PREFIX):])
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                               env=SINGLE_THREAD_ENV)
        client = Client(cluster)
    else:
        try:
            client = Client(spec.cluster, timeout="30s")
        except OSError as error:
            raise ConfigError(f"--cluster {spec.cluster}: cannot reach the Dask scheduler ({error}); start one with "
                              "`dask scheduler` and workers with `dask worker ADDRESS`") from error
    try:
        log.info("dask: %s", client)
        # a ClientExecutor: the concurrent.futures interface the local pool has
        yield client.get_executor(pure=False)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_tasks(executor: cf.Executor, fn: Callable, specs: dict, *, on_result: Callable[[object, object], None],
              progress: Callable[[Iterable], Iterable] = lambda it: it) -> None:
    """Submit ``fn(spec)`` for every {key: spec}; ``on_result(key, result)`` in this process as each finishes.

    A failed task raises here (the caller's executor exit cancels what is still queued). On a
    :class:`SerialExecutor` each task runs and is handed to ``on_result`` before the next starts
    (submitting them all first ran the whole batch before the first result was saved: a killed
    ``--workers 1`` run kept nothing).
    """
    if isinstance(executor, SerialExecutor):
        for key in progress(list(specs)):
            on_result(key, executor.submit(fn, specs[key]).result())
        return
    futures = {executor.submit(fn, spec): key for key, spec in specs.items()}
    for future in progress(cf.as_completed(futures)):
        on_result(futures[future], future.result())
