"""The executive's state machine and loop, on the lockstep sim (deterministic) and in real time."""
from __future__ import annotations

import time

import numpy as np
import pytest

from rigvid.drivers import registry
from rigvid.drivers.errors import RigvidError
from rigvid.runtime.executive import Executive, ExecutiveConfig, State
from rigvid.runtime.trajectory.path import CartesianLimits, linear_path

Q_A = np.array([0.4, -0.1, 0.2, 1.0, 0.1, 1.2, 0.3])


def _executive(realtime: bool = False, **config) -> tuple[Executive, object]:
    robot = registry.create("sim-xarm7", realtime=realtime)
    robot.arm.connect()
    robot.arm.enable()
    return Executive(robot.arm, robot.clock, robot.descriptions["arm"], ExecutiveConfig(**config)), robot


def _run_for(ex: Executive, seconds: float) -> None:
    ex.run(lambda: False, timeout_s=seconds)


def _states(ex: Executive) -> list[str]:
    return [kind for _, kind, _ in ex.events if "->" in kind]


def _line(ex: Executive, dp=(0.15, 0.1, -0.05)):
    T0 = ex.tool_pose(ex.q_cmd)
    T1 = T0.copy()
    T1[:3, 3] += dp
    return linear_path(T0, T1, ex.period, CartesianLimits(v=0.1))


def test_move_joints_reaches_the_target_and_returns_to_idle():
    ex, _ = _executive()
    ex.move_joints(Q_A)
    assert ex.wait_idle(10.0)
    assert ex.state == State.IDLE
    _run_for(ex, 0.3)  # the servo settles
    np.testing.assert_allclose(ex.status.q, Q_A, atol=2e-3)
    assert _states(ex) == ["idle->moving", "moving->idle"]


def test_idle_holds_position():
    ex, _ = _executive()
    _run_for(ex, 0.2)
    q0 = ex.status.q.copy()
    _run_for(ex, 1.0)
    assert np.abs(ex.status.q - q0).max() < 1e-4


def test_pause_resume_mid_move():
    ex, _ = _executive()
    ex.move_joints(Q_A)
    _run_for(ex, 0.08)
    ex.pause()
    _run_for(ex, 0.5)
    assert ex.state == State.PAUSED and ex.status.at_rest
    q_paused = ex.status.q.copy()
    _run_for(ex, 0.5)
    assert np.abs(ex.status.q - q_paused).max() < 1e-4, "paused means holding"
    ex.resume()
    assert ex.wait_idle(10.0)
    _run_for(ex, 0.3)
    np.testing.assert_allclose(ex.status.q, Q_A, atol=2e-3)
    assert _states(ex) == ["idle->moving", "moving->paused", "paused->moving", "moving->idle"]


def test_pause_step_and_abort_mid_path():
    ex, _ = _executive()
    path = _line(ex)
    ex.execute(path)
    _run_for(ex, 0.5)
    ex.pause()
    _run_for(ex, 0.6)
    assert ex.state == State.PAUSED and ex.status.at_rest
    tau = ex.status.plan_time
    ex.step(0.4)
    _run_for(ex, 1.2)
    assert ex.state == State.PAUSED
    assert ex.status.plan_time == pytest.approx(tau + 0.4, abs=0.2)  # plus the deceleration along the path
    ex.abort()
    _run_for(ex, 0.5)
    assert ex.state == State.IDLE and ex.activity is None
    # The tool stopped on the path: distance to the straight line is tiny.
    p = ex.tool_pose()[:3, 3]
    a, b = path.p[0], path.p[-1]
    off_line = np.linalg.norm(np.cross(p - a, b - a)) / np.linalg.norm(b - a)
    assert off_line < 1e-3
    assert _states(ex) == ["idle->executing", "executing->paused", "paused->executing", "executing->paused", "paused->idle"]


def test_abort_mid_move_stops_then_idles():
    ex, _ = _executive()
    ex.move_joints(Q_A)
    _run_for(ex, 0.08)
    ex.abort()
    assert ex.wait_idle(5.0)
    _run_for(ex, 0.3)
    assert ex.state == State.IDLE and ex.status.at_rest
    assert np.abs(ex.status.q - Q_A).max() > 0.01, "aborted before the target"


def test_hold_and_resume_path_completes():
    ex, _ = _executive()
    path = _line(ex)
    ex.execute(path)
    _run_for(ex, 0.4)
    ex.hold()
    _run_for(ex, 0.5)
    assert ex.state == State.HOLDING
    ex.resume()
    assert ex.wait_idle(20.0)
    np.testing.assert_allclose(ex.tool_pose()[:3, 3], path.p[-1], atol=1e-3)


def test_speed_override_slows_a_path():
    times = []
    for speed in (1.0, 0.5):
        ex, _ = _executive()
        ex.set_speed(speed)
        t0 = ex.clock.now()
        ex.execute(_line(ex))
        assert ex.wait_idle(30.0)
        times.append(ex.clock.now() - t0)
    assert times[1] > 1.7 * times[0]


def test_path_far_from_the_tool_is_rejected():
    ex, _ = _executive()
    T0 = ex.tool_pose(ex.q_cmd)
    T0[:3, 3] += [0.05, 0.0, 0.0]
    T1 = T0.copy()
    T1[2, 3] += 0.1
    ex.execute(linear_path(T0, T1, ex.period))
    _run_for(ex, 0.1)
    assert ex.state == State.IDLE
    assert "move there first" in ex.status.message


def test_commands_refused_while_busy_and_bad_targets_raise():
    ex, _ = _executive()
    ex.move_joints(Q_A)
    _run_for(ex, 0.02)
    ex.move_joints(np.zeros(7))
    _run_for(ex, 0.02)
    assert "cannot move while moving" in ex.status.message
    with pytest.raises(RigvidError, match="joint4 target"):
        ex.move_joints(np.array([0, 0, 0, 5.0, 0, 0, 0]))
    with pytest.raises(RigvidError, match="7 joints"):
        ex.move_joints(np.zeros(6))
    with pytest.raises(RigvidError, match="speed override"):
        ex.set_speed(0.0)


def test_estop_stops_commanding_and_reset_recovers():
    ex, robot = _executive()
    ex.move_joints(Q_A)
    _run_for(ex, 0.08)
    ex.estop("operator pressed e-stop")
    _run_for(ex, 0.02)
    assert ex.state == State.ESTOP and ex.activity == "estop", "category 1: braking within limits first"
    _run_for(ex, 1.0)
    assert ex.state == State.ESTOP and ex.activity is None and ex.status.at_rest
    writes = []
    original = robot.arm.write_position
    robot.arm.write_position = lambda q: writes.append(q) or original(q)
    _run_for(ex, 0.5)
    assert writes == [], "no command after an e-stop"
    ex.reset()
    _run_for(ex, 0.1)
    assert ex.state == State.IDLE and writes, "reset resumes holding"


def test_protective_stop_is_controlled_then_needs_reset():
    ex, _ = _executive()
    ex.execute(_line(ex))
    _run_for(ex, 0.5)
    ex.protective_stop("workspace limit")
    _run_for(ex, 1.0)
    assert ex.state == State.PROTECTIVE_STOP and ex.status.at_rest and ex.activity is None
    ex.move_joints(Q_A)
    _run_for(ex, 0.05)
    assert ex.state == State.PROTECTIVE_STOP, "no motion before acknowledging"
    ex.reset()
    ex.move_joints(Q_A)
    assert ex.wait_idle(10.0) and ex.state == State.IDLE


def test_driver_failure_mid_motion_faults_without_crashing():
    ex, robot = _executive()
    ex.move_joints(Q_A)
    _run_for(ex, 0.05)

    def broken(q):
        raise ConnectionError("cable unplugged")

    robot.arm.write_position = broken
    _run_for(ex, 0.1)
    assert ex.state == State.FAULT and "cable unplugged" in ex.status.message
    del robot.arm.write_position
    ex.reset()
    _run_for(ex, 0.1)
    assert ex.state == State.IDLE


def test_lockstep_loop_keeps_exact_period():
    ex, _ = _executive()
    _run_for(ex, 1.0)
    s = ex.stats.summary()
    assert s["ticks"] == 250 and s["deadline_misses"] == 0
    assert s["period_p99_us"] == pytest.approx(4000.0)


def test_a_deliberately_delayed_tick_is_counted_as_a_deadline_miss():
    ex, _ = _executive(realtime=True)
    calls = {"n": 0}

    def slow_once(_ex):
        calls["n"] += 1
        if calls["n"] == 50:
            time.sleep(0.011)  # almost three periods

    ex._tick_hook = slow_once
    _run_for(ex, 0.5)
    s = ex.stats.summary()
    assert s["deadline_misses"] >= 2
    assert s["period_max_us"] > 10_000


def test_streamed_targets_are_followed_and_a_stale_stream_holds():
    ex, _ = _executive()
    q0 = ex.status.q.copy()
    for k in range(75):  # 0.3 s of a slowly moving target, refreshed every tick
        ex.stream(q0 + np.r_[0.002 * k, np.zeros(6)])
        _run_for(ex, ex.period)
    assert ex.state == State.MOVING and ex.activity == "stream"
    _run_for(ex, 0.5)  # the stream stops: the watchdog holds within its timeout
    assert ex.state == State.HOLDING and "no fresh target" in ex.status.message
    assert ex.status.at_rest
    held = ex.status.q.copy()
    _run_for(ex, 0.3)
    assert np.abs(ex.status.q - held).max() < 1e-4
    ex.stream(held + np.r_[0.01, np.zeros(6)])  # a fresh target resumes the stream
    _run_for(ex, 0.02)
    assert ex.state == State.MOVING


def test_closed_loop_path_holds_while_the_tracker_is_stale_and_resumes():
    ex, _ = _executive()
    path = _line(ex)
    ex.execute(path, require_tracker=True)
    for _ in range(100):  # 0.4 s with fresh tracked poses
        ex.tracker_update(ex.clock.now())
        _run_for(ex, ex.period)
    assert ex.state == State.EXECUTING
    _run_for(ex, 0.6)  # the tracker goes silent
    assert ex.state == State.HOLDING and "stale" in ex.status.message
    tau = ex.status.plan_time
    _run_for(ex, 0.3)
    assert ex.status.plan_time == pytest.approx(tau, abs=1e-3), "holding: the plan does not advance"
    for _ in range(1000):
        ex.tracker_update(ex.clock.now())
        _run_for(ex, ex.period)
        if ex.state == State.IDLE:
            break
    assert ex.state == State.IDLE and "path done" in ex.status.message


def test_garbage_collection_pauses_while_a_real_time_loop_runs_and_resumes_after_the_last():
    import gc

    assert gc.isenabled()
    first, _ = _executive(realtime=True)
    second, _ = _executive(realtime=True)
    first.start()
    second.start()
    try:
        assert not gc.isenabled() and gc.get_freeze_count() > 0  # a pass would hold the interpreter lock
        first.shutdown()
        assert not gc.isenabled()  # the other loop still runs
    finally:
        first.shutdown()
        second.shutdown()
    assert gc.isenabled() and gc.get_freeze_count() == 0
