"""Worker processes on one machine: how many PoCL threads each gets.

PoCL's CPU driver (the ``pthread`` device of PoCL 3.0) starts one worker thread per
core in every process that opens an OpenCL context. N pipeline workers on one machine
would then run N x cores threads. Each worker process is given
``max(1, cores // N)`` threads instead, through the variables PoCL reads before its
first OpenCL call: ``POCL_MAX_PTHREAD_COUNT`` (PoCL 3.x; checked: the device then
reports that many compute units) and ``POCL_CPU_MAX_CU_NUM`` (its name from PoCL 4 on).
A value the user set wins. ``cores`` is the CPUs this process may run on
(``os.sched_getaffinity``), so a SLURM allocation or ``taskset`` is respected.

BLAS and OpenMP (NumPy's OpenBLAS, SciPy) run one thread per process
(:data:`BLAS_THREAD_VARS` = 1, set by the CLI before NumPy loads and in every worker;
again a user's value wins). Measured on the 2-core VM (load 6-7 from other work):
synth_scans + cleanup of 12 reduced scans took 22.9 s (-j 1) and 34.4 s (-j 2) with
OpenBLAS's default of one spinning thread per core in each process, 9.9 s and 12.5 s
with one. And the thread count changes the last bits of some results (the cleaned
real scans), so one thread everywhere also makes the bytes independent of ``-j``, of
the executor and of the machine's core count.
"""

from __future__ import annotations

import os

POCL_THREAD_VARS = ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_NUM")
BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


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


def single_thread_blas() -> None:
    """One BLAS/OpenMP thread for this process (before NumPy is imported; a user's values win)."""
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")
