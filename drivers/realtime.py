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
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    return cpus[-1] if len(cpus) > 1 else None


def keep_off_control_cpu(pid: int = 0) -> None:
    """Restrict a worker process (default: the calling one) to the CPUs the control loop does not use."""
    cpu = control_cpu()
    if cpu is None:
        return
    others = set(os.sched_getaffinity(pid)) - {cpu}
    if others:
        os.sched_setaffinity(pid, others)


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
