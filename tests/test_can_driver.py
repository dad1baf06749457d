"""The CAN arm driver (drivers/can_arm.py) against the emulated actuators: mounting, refusals, faults.

The conformance suite (tests/test_conformance.py, ``-k can``) covers streaming, stopping,
reconnecting, lost replies, a dead line, over-temperature and overload through the executive;
these tests cover what it does not.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

from rigvid.drivers import registry
from rigvid.drivers.can_arm import CanArm, CanArmFault
from rigvid.drivers.can_bus import open_bus
from rigvid.drivers.errors import RigvidError
from rigvid.sim_backends.can_emulator import CanBusEmulator, actuators_for, sim_plant
from rigvid.sim_backends.can_hil import hil_config

PERIOD_S = 0.02


@pytest.fixture
def robot():
    made = registry.create("sim-can-arm")
    try:
        yield made
    finally:
        try:
            made.close()
        except RigvidError:
            pass  # a test that faulted the arm on purpose


def _stream(arm, q_of_k, ticks: int) -> None:
    for k in range(ticks):
        arm.read_state()
        arm.write_position(q_of_k(k))
        time.sleep(PERIOD_S)


def _emulated_enabled(robot) -> list[bool]:
    emulator = robot.backend.emulator
    with emulator.lock:
        return [a.enabled for a in emulator.actuators]


def test_readings_are_joint_angles_whatever_the_mounting(robot):
    # The shipped config mounts the shoulder reversed and offsets three zeros; the driver must
    # still read and command the description's joint angles, as the MuJoCo arm holds them.
    arm = robot.arm
    arm.connect()
    arm.enable()
    q0 = arm.read_state().q.copy()
    delta = np.array([0.2, 0.15, -0.2, 0.3, 0.2, -0.3])
    _stream(arm, lambda k: q0 + delta * min(k / 40, 1.0), 70)
    q_world, _ = robot.backend.world.arm_state("arm")
    np.testing.assert_allclose(arm.read_state().q, q_world, atol=2e-3)
    np.testing.assert_allclose(q_world, q0 + delta, atol=0.01)


def test_a_bad_command_is_refused_and_nothing_is_sent(robot):
    arm = robot.arm
    arm.connect()
    with pytest.raises(RigvidError, match="not enabled"):
        arm.write_position(np.zeros(6))
    arm.enable()
    arm.read_state()
    sent = arm.bus_stats.frames_sent
    with pytest.raises(RigvidError, match="6 finite joint angles"):
        arm.write_position(np.array([0.0, np.nan, 0, 0, 0, 0]))
    with pytest.raises(RigvidError, match="6 finite joint angles"):
        arm.write_position(np.zeros(5))
    assert arm.bus_stats.frames_sent == sent


def test_a_far_goal_is_capped_to_one_step_from_the_present_position(robot):
    arm = robot.arm
    arm.connect()
    arm.enable()
    time.sleep(0.1)  # a lone command, not a stream: the stand-in's drive then adds no velocity feed-forward
    q = arm.read_state().q.copy()
    far = q.copy()
    far[0] += 1.0
    arm.write_position(far)
    assert arm.stats.step_capped == 1
    time.sleep(0.3)
    assert arm.read_state().q[0] == pytest.approx(q[0] + arm.config.max_step_rad, abs=0.01)


def test_error_frames_are_counted_and_tolerated(robot):
    arm = robot.arm
    arm.connect()
    arm.enable()
    q0 = arm.read_state().q.copy()
    robot.backend.emulator.set_faults("errors=5")
    _stream(arm, lambda k: q0, 15)
    assert arm.bus_stats.error_frames == 5
    assert arm.fault is None and arm.enabled


def test_bus_off_faults_and_the_driver_tries_to_disable_every_actuator(robot):
    arm = robot.arm
    arm.connect()
    arm.enable()
    q0 = arm.read_state().q.copy()
    robot.backend.emulator.set_faults("busoff")
    with pytest.raises(CanArmFault, match="bus-off") as raised:
        _stream(arm, lambda k: q0, 25)
    # The emulated bus went silent with the bus-off, as an adapter does: no confirmation can come back.
    assert "disable NOT confirmed by actuator waist" in str(raised.value)
    with pytest.raises(CanArmFault, match="bus-off"):
        arm.read_state()  # latched until a reconnect


def test_a_temperature_above_the_drivers_limit_faults_with_every_actuator_disabled(robot):
    arm = robot.arm
    arm.connect()
    arm.enable()
    q0 = arm.read_state().q.copy()
    robot.backend.emulator.set_faults("temp=0x05:85")
    with pytest.raises(CanArmFault, match=r"wrist_angle \(CAN id 0x05, DM-J4310\): over-temperature, driver \d+ C, "
                                         r"coil 85 C \(limit 80 C\).*every actuator is disabled"):
        _stream(arm, lambda k: q0, 10)
    assert not any(_emulated_enabled(robot))


def test_connect_refuses_a_latched_actuator_error(robot):
    robot.backend.emulator.set_faults("overload=0x02@0.05")  # trips once the shoulder has moved for 50 ms
    arm = robot.arm
    arm.connect()
    arm.enable()
    q0 = arm.read_state().q.copy()
    with pytest.raises(CanArmFault, match="shoulder .*overload"):
        _stream(arm, lambda k: q0 + np.array([0, 0.3, 0, 0, 0, 0]) * min(k / 10, 1.0), 40)
    robot.backend.emulator.set_faults("")
    with pytest.raises(CanArmFault, match=r"shoulder .*overload \(error 0xE\).*clear the actuator's error"):
        arm.connect()


def test_disconnect_disables_every_actuator(robot):
    arm = robot.arm
    arm.connect()
    arm.enable()
    assert all(_emulated_enabled(robot))
    arm.disconnect()
    assert not any(_emulated_enabled(robot))
    with pytest.raises(RigvidError, match="not connected"):
        arm.read_state()


def test_an_actuator_that_does_not_answer_is_named_at_connect():
    config = hil_config()
    world, plant = sim_plant(config)
    present = [a for a in actuators_for(config, plant.gripper) if a.config.name != "wrist_rotate"]
    emulator = CanBusEmulator(open_bus(config.bus), present, plant).start()
    arm = CanArm(config)
    try:
        with pytest.raises(RigvidError, match=r"actuator wrist_rotate \(CAN id 0x06, DM-J4310\) did not answer"):
            arm.connect()
        assert not arm.connected
    finally:
        emulator.stop()


def test_an_interface_that_cannot_open_fails_in_plain_language():
    config = hil_config()
    bad = type(config.bus)("no-such-interface", "can0")
    with pytest.raises(RigvidError, match="cannot open CAN channel 'can0' on interface 'no-such-interface'"):
        open_bus(bad)


def test_the_gripper_follows_width_commands(robot):
    arm, gripper = robot.arm, robot.grippers["arm"]
    arm.connect()
    arm.enable()
    gripper.command_width(0.03)
    q0 = arm.read_state().q.copy()
    _stream(arm, lambda k: q0, 40)
    state = gripper.read_state()
    assert state.width == pytest.approx(0.03, abs=0.002)
    assert robot.backend.world.gripper_width("arm") == pytest.approx(0.03, abs=0.002)
    with pytest.raises(RigvidError, match="outside"):
        gripper.command_width(0.2)

