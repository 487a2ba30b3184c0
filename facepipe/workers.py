"""Worker processes on one machine: how many PoCL threads each gets.

PoCL's CPU driver (the ``pthread`` device of PoCL 3.0) starts one worker thread per
core in every process that opens an OpenCL context. N pipeline workers on one machine
would then run N x cores threads. Each worker process is given
``max(1, cores // N)`` threads instead, through the variables PoCL reads before its
first OpenCL call: ``POCL_MAX_PTHREAD_COUNT`` (PoCL 3.x; checked: the device then
reports that many compute units) and ``POCL_CPU_MAX_CU_NUM`` (its name from PoCL 4 on).
A value the user set wins. ``cores`` is the CPUs this process may run on
(``os.sched_getaffinity``), so a SLURM allocation or ``taskset`` is respected.
"""

from __future__ import annotations

import os

POCL_THREAD_VARS = ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_NUM")


def usable_cores() -> int:
    """CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def pocl_threads_per_worker(workers_on_this_machine: int, cores: int | None = None) -> int:
    """PoCL threads for each of ``workers_on_this_machine`` processes sharing ``cores`` (default: usable)."""
    cores = usable_cores() if cores is None else cores
    return max(1, cores // max(1, workers_on_this_machine))


def limit_pocl_threads(threads: int) -> int:
    """Set PoCL's thread count for this process (before its first OpenCL call); returns the count in force.

    Does nothing where the user set one of :data:`POCL_THREAD_VARS`.
    """
    for var in POCL_THREAD_VARS:
        if var in os.environ:
            return int(os.environ[var]) if os.environ[var].isdigit() else threads
    for var in POCL_THREAD_VARS:
        os.environ[var] = str(threads)
    return threads
