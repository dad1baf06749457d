"""Executing a plan on a robot through its executive (open loop): joint move to the start, then the steps."""
from __future__ import annotations

import numpy as np

from rigvid.runtime.executive import Executive, State, TrackingError
from rigvid.runtime.session import wait_done
from rigvid.runtime.trajectory.path import spline_path
from rigvid.runtime.trajectory.plan import GripperStep, PathStep, Plan


def run_plan(plan: Plan, ex: Executive, gripper, realtime: bool, speed: float = 1.0, on_start=None, on_step=None) -> dict:
    """Run every step; return duration, per-step and overall tracking error, and how it ended.

    ``on_start(ex)`` is called when the first step begins (after the joint move to q_start),
    ``on_step(name, ex)`` at the start of every step.
    """
    ex.set_speed(speed)
    ex.move_joints(plan.q_start)
    if not wait_done(ex, realtime, timeout_s=120.0) or ex.status.state != State.IDLE:
        return _report(ex, {}, 0.0, ok=False)
    hold_for(ex, realtime, 0.2)  # the servo settles on the start configuration
    t0 = ex.clock.now()
    if on_start is not None:
        on_start(ex)
    per_step = {}
    total = TrackingError()
    for step in plan.steps:
        if on_step is not None:
            on_step(step.name, ex)
        if isinstance(step, PathStep):
            ex.execute(spline_path(step.t, step.T, ex.period))
            finished = wait_done(ex, realtime, timeout_s=step.duration / speed + 30.0)
            per_step[step.name] = ex.tracking.summary()
            total.merge(ex.tracking)
            if not finished or ex.status.state != State.IDLE:
                return _report(ex, per_step, ex.clock.now() - t0, ok=False, total=total)
        elif isinstance(step, GripperStep):
            if gripper is None:
                return _report(ex, per_step, ex.clock.now() - t0, ok=False, total=total, note=f"step {step.name!r} needs a gripper")
            gripper.command_width(step.width_m, step.force_n)
            hold_for(ex, realtime, step.dwell_s)
            if ex.status.state != State.IDLE:
                return _report(ex, per_step, ex.clock.now() - t0, ok=False, total=total)
            per_step[step.name] = {"width_m": round(gripper.read_state().width, 4), "grasped": gripper.read_state().grasped}
    return _report(ex, per_step, ex.clock.now() - t0, ok=True, total=total)


def hold_for(ex: Executive, realtime: bool, seconds: float) -> None:
    if realtime:
        import time

        time.sleep(seconds)
    else:
        ex.run(lambda: False, timeout_s=seconds)


def _report(ex: Executive, per_step: dict, duration: float, ok: bool, total: TrackingError | None = None, note: str = "") -> dict:
    st = ex.status
    return {
        "ok": ok and st.state == State.IDLE,
        "state": st.state.value,
        "message": note or st.message,
        "duration_s": round(float(duration), 3),
        "tracking": (total or TrackingError()).summary(),
        "steps": per_step,
        "loop": ex.stats.summary(),
        "final_q": np.round(st.q, 5).tolist(),
    }
