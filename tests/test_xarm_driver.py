"""Hardware-in-the-loop: the real xArm7 driver (on the unmodified vendor SDK) against the emulated controller.

``sim-xarm7-hil`` runs the emulator in process with the MuJoCo arm as its plant, on a
free loopback address; everything runs in real time.
"""
from __future__ import annotations

import json
import math
import time
from typing import Callable

import numpy as np
import pytest

pytest.importorskip("xarm.wrapper")

from rigvid.drivers import registry  # noqa: E402
from rigvid.drivers.errors import RigvidError  # noqa: E402
from rigvid.drivers.xarm7 import controller_limits, gripper_units_to_m, m_to_gripper_units  # noqa: E402
from rigvid.runtime.executive import Executive, ExecutiveConfig, State  # noqa: E402
from rigvid.runtime.safety_config import load_safety_config  # noqa: E402


def wait_for(predicate: Callable[[], bool], timeout: float = 3.0, period: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return predicate()


@pytest.fixture
def robot():
    robot = registry.create("sim-xarm7-hil")
    robot.arm.connect()
    robot.arm.enable()
    yield robot
    robot.close()


#: The loop's own deadline watchdog (5 misses) is tested in test_executive; on 2 shared, busy CI cores the
#: real-time loop is starved at times, so these driver tests give it 100 ms before it stops protectively.
LOADED_CI = ExecutiveConfig(max_consecutive_misses=25)


@pytest.fixture
def ex(robot):
    ex = Executive(robot.arm, robot.clock, robot.descriptions["arm"], LOADED_CI)
    ex.start()
    yield ex
    ex.shutdown()


def wait_done(ex: Executive, timeout: float = 10.0) -> bool:
    time.sleep(0.05)
    return wait_for(lambda: ex.status.activity is None and ex.status.state not in (State.MOVING, State.EXECUTING), timeout)


def motors_on(robot) -> bool:
    return robot.emulator.controller.report().motor_enable_bits == 0x7F


# ---------------------------------------------------------------------------- connect, limits


def test_connect_enable_and_read_the_realtime_report(robot):
    arm, world = robot.arm, robot.backend
    controller = robot.emulator.controller
    assert arm.enabled and controller.mode == 1 and controller.state in (1, 2) and motors_on(robot)
    s1 = arm.read_state()
    assert s1.q == pytest.approx(world.arm_state("arm")[0], abs=1e-4)
    assert abs(s1.t - time.monotonic()) < 0.05  # monotonic arrival stamp of the latest report
    assert wait_for(lambda: arm.read_state().t > s1.t, 0.1)  # fresh samples at 100 Hz
    assert robot.cameras and "side" in robot.cameras and robot.grippers["arm"].width_range == (0.0, 0.085)


def test_controller_limits_come_from_the_safety_config(robot):
    desc = robot.descriptions["arm"]
    cfg = load_safety_config(desc)
    s = robot.emulator.controller.settings
    assert s.reduced_mode and s.fence_mode and s.self_collision_detection and s.collision_sensitivity == 3
    assert s.reduced_tcp_speed_m_s == pytest.approx(cfg.auto_speed)
    assert s.reduced_joint_speed_rad_s == pytest.approx(float(np.max(desc.limits.v_max)) * cfg.velocity_scale, abs=1e-6)
    box = cfg.workspace[0]
    z_floor = max(box.min[2], cfg.table_z + cfg.table_clearance)
    assert s.boundary_m == pytest.approx([box.max[0], box.min[0], box.max[1], box.min[1], box.max[2], z_floor], abs=1e-3)
    lim = cfg.joint_limits(desc.limits)
    assert s.reduced_joint_ranges[0::2] == pytest.approx(lim.q_min, abs=1e-5)
    assert s.reduced_joint_ranges[1::2] == pytest.approx(lim.q_max, abs=1e-5)
    assert s.T_flange_tcp[2, 3] == pytest.approx(0.172)  # the fence checks the same TCP as the supervisor
    code, states = robot.arm.api.get_reduced_states()
    assert code == 0 and states[1] == list(controller_limits(cfg, desc).boundary_mm)


# ---------------------------------------------------------------------------- streaming


def test_executive_streams_a_smooth_trajectory_the_sim_arm_follows(robot, ex):
    world, desc = robot.backend, robot.descriptions["arm"]
    q0 = ex.status.q.copy()
    a, b = q0.copy(), q0.copy()
    a[0] += 0.4
    a[1] += 0.15
    a[3] -= 0.2
    b[0] -= 0.2
    b[5] += 0.2
    commanded: list[tuple[float, np.ndarray]] = []
    simulated: list[tuple[float, np.ndarray]] = []
    for target in (a, b):
        ex.move_joints(target)
        time.sleep(0.02)
        while ex.status.activity is not None:
            status = ex.status
            commanded.append((status.t, status.q_cmd))
            simulated.append((time.monotonic(), world.arm_state("arm")[0]))
            time.sleep(0.004)
        assert ex.status.state == State.IDLE, ex.status.message
        assert wait_for(lambda: np.max(np.abs(world.arm_state("arm")[0] - target)) < 2e-3, 1.0)
    # Path error: distance of the simulated arm to the commands of the last 80 ms (transport, servo lag and the
    # scheduling delays of a busy CI machine); the median is limited by the 4 ms polling (~2-3 mrad at speed).
    t_cmd = np.array([t for t, _ in commanded])
    q_cmd = np.array([q for _, q in commanded])
    errors = []
    for t, q in simulated:
        recent = (t_cmd <= t) & (t_cmd >= t - 0.08)
        if recent.any():
            errors.append(np.min(np.max(np.abs(q_cmd[recent] - q), axis=1)))
    assert len(errors) > 50 and max(errors) < 0.02 and float(np.median(errors)) < 0.005
    stats = robot.emulator.controller.stats
    assert stats.servo_commands > 100 and stats.errors_raised == [], (stats, ex.status.message)
    assert desc.control_rate_hz == ex.rate_hz == 250.0


# ---------------------------------------------------------------------------- faults


@pytest.mark.parametrize(
    "fault, message",
    [
        ("estop", "emergency stop button pressed (controller error 1)"),
        ("joint_limit", "joint limit reached (controller error 23)"),
        ("servo_speed", "servo_j linear speed exceeded (controller error 60)"),
        ("block_ms=200", "set_servo_angle_j blocked for"),
    ],
)
def test_injected_faults_stop_the_executive_with_a_plain_message(robot, ex, fault, message):
    assert wait_for(lambda: ex.commands_sent > 20, 10.0)  # 80 ms of streaming; a loaded machine may take seconds to start
    robot.emulator.inject(fault)
    assert wait_for(lambda: ex.status.state == State.FAULT, 2.0), ex.status.message
    assert message in ex.status.message
    assert not robot.arm.enabled
    assert wait_for(lambda: not motors_on(robot) and robot.emulator.controller.state == 4, 1.0)  # motion disabled
    sent = robot.emulator.controller.stats.servo_commands
    time.sleep(0.1)
    assert robot.emulator.controller.stats.servo_commands == sent  # nothing is written while faulted
    ex.reset()
    assert wait_for(lambda: ex.status.state == State.IDLE, 2.0), ex.status.message
    assert motors_on(robot) and robot.emulator.controller.mode == 1
    target = ex.status.q.copy()
    target[0] += 0.1
    ex.move_joints(target)
    assert wait_done(ex) and ex.status.state == State.IDLE, ex.status.message
    assert np.max(np.abs(robot.backend.arm_state("arm")[0] - target)) < 0.01


def test_repeated_slow_calls_raise_a_protective_stop(robot, ex):
    arm = robot.arm
    for _ in range(4):
        before = arm.slow.slow_calls
        robot.emulator.inject("block_ms=40")  # each below the single-call limit, together over the bound
        assert wait_for(lambda: arm.slow.slow_calls > before, 1.0)
    assert wait_for(lambda: ex.status.state == State.FAULT, 2.0), ex.status.message
    assert "took over 20 ms" in ex.status.message and "protective stop" in ex.status.message
    assert arm.slow.slow_calls >= 4


# ---------------------------------------------------------------------------- gripper


def test_gripper_closes_and_opens_the_sim_gripper(robot):
    gripper, world = robot.grippers["arm"], robot.backend
    assert m_to_gripper_units(0.085) == 850 and gripper_units_to_m(300) == pytest.approx(0.030)
    gripper.command_width(0.02)
    assert wait_for(lambda: abs(world.gripper_width("arm") - 0.02) < 1e-3, 3.0)
    state = gripper.read_state()
    assert state.width == pytest.approx(0.02, abs=1.5e-3) and not state.grasped and math.isnan(state.force)
    gripper.command_width(0.08)
    assert wait_for(lambda: abs(gripper.read_state().width - 0.08) < 1.5e-3, 3.0)
    with pytest.raises(RigvidError, match="outside"):
        gripper.command_width(0.2)


# ---------------------------------------------------------------------------- registry and CLI


def test_hardware_entry_options():
    with pytest.raises(RigvidError, match="--ip HOST"):
        registry.create("xarm7")
    with pytest.raises(RigvidError, match="always connects to TCP port 502"):
        registry.create("xarm7", ip="192.168.1.10", port="503")
    robot = registry.create("xarm7", ip="192.168.1.10", port="502")  # nothing connects until connect()
    assert robot.cameras == {} and robot.backend is None and robot.arm.host == "192.168.1.10"
    with pytest.raises(RigvidError, match="real time only"):
        registry.create("sim-xarm7-hil", realtime=False)


def test_cli_move_joints_against_an_emulator():
    """``rigvid move-joints --robot xarm7 --ip HOST`` in its own process (its own GIL, as in the field)."""
    import random
    import subprocess
    import sys

    from rigvid.drivers.descriptions.xarm7 import HOME_Q, xarm7
    from rigvid.sim_backends.xarm_controller import XArmControllerEmulator
    from rigvid.sim_backends.xarm_hil import random_loopback_host
    from rigvid.sim_backends.xarm_plant import RateLimitedArmPlant

    rng = random.Random()
    for _ in range(20):
        emulator = XArmControllerEmulator(RateLimitedArmPlant(HOME_Q.copy()), host=random_loopback_host(rng), description=xarm7())
        try:
            emulator.start()
            break
        except OSError:
            continue
    try:
        target = HOME_Q.copy()
        target[0] += 0.2
        argv = ["move-joints", *map(str, target), "--robot", "xarm7", "--ip", emulator.address[0], "--speed", "1", "--json"]
        cli = "from rigvid.runtime.cli import main; raise SystemExit(main())"
        for _ in range(2):  # a busy CI machine may starve the loop; its deadline watchdog then stops: run again
            result = subprocess.run([sys.executable, "-c", cli, *argv], capture_output=True, text=True, timeout=60)
            report = json.loads(next(line for line in reversed(result.stdout.splitlines()) if line.startswith("{")))
            if "consecutive deadline misses" not in report["message"]:
                break
        assert result.returncode == 0, report
        assert report["state"] == "idle" and report["final_joint_err_rad"] < 0.01
        assert emulator.controller.joint_positions == pytest.approx(target, abs=0.01)
        assert emulator.controller.report().motor_enable_bits == 0  # disconnect left motion disabled
    finally:
        emulator.stop()
