"""Running a stage's items on Dask ``distributed``: a local cluster, or a scheduler elsewhere.

The runner (:mod:`facepipe.runner`) plans on the client exactly as it does for the
process executor: digests, temporary paths and the lock are decided there, and each
item is one task that calls :func:`facepipe.runner.execute` on a worker. A worker
writes its item's outputs and manifest itself, to the build directory, which every
worker must reach by the same path (a shared file system on a cluster); the client
only reads them back when it plans the next stage.

Faults:

- A worker process that dies during an item (SIGKILL, the OOM killer, a node going
  away): the scheduler gives the task to another worker; after the scheduler's
  ``distributed.scheduler.allowed-failures`` deaths (set to ``worker_retries`` for a
  local cluster; a remote scheduler keeps its own, reported at the start) the task
  fails with ``KilledWorker`` and the item is quarantined "worker died", its
  temporary files removed by the client.
- The scheduler going away: the run stops with one line naming it; what completed is
  kept (each item's manifest is written by its worker) and the next run redoes the rest.
- Ctrl-C or SIGTERM on the client: queued tasks are cancelled; a local cluster is
  shut down and the temporaries of interrupted items are removed.

Each task runs in a worker process with one thread (``--nthreads 1``: stages keep
per-process state such as an OpenCL context); the PoCL thread count of each worker
process is the machine's cores divided by the worker threads on that machine
(:mod:`facepipe.workers`).
"""

from __future__ import annotations

import contextlib
import logging
import re
import secrets
import sys
from typing import Callable

from distributed.diagnostics.plugin import WorkerPlugin

from facepipe.errors import FacepipeError, RunStopped
from facepipe.runner import Job, JobResult, execute, write_worker_death
from facepipe.workers import limit_pocl_threads, pocl_threads_per_worker


def _host(address: str) -> str:
    """``tcp://10.0.0.5:40123`` -> ``10.0.0.5``."""
    return re.sub(r"^\w+://", "", address).rsplit(":", 1)[0]


class PoclThreads(WorkerPlugin):
    """Worker plugin: before the worker's first task, limit PoCL's threads for its machine.

    ``per_host``: worker threads per host, counted by the client when the run starts;
    a worker that joins later counts as the only one on its machine unless listed.
    """

    name = "facepipe-pocl-threads"

    def __init__(self, per_host: dict[str, int]):
        self.per_host = per_host

    def setup(self, worker) -> None:
        threads = pocl_threads_per_worker(self.per_host.get(_host(worker.address), 1))
        worker.facepipe_pocl_threads = limit_pocl_threads(threads)



# The environment of the workers of the clusters facepipe starts: Dask's own default, one BLAS/OpenMP
# thread, as the process pool's workers and the CLI have (facepipe.workers: BLAS's thread count changes
# the last bits of some results, measured on the cleaned real scans, and more threads were slower).
WORKER_ENVIRON = {"MALLOC_TRIM_THRESHOLD_": 65536, "OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1,
                  "OPENBLAS_NUM_THREADS": 1}


def local_cluster(workers: int):
    """A ``LocalCluster`` as facepipe starts one: ``workers`` processes of 1 thread on loopback.

    Its HTTP server takes a free loopback port; its workers run one BLAS thread (:data:`WORKER_ENVIRON`).
    """
    import dask
    from distributed import LocalCluster

    with dask.config.set({"distributed.nanny.pre-spawn-environ": WORKER_ENVIRON}):
        return LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                            dashboard_address="127.0.0.1:0", silence_logs=logging.CRITICAL)


def run_item(job: Job) -> JobResult:
    """The task: :func:`facepipe.runner.execute` on a worker."""
    return execute(job)


class DaskExecutor:
    """A Dask client for one run: ``scheduler`` (an address) or a local cluster of ``workers`` processes.

    ``retries``: deaths of an item's worker that are retried (local cluster; see the module doc).
    """

    def __init__(self, scheduler: str | None, workers: int, retries: int, out=sys.stderr,
                 connect_timeout_s: float = 20.0):
        try:
            import dask
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - the pinned dependencies include it
            raise FacepipeError(f"the dask executor needs dask and distributed ({exc}); "
                                "`pip install -e .` installs the pinned versions") from None
        self.out = out
        self.cluster = None
        self.submitted = 0
        self.retries = retries
        for name in ("distributed", "distributed.client", "distributed.worker", "distributed.nanny",
                     "distributed.scheduler", "distributed.core"):
            logging.getLogger(name).setLevel(logging.CRITICAL)  # faults are reported here, in one line
        self._config = dask.config.set({"distributed.scheduler.allowed-failures": retries})
        self._config.__enter__()
        try:
            if scheduler:
                self.address = scheduler
                try:
                    self.client = Client(scheduler, timeout=connect_timeout_s)
                except (OSError, TimeoutError) as exc:
                    raise RunStopped(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
                allowed = self.client.run_on_scheduler(
                    lambda: __import__("dask").config.get("distributed.scheduler.allowed-failures"))
                if allowed != retries:
                    print(f"dask: the scheduler at {scheduler} retries an item whose worker died {allowed} "
                          f"time(s) (its distributed.scheduler.allowed-failures), not worker_retries = {retries}",
                          file=out)
                    self.retries = allowed
            else:
                self.cluster = local_cluster(workers)
                self.client = Client(self.cluster)
                self.address = self.cluster.scheduler_address
            if not self.client.scheduler_info().get("workers"):
                self.client.wait_for_workers(1, timeout=connect_timeout_s)
        except BaseException:
            self.close()
            raise
        per_host: dict[str, int] = {}
        for addr, info in self.client.scheduler_info()["workers"].items():
            per_host[_host(addr)] = per_host.get(_host(addr), 0) + int(info.get("nthreads", 1))
        self.client.register_plugin(PoclThreads(per_host), name=PoclThreads.name)
        where = "local cluster" if self.cluster else "scheduler"
        print(f"dask: {where} at {self.address}, {sum(per_host.values())} worker thread(s) on "
              f"{len(per_host)} machine(s)", file=out, flush=True)

    def close(self) -> None:
        """Close the client and (a local cluster) stop its workers; waits for them to exit."""
        with contextlib.suppress(Exception):
            if getattr(self, "client", None) is not None:
                self.client.close(timeout=10)
        with contextlib.suppress(Exception):
            if self.cluster is not None:
                self.cluster.close(timeout=20)
        self.cluster = None
        if getattr(self, "_config", None) is not None:
            self._config.__exit__(None, None, None)
            self._config = None

    def _scheduler_gone(self, exc: BaseException | None = None) -> RunStopped:
        detail = f" ({type(exc).__name__}: {exc})" if exc is not None and str(exc) else ""
        return RunStopped(f"lost the Dask scheduler at {self.address}{detail}; the run stopped (completed items "
                          "are kept: rerun to do the rest)")

    def _threads(self) -> int:
        """Worker threads connected now, asked of the scheduler (at least 1: a restarting worker comes back).

        Not the client's cached ``scheduler_info()``: for a second after a worker dies it still lists
        it, and a second task sent to the surviving worker would be blamed if that one died too.
        """
        return max(1, sum(self.client.nthreads().values()))

    def run(self, jobs: list[Job], finished: Callable[[JobResult], None], stop_requested: Callable[[], bool]) -> None:
        """Run ``jobs`` as tasks, hand each result to ``finished`` as it arrives.

        At most one task per worker thread is out at a time: a worker then holds only the
        item it runs, and when it dies the scheduler blames that item alone (a task merely
        queued on a dead worker counts a death as well in Dask).
        """
        from distributed import wait
        from distributed.client import FuturesCancelledError
        from distributed.comm import CommClosedError

        queue = list(jobs)
        futures: dict = {}
        pending: set = set()
        gone = (FuturesCancelledError, CommClosedError, OSError, TimeoutError)
        try:
            while queue or pending:
                try:
                    while queue and len(pending) < self._threads():
                        job = queue.pop(0)
                        key = f"{job.stage}-{job.item}-{secrets.token_hex(4)}"
                        fut = self.client.submit(run_item, job, key=key, pure=False, retries=0)
                        futures[fut] = job
                        pending.add(fut)
                        self.submitted += 1
                    with self.client.as_current():  # wait() uses the current client's loop, not ours otherwise
                        done, not_done = wait(list(pending), timeout=2.0, return_when="FIRST_COMPLETED")
                    pending = set(not_done)
                    if self.client.status not in ("running", "newly-created"):
                        raise self._scheduler_gone()
                    for fut in done:
                        self._collect(fut, futures[fut], finished)
                except gone as exc:
                    if isinstance(exc, TimeoutError) and self.client.status == "running":
                        continue
                    raise self._scheduler_gone(exc) from None
                if stop_requested():
                    self.client.cancel(list(pending))
                    return
        except BaseException:
            with contextlib.suppress(Exception):
                self.client.cancel(list(pending))
            if self.cluster is not None:  # our workers: stop them, then no temporary is being written
                self.close()
            for fut in pending:
                futures[fut].remove_temporaries()
            raise

    def _collect(self, fut, job: Job, finished: Callable[[JobResult], None]) -> None:
        from distributed.scheduler import KilledWorker

        if fut.status == "finished":
            finished(fut.result())
            return
        if fut.status == "cancelled":
            raise self._scheduler_gone()
        exc = fut.exception()
        if isinstance(exc, KilledWorker):
            what = (f"worker died ({self.retries + 1} time(s) while running it; last worker "
                    f"{getattr(exc, 'last_worker', None) and exc.last_worker.address}; see its log for the signal)")
        else:  # execute() catches everything; this is a task that could not start (e.g. unpicklable on the worker)
            what = f"could not run on a Dask worker: {type(exc).__name__}: {exc}"
        print(f"{job.stage}/{job.item}: {what}", file=self.out, flush=True)
        why = write_worker_death(job, what)
        fatal = f"{job.stage}/{job.item}: {what}, and its failure record could not be written: {why}" if why else None
        finished(JobResult(job.stage, job.item, False, 0.0, what, fatal=fatal))

