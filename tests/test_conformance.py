"""Driver conformance: one suite, every backend behind the HAL's Arm.

Each backend is a factory in :data:`BACKENDS` returning a :class:`Backend`: the robot, which
arm to test, whether it runs in real time, and (for backends on emulated hardware) the
:class:`FaultHooks` that inject faults the way the hardware produces them. Add a backend by
adding a factory; fault tests skip backends without hooks.

* ``sim-aloha``, ``sim-xarm7``: the MuJoCo stand-in, lockstep (deterministic, fast).
* ``sim-aloha-hil``: the real ALOHA driver (drivers/aloha.py) on the Dynamixel bus emulator
  backed by the MuJoCo arm, in real time, so its motions are kept to ~1.5 s.
* ``sim-can-arm``: the CAN actuator driver (drivers/can_arm.py) on emulated MIT-mode actuators
  (python-can virtual bus) backed by the MuJoCo arm, in real time.

Real-time backends run their emulator in this process, competing with the control loop for
the CPU (and the GIL) on shared CI machines, so their executive tolerates a longer run of
deadline misses before its watchdog stops the arm (misses are still counted). What is tested
is the driver's behaviour, not the machine's timing.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
import pytest

from rigvid.drivers import registry
from rigvid.drivers.errors import RigvidError
from rigvid.drivers.hal import Arm, Robot
from rigvid.runtime.executive import Executive, ExecutiveConfig, State

#: Measured joints must follow the commanded ones within this (rad), one period later.
TRACKING_TOLERANCE_RAD = 0.02
#: The streamed trajectory: out and back over this long (s), joint offsets scaled by this (rad).
TRAJECTORY_S = 1.4
TRAJECTORY_AMPLITUDE_RAD = 0.3
#: Real-time backends on shared CI cores: deadline misses in a row before a protective stop.
REALTIME_MISS_LIMIT = 15


class FaultHooks(Protocol):
    """Fault injection on emulated hardware."""

    #: kind -> regex the fault's message (driver exception / executive FAULT message) must match.
    expected: dict[str, str]

    def inject(self, kind: str) -> None:
        """Start fault ``kind``: one of ``lossy-line`` (a few replies lost: retried, no fault),
        ``dead-line`` (every reply lost: fault past the staleness bound), ``hardware-error``
        (a motor latches an error bit), ``overload`` (a joint overloads while moving)."""

    def retries(self) -> int:
        """Retries the driver has made so far."""

    def torque_off_everywhere(self) -> bool:
        """Whether every motor/drive of the arm has its torque off."""


@dataclass
class Backend:
    name: str
    robot: Robot
    key: str
    realtime: bool
    faults: FaultHooks | None = None
    closers: list[Callable[[], None]] = field(default_factory=list)

    @property
    def arm(self) -> Arm:
        return self.robot.arms[self.key]

    @property
    def description(self):
        return self.robot.descriptions[self.key]

    @property
    def executive_config(self) -> ExecutiveConfig:
        return ExecutiveConfig(max_consecutive_misses=REALTIME_MISS_LIMIT) if self.realtime else ExecutiveConfig()

    @property
    def period(self) -> float:
        return 1.0 / self.arm.control_rate_hz

    def sleep(self, seconds: float) -> None:
        self.robot.clock.sleep_until(self.robot.clock.now() + seconds)

    def close(self) -> None:
        self.robot.close()
        for closer in self.closers:
            closer()


class DynamixelBusFaults:
    """Faults of the Dynamixel bus emulator behind ``sim-aloha-hil``."""

    specs = {
        "lossy-line": "drop=0.02,seed=7",
        "dead-line": "drop=1",
        "hardware-error": "hwerror=4:0x04",
        "overload": "overload=2@0.05",
    }
    expected = {
        "dead-line": r"no fresh state for \d+ ms .*no valid status packet",
        "hardware-error": r"motor 4 \(elbow\): overheating",
        "overload": r"motor 2 \(shoulder\): overload",
    }

    def __init__(self, robot: Robot):
        self.robot = robot
        self.bus = robot.backend.bus

    def inject(self, kind: str) -> None:
        from rigvid.sim_backends.dynamixel_bus import parse_fault_spec

        self.bus.set_faults(parse_fault_spec(self.specs[kind]))

    def retries(self) -> int:
        return self.robot.arm.bus_stats.retries

    def torque_off_everywhere(self) -> bool:
        with self.bus.lock:
            return not any(motor.torque_enabled for motor in self.bus.motors)


class CanBusFaults:
    """Faults of the CAN actuator emulator behind ``sim-can-arm`` (sim_backends/can_faults.py)."""

    specs = {
        "lossy-line": "drop=0.02,seed=7",
        "dead-line": "drop=1",
        "hardware-error": "overtemp=0x03",
        "overload": "overload=0x02@0.05",
    }
    expected = {
        "dead-line": r"lost: no reply for \d+ ms",
        "hardware-error": r"actuator elbow \(CAN id 0x03, DM-J4340\): motor coil over-temperature",
        "overload": r"actuator shoulder \(CAN id 0x02, DM-J8009\): overload",
    }

    def __init__(self, robot: Robot):
        self.robot = robot
        self.emulator = robot.backend.emulator

    def inject(self, kind: str) -> None:
        self.emulator.set_faults(self.specs[kind])

    def retries(self) -> int:
        return self.robot.arm.bus_stats.retries

    def torque_off_everywhere(self) -> bool:
        with self.emulator.lock:
            return not any(actuator.enabled for actuator in self.emulator.actuators)


class XArmControllerFaults:
    """Faults of the xArm controller emulator behind ``sim-xarm7-hil``, mapped onto the suite's kinds.

    The xArm streams its state (no polling), so a lossy line only delays reports: there is nothing
    for the driver to retry and that check is skipped.
    """

    specs = {
        "dead-line": "block_ms=300",  # the controller stops answering servo commands
        "hardware-error": "estop",
        "overload": "servo_speed",
    }
    expected = {
        "dead-line": r"set_servo_angle_j blocked for",
        "hardware-error": r"emergency stop button pressed \(controller error 1\)",
        "overload": r"servo_j linear speed exceeded \(controller error 60\)",
    }

    def __init__(self, robot: Robot):
        self.robot = robot
        self.emulator = robot.emulator

    def inject(self, kind: str) -> None:
        if kind not in self.specs:
            pytest.skip(f"sim-xarm7-hil: {kind!r} does not apply to the xArm's streamed state")
        self.emulator.inject(self.specs[kind])

    def retries(self) -> int:
        return 0

    def torque_off_everywhere(self) -> bool:
        import time

        deadline = time.monotonic() + 1.0  # the controller's report trails its state by up to 10 ms
        while time.monotonic() < deadline:
            if self.emulator.controller.report().motor_enable_bits == 0 and self.emulator.controller.state == 4:
                return True
            time.sleep(0.01)
        return False


def _lockstep(name: str) -> Callable[[], Backend]:
    def make() -> Backend:
        robot = registry.create(name, realtime=False)
        return Backend(name, robot, next(iter(robot.arms)), realtime=False)

    return make


def _aloha_hil() -> Backend:
    robot = registry.create("sim-aloha-hil")
    return Backend("sim-aloha-hil", robot, "arm", realtime=True, faults=DynamixelBusFaults(robot))


def _can_arm() -> Backend:
    robot = registry.create("sim-can-arm")
    return Backend("sim-can-arm", robot, "arm", realtime=True, faults=CanBusFaults(robot))


def _xarm7_hil() -> Backend:
    robot = registry.create("sim-xarm7-hil")
    return Backend("sim-xarm7-hil", robot, "arm", realtime=True, faults=XArmControllerFaults(robot))


#: name -> factory: the MuJoCo stand-in, and the real drivers on emulated hardware.
BACKENDS: dict[str, Callable[[], Backend]] = {
    "sim-aloha": _lockstep("sim-aloha"),
    "sim-aloha-hil": _aloha_hil,
    "sim-can-arm": _can_arm,
    "sim-xarm7": _lockstep("sim-xarm7"),
    "sim-xarm7-hil": _xarm7_hil,
}


@pytest.fixture(params=list(BACKENDS))
def backend(request) -> Backend:
    made = BACKENDS[request.param]()
    try:
        yield made
    finally:
        try:
            made.close()
        except RigvidError:
            pass  # a test that faulted the arm on purpose may leave torque-off unconfirmed


def _faults(backend: Backend) -> FaultHooks:
    if backend.faults is None:
        pytest.skip(f"{backend.name} has no emulated hardware to inject faults into")
    return backend.faults


def _executive(backend: Backend) -> Executive:
    backend.arm.connect()
    backend.arm.enable()
    return Executive(backend.arm, backend.robot.clock, backend.description, backend.executive_config)


def _offsets(dof: int) -> np.ndarray:
    """A joint-space direction that stays clear of limits, table and workspace around home."""
    pattern = np.array([1.0, 0.4, -0.4, 0.6, 0.5, -0.6, 0.5])
    return TRAJECTORY_AMPLITUDE_RAD * pattern[:dof]


@dataclass
class Tick:
    q: np.ndarray  # measured
    q_cmd: np.ndarray  # commanded
    t_sent: float  # when the command went out (the end of the tick)
    t_next: float  # when the following tick started, before it read the answer to q_cmd


def _stream(ex: Executive, q_ref: Callable[[int], np.ndarray], ticks: int) -> list[Tick]:
    """Stream ``q_ref(k)`` for ``ticks`` ticks; returns what every tick measured and sent."""
    log: list[Tick] = []

    def hook(ex: Executive) -> None:  # runs first in every tick: ex.status is the previous tick's
        st = ex.status
        log.append(Tick(st.q.copy(), st.q_cmd.copy(), st.t, ex.clock.now()))
        ex.stream(q_ref(len(log)))

    ex._tick_hook = hook
    try:
        ex.run(lambda: len(log) >= ticks)
    finally:
        ex._tick_hook = None
    return log


# ------------------------------------------------------------------------------ the suite


def test_connect_and_read_state(backend: Backend) -> None:
    arm, dof = backend.arm, backend.description.dof
    arm.connect()
    states = []
    for _ in range(5):
        states.append(arm.read_state())
        backend.sleep(backend.period)
    for s in states:
        assert s.q.shape == (dof,) and s.dq.shape == (dof,)
        assert np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.dq))
    times = [s.t for s in states]
    # A state is stamped when it was measured: drivers that stream state slower than the control
    # rate (the xArm's 100 Hz report) repeat a sample, but time never goes back and it moves on.
    assert all(b >= a for a, b in zip(times, times[1:])) and times[-1] > times[0], times


def test_limits_match_the_description(backend: Backend) -> None:
    limits, described = backend.arm.limits, backend.description.limits
    assert limits.names == described.names
    for field_name in ("q_min", "q_max", "v_max", "a_max", "j_max"):
        np.testing.assert_allclose(getattr(limits, field_name), getattr(described, field_name), err_msg=field_name)
    assert backend.arm.control_rate_hz == backend.description.control_rate_hz


def test_a_streamed_trajectory_is_followed(backend: Backend) -> None:
    ex = _executive(backend)
    q0 = ex.q.copy()
    delta = _offsets(backend.description.dof)
    steps = int(round(TRAJECTORY_S / ex.period))

    def q_ref(k: int) -> np.ndarray:
        s = 0.5 * (1.0 - np.cos(2.0 * np.pi * min(k, steps) / steps))  # out and back, at rest at both ends
        return q0 + s * delta

    log = _stream(ex, q_ref, steps + int(0.3 / ex.period))
    transitions = [message for _, kind, message in ex.events if "->" in kind]
    assert ex.state not in (State.FAULT, State.PROTECTIVE_STOP), (transitions, ex.stats.summary())
    measured = np.array([t.q for t in log])
    commanded = np.array([t.q_cmd for t in log])
    # What a tick measured answers the previous tick's command: judge the ticks that started at
    # least half a period after that command went out (every tick in lockstep; in real time a
    # tick delayed by a loaded machine leaves its successor less time).
    waited = np.array([t.t_next - t.t_sent for t in log[:-1]]) >= 0.5 * ex.period
    assert waited.mean() > 0.5, f"the loop ran too irregularly to judge tracking: {ex.stats.summary()}"
    lag = np.abs(measured[1:] - commanded[:-1]).max(axis=1)[waited]
    # In real time one judged tick can still catch the emulated servo a step behind (0.0207 rad once in
    # a full CI run): at most 1 % of the ticks may exceed the tolerance, and none twice it.
    assert np.percentile(lag, 99) < TRACKING_TOLERANCE_RAD and lag.max() < 2 * TRACKING_TOLERANCE_RAD, (
        f"tracking error p99 {np.percentile(lag, 99):.4f} rad, max {lag.max():.4f} rad ({waited.sum()} ticks judged)")
    reference = np.array([q_ref(k) for k in range(len(log))])
    assert np.abs(commanded - reference).max() < 0.1, "the executive followed the streamed reference"
    assert np.abs(measured[steps // 2] - (q0 + delta)).max() < 0.1, "the arm went out..."
    assert np.abs(measured[-1] - q0).max() < 0.01, "...and came back"


def test_stop_holds(backend: Backend) -> None:
    arm = backend.arm
    arm.connect()
    arm.enable()
    q = arm.read_state().q.copy()
    step = np.zeros_like(q)
    step[0] = 0.4 * backend.period  # 0.4 rad/s on the first joint
    for _ in range(int(0.3 / backend.period)):
        q = q + step
        arm.write_position(q)
        backend.sleep(backend.period)
    at_stop = arm.read_state().q
    arm.stop()
    backend.sleep(0.2)
    held = arm.read_state().q
    assert np.abs(held - at_stop).max() < 0.03, "stopped near where stop() was called"
    drift = 0.0
    for _ in range(int(0.3 / backend.period)):
        backend.sleep(backend.period)
        drift = max(drift, float(np.abs(arm.read_state().q - held).max()))
    assert drift < 2e-3, f"drifted {drift:.4f} rad while stopped"


def test_reconnect_after_disconnect(backend: Backend) -> None:
    arm = backend.arm
    arm.connect()
    arm.enable()
    before = arm.read_state().q
    arm.disconnect()
    with pytest.raises(RigvidError):
        arm.read_state()
    arm.connect()
    arm.enable()
    arm.write_position(arm.read_state().q)
    backend.sleep(backend.period)
    after = arm.read_state()
    assert np.all(np.isfinite(after.q))
    assert np.abs(after.q - before).max() < 0.01


# ------------------------------------------------------------------------------ faults


def _run_until_fault(backend: Backend, ex: Executive, timeout_s: float = 2.0) -> None:
    ex.run(lambda: ex.state == State.FAULT, timeout_s=timeout_s)
    assert ex.state == State.FAULT, f"no fault; state {ex.state.value}: {ex.status.message}"


def test_a_lossy_line_is_retried_without_a_fault(backend: Backend) -> None:
    faults = _faults(backend)
    ex = _executive(backend)
    before = faults.retries()
    faults.inject("lossy-line")
    ex.run(lambda: False, timeout_s=0.6)
    assert ex.state == State.IDLE, ex.status.message
    assert faults.retries() > before


def test_a_dead_line_faults_past_the_staleness_bound_with_torque_off(backend: Backend) -> None:
    faults = _faults(backend)
    ex = _executive(backend)
    ex.run(lambda: False, timeout_s=0.1)
    faults.inject("dead-line")
    _run_until_fault(backend, ex)
    assert re.search(faults.expected["dead-line"], ex.status.message), ex.status.message
    assert faults.torque_off_everywhere()
    with pytest.raises(RigvidError, match=faults.expected["dead-line"]):
        backend.arm.read_state()  # the fault stays latched until a reconnect


def test_a_hardware_error_faults_in_plain_language_with_torque_off(backend: Backend) -> None:
    faults = _faults(backend)
    ex = _executive(backend)
    ex.run(lambda: False, timeout_s=0.1)
    faults.inject("hardware-error")
    _run_until_fault(backend, ex)
    assert re.search(faults.expected["hardware-error"], ex.status.message), ex.status.message
    assert faults.torque_off_everywhere()


def test_an_overload_while_moving_faults_with_torque_off(backend: Backend) -> None:
    faults = _faults(backend)
    ex = _executive(backend)
    q0 = ex.q.copy()
    delta = _offsets(backend.description.dof)
    faults.inject("overload")
    ex.move_joints(q0 + delta)
    _run_until_fault(backend, ex)
    assert re.search(faults.expected["overload"], ex.status.message), ex.status.message
    assert faults.torque_off_everywhere()
