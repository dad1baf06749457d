"""Real-time scheduling for the control thread, used when the OS allows it and never required.

CPU layout: with several CPUs, the control loop takes the last one and CPU-heavy
workers of the runtime (the live pose tracker, a simulated camera's renderer: separate
processes) are kept off it with :func:`keep_off_control_cpu`, from birth with
:func:`starting_off_control_cpu`. On a machine whose every core is busy, the control
loop's core stalls too (measured on a 2-vCPU VM: a bare SCHED_FIFO loop misses 0.1-0.5 %
of its 4 ms wake-ups when two busy processes float over both cores, none when they share
the other one).
"""
from __future__ import annotations

import contextlib
import functools
import os
import sys


def make_current_thread_realtime(priority: int = 80, cpu: int | None = None) -> list[str]:
    """Try SCHED_FIFO at ``priority`` and pinning to ``cpu`` for the calling thread; say what took effect.

    On Linux, pid 0 in the sched_* calls means the calling thread. Without the
    privilege (CAP_SYS_NICE or an rtprio limit) the loop runs at normal priority.
    """
    applied = []
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            applied.append(f"SCHED_FIFO priority {priority}")
        except (PermissionError, OSError) as exc:
            applied.append(f"normal priority (SCHED_FIFO refused: {exc.strerror or exc})")
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
            applied.append(f"pinned to CPU {cpu}")
        except (PermissionError, OSError) as exc:
            applied.append(f"not pinned (affinity refused: {exc.strerror or exc})")
    # Python threads hand over the GIL every switch interval; keep it short so no other thread
    # in this process can hold the loop off for long.
    sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
    return applied


def control_cpu() -> int | None:
    """The CPU reserved for control loops: the last one the process may use, if it may use several."""
    cpus = _process_cpus()
    return cpus[-1] if len(cpus) > 1 else None


@functools.lru_cache(maxsize=1)
def _process_cpus() -> tuple[int, ...]:
    """The CPUs the process was given, read once: later calls may come from a thread already pinned."""
    return tuple(sorted(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else ()


def keep_off_control_cpu(pid: int = 0) -> None:
    """Restrict a worker process (default: the calling one) to the CPUs the control loop does not use."""
    cpu = control_cpu()
    if cpu is None:
        return
    os.sched_setaffinity(pid, set(_process_cpus()) - {cpu})


@contextlib.contextmanager
def starting_off_control_cpu():
    """Within: the calling thread, and every process it starts (they inherit its CPU mask), keeps
    off the control CPU, so a worker's start-up (imports, unpickling) never runs beside the loop."""
    if not hasattr(os, "sched_getaffinity"):
        yield
        return
    saved = os.sched_getaffinity(0)
    keep_off_control_cpu()
    try:
        yield
    finally:
        os.sched_setaffinity(0, saved)


@contextlib.contextmanager
def process_on_control_cpu():
    """Within: every thread of this process runs on the control CPU (threads started inside inherit it).

    For a control process whose heavy work runs in worker processes on the other CPUs. Its
    Python threads take turns on one interpreter lock anyway; on the control CPU the loop's
    SCHED_FIFO thread preempts them, and none of them can be preempted by a worker while it
    holds the lock the loop is waiting for. Measured with the live tracker on 2 vCPUs: deadline
    misses 0.00-0.06 % over 5 runs, against 0.03-0.56 % (and a watchdog stop) without.
    """
    cpu = control_cpu()
    if cpu is None:
        yield
        return
    saved = {}
    for tid in _threads():
        with contextlib.suppress(OSError):  # a thread may end meanwhile
            saved[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, {cpu})
    try:
        yield
    finally:
        for tid, cpus in saved.items():
            with contextlib.suppress(OSError):
                os.sched_setaffinity(tid, cpus)


def _threads() -> list[int]:
    """This process's thread ids (Linux)."""
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]
