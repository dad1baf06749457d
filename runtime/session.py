"""Opening a robot and running its executive for one job (the CLI's motion commands and benchmarks)."""
from __future__ import annotations

import contextlib
import time

from rigvid.drivers import registry
from rigvid.drivers.errors import RigvidError
from rigvid.runtime.executive import _MOTION, Executive, ExecutiveConfig


@contextlib.contextmanager
def executive_session(robot_name: str, realtime: bool = True, arm: str | None = None, config: ExecutiveConfig = ExecutiveConfig(),
                      log_path=None, log_metadata: dict | None = None, **robot_options):
    """Yield (robot, executive) with the arm connected and enabled; in real time the loop runs in its own thread.

    With ``log_path`` the run is recorded in an MCAP execution log (runtime/exec_log.py), closed on exit.
    """
    entry = registry.entry(robot_name)
    options = dict(robot_options)
    if entry.kind == "sim":
        options["realtime"] = realtime
    robot = registry.create(robot_name, **options)
    key = arm or (next(iter(robot.arms)) if len(robot.arms) == 1 else None)
    if key not in robot.arms:
        raise RigvidError(f"{robot_name} has arms {', '.join(robot.arms)}; choose one with --arm")
    handle = robot.arms[key]
    handle.connect()
    try:
        handle.enable()
        log = None
        if log_path is not None:
            from rigvid.runtime.exec_log import ExecutionLog

            desc = robot.descriptions[key]
            log = ExecutionLog(log_path, robot_name, {"arm": key, **(log_metadata or {})}, joint_names=desc.arm_joints)
        ex = Executive(handle, robot.clock, robot.descriptions[key], config, log=log)
        if realtime:
            # A camera's first frame sets up its renderer, holding the interpreter for a quarter of a
            # second: do it before the loop runs, not in the middle of it.
            for camera in robot.cameras.values():
                camera.read()
            ex.start()
        try:
            yield robot, ex
        finally:
            ex.shutdown()
            if log is not None:
                log.close()
    finally:
        robot.close()


def wait_done(ex: Executive, realtime: bool, timeout_s: float) -> bool:
    """Wait until the current activity ends; on Ctrl-C stop the arm in a controlled way, then re-raise."""
    if not realtime:
        return ex.wait_idle(timeout_s)
    t_end = time.monotonic() + timeout_s
    try:
        time.sleep(0.05)  # let the loop take the command
        while time.monotonic() < t_end:
            st = ex.status
            if st.activity is None and st.state not in _MOTION:
                return True
            time.sleep(0.01)
        return False
    except KeyboardInterrupt:
        ex.abort()
        time.sleep(0.5)
        raise
