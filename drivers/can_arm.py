"""An arm (and gripper) built from MIT-mode CAN actuators, described by a config file.

:class:`CanArm` implements the HAL's :class:`~rigvid.drivers.hal.Arm` and :attr:`CanArm.gripper`
the :class:`~rigvid.drivers.hal.Gripper`, over :class:`~rigvid.drivers.can_bus.MitBus`. Which
actuator drives which joint, its mounting (direction, zero offset), gains and limits come from a
``rigvid.can_arm`` config (drivers/can_config.py); kinematics and limits from the robot
description the config names. SI inside; shaft angles only at this edge.

Lifecycle:

* ``connect()``: open the bus; ask every actuator for its state (the refresh request: nothing
  moves); refuse, in plain language, actuators that do not answer or report a latched error
  or an over-temperature. Torque is left as found.
* ``enable()``: goal := present position, enable every actuator (each must answer "enabled"),
  then at once a hold command at the present position (an enabled actuator with a stale or
  zero command would go limp or jump).
* every tick: ``read_state()`` takes the replies to the previous command (waiting up to
  ``reply_timeout_s``; missing replies are re-requested ``retries`` times, counted);
  ``write_position(q)`` clips to the limits, caps the step from the present position
  (``max_step_rad``), and sends one MIT command per actuator: p = the goal, v = the goal's rate
  (difference of successive goals), kp/kd from the config, no feed-forward torque. The
  gripper's latest goal rides along.
* ``stop()``: goal := present. ``disable()``: disable every actuator (each one tried and
  confirmed). ``disconnect()``: disable, then close the bus.

Faults: bus-off or a failed interface, an actuator with no reply for ``lost_after_s``, an
error code in a reply (over-temperature, over-current, overload, ...), a temperature above
``max_temperature_c``, or an actuator that switched itself off while enabled. On every fault
the driver disables every actuator (each one tried; those that do not confirm are named),
latches the fault and raises :class:`CanArmFault` from that call and every later one until
``connect()`` succeeds again.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import can
import numpy as np

from rigvid.drivers import can_mit
from rigvid.drivers.bus_arm import BusArm, BusGripper, grasp_stalled
from rigvid.drivers.can_bus import BusStats, CanBusError, MitBus, open_bus
from rigvid.drivers.can_config import ActuatorConfig, BusConfig, CanArmConfig
from rigvid.drivers.description import RobotDescription
from rigvid.drivers.errors import RigvidError
from rigvid.drivers.hal import GripperState

GRIPPER = "gripper"


class CanArmFault(RigvidError):
    """The arm faulted (bus-off, lost actuator, actuator error); every actuator was disabled."""


@dataclass
class DriverStats:
    reads: int = 0
    missing_replies: int = 0
    limit_clipped: int = 0
    step_capped: int = 0
    faults: int = 0


class CanArm(BusArm):
    """One arm of MIT-mode CAN actuators (see the module docstring). Thread-safe: one lock."""

    fault_type = CanArmFault
    torque_off_words = "disable"
    all_off_note = "every actuator is disabled"

    def __init__(self, config: CanArmConfig, description: RobotDescription | None = None, name: str | None = None,
                 bus_factory: Callable[[BusConfig], can.BusABC] = open_bus):
        n = len(config.joints)
        super().__init__(config, description or config.description(), name or f"can:{config.bus.channel}", n,
                         config.q_min, config.q_max)
        self._bus_factory = bus_factory
        self.stats = DriverStats()
        self._bus: MitBus | None = None
        self._names = tuple(a.name for a in config.actuators)
        self._tau = np.zeros(n)
        self._goal, self._last_goal = np.zeros(n), np.zeros(n)
        self._since = -np.inf  # when the frames whose replies the next read takes went out
        self._consumed = True  # the next read must ask for fresh state itself
        self._grip = _GripState()
        self.gripper = CanGripper(self) if config.gripper else None

    @property
    def bus_stats(self) -> BusStats:
        return self._bus.stats if self._bus else BusStats()

    # -- lifecycle (connect, disable, disconnect, read_state, write_position, stop: BusArm) --
    def _open(self) -> None:
        bus = MitBus(self._bus_factory(self.config.bus), self.config.actuators, label=f"{self.name} CAN bus")
        try:
            self._bus = bus
            self._discover()
        except BaseException:
            self._close_bus()
            raise

    def enable(self) -> None:
        with self._lock:
            self._require_connected()
            self._refresh()
            self._goal[:] = self._last_goal[:] = self._q
            t = time.monotonic()
            try:
                for a in self.config.actuators:
                    self._bus.special(a, can_mit.Special.ENABLE)
            except CanBusError as exc:
                self._trip(f"{self.name}: enabling failed: {exc}")
            refused = self._confirm(t, lambda code: code == can_mit.ErrorCode.ENABLED)
            if refused:
                self._trip(f"{self.name}: {'; '.join(refused)} did not enable")
            self._enabled = True
            self._grip.goal_theta, self._grip.goal_width = self._grip.theta, None  # the jaws hold where they are
            self._send_goal(np.zeros_like(self._goal))

    # -- every tick --------------------------------------------------------------------------
    def _command(self, goal: np.ndarray) -> None:
        """The goal, with its rate: the difference from the last goal."""
        rate = (goal - self._last_goal) * self.control_rate_hz
        self._goal[:] = goal
        self._send_goal(rate)

    def _hold(self) -> None:
        self._goal[:] = self._q
        self._send_goal(np.zeros_like(self._goal))

    # -- extras ------------------------------------------------------------------------------
    @property
    def torques_nm(self) -> np.ndarray:
        """Joint torques from the last replies (N m)."""
        return self._tau.copy()

    def temperatures_c(self) -> dict[str, tuple[int, int]]:
        """(driver MOS, motor coil) temperature of every actuator from its last reply (degrees C)."""
        out = {}
        for a in self.config.actuators:
            reply = self._bus.latest(a.name).reply if self._bus else None
            if reply is not None:
                out[a.name] = (reply.t_mos_c, reply.t_rotor_c)
        return out

    def set_zero(self, names) -> None:
        """Commissioning: make the present shaft angle of each named actuator its zero (torque must be off)."""
        with self._lock:
            self._require_connected()
            if self._enabled:
                raise RigvidError(f"{self.name}: disable the arm before setting zeros")
            chosen = [self._actuator(n) for n in names]
            t = time.monotonic()
            for a in chosen:
                self._bus.special(a, can_mit.Special.SET_ZERO)
            missing = self._bus.wait_replies([a.name for a in chosen], t, self._confirm_wait())
            if missing:
                raise CanArmFault(f"{self.name}: no reply to set-zero from {', '.join(missing)}")
            self._consumed = True

    # -- internals: state --------------------------------------------------------------------
    def _discover(self) -> None:
        bus = self._bus
        t = time.monotonic()
        for a in self.config.actuators:
            bus.request_state(a)
        missing = bus.wait_replies(self._names, t, self._confirm_wait())
        missing = self._collect(missing, t) if missing else missing
        if missing:
            if len(missing) == len(self._names):
                raise CanBusError(
                    f"no actuator answered on {self.config.bus.interface} channel {self.config.bus.channel!r}: check "
                    f"that the arm is powered, the bit rate ({self.config.bus.bitrate} bit/s) and the termination")
            raise CanBusError(f"{', '.join(self._label(n) for n in missing)} did not answer: check its cable, power and "
                              "CAN id / master id (the vendor's tool)")
        problems = self._reply_problems()
        if problems:
            failures = self._torque_off_all()
            note = f" ({self._not_confirmed(failures)})" if failures else ""
            raise CanArmFault(f"{self.name}: {'; '.join(problems)}: fix the cause, then clear the actuator's error "
                              f"(power-cycle it or send it the clear-error frame){note}")
        self._apply()

    def _refresh(self) -> None:
        """Take fresh replies (asking for them when nothing went out since the last read)."""
        health = self._bus.health()
        if health:
            self._trip(health)
        if self._consumed or time.monotonic() - self._since > 1.5 / self.control_rate_hz:  # nothing fresh owed
            self._since = time.monotonic()
            try:
                for a in self.config.actuators:
                    self._bus.request_state(a)
            except CanBusError as exc:
                self._trip(str(exc))
        missing = self._collect(self._names, self._since)
        self._consumed = True
        if missing:
            self.stats.missing_replies += len(missing)
            now = time.monotonic()
            lost = [(n, now - self._bus.latest(n).t) for n in missing
                    if now - self._bus.latest(n).t > self.config.timing.lost_after_s]
            if lost:
                self._trip("; ".join(f"{self._label(n)} lost: no reply for {age * 1e3:.0f} ms (bound "
                                     f"{self.config.timing.lost_after_s * 1e3:.0f} ms)" for n, age in lost)
                           + ": check its cable and power")
        health = self._bus.health()
        if health:
            self._trip(health)
        problems = self._reply_problems()
        if problems:
            self._trip(f"{self.name}: {'; '.join(problems)}")
        self._apply()

    def _collect(self, names, since: float) -> list[str]:
        """Wait for replies newer than ``since``; re-request the missing ones up to ``retries`` times."""
        bus = self._bus
        missing = bus.wait_replies(names, since, self._reply_wait())
        for _ in range(self.config.timing.retries):
            if not missing or bus.health():
                break
            t = time.monotonic()
            try:
                for n in missing:
                    bus.stats.retries += 1
                    bus.request_state(self._actuator(n))
            except CanBusError:
                break
            missing = bus.wait_replies(missing, t, self._reply_wait())
        return missing

    def _reply_problems(self) -> list[str]:
        out = []
        limit = self.config.max_temperature_c
        for a in self.config.actuators:
            reply = self._bus.latest(a.name).reply
            if reply is None:
                continue
            temps = f"driver {reply.t_mos_c} C, coil {reply.t_rotor_c} C"
            if can_mit.is_fault(reply.error):
                out.append(f"{self._label(a.name)}: {can_mit.describe_error(reply.error)} ({temps})")
            elif max(reply.t_mos_c, reply.t_rotor_c) > limit:
                out.append(f"{self._label(a.name)}: over-temperature, {temps} (limit {limit:.0f} C)")
            elif self._enabled and reply.error == can_mit.ErrorCode.DISABLED:
                out.append(f"{self._label(a.name)} switched itself off")
        return out

    def _apply(self) -> None:
        """Joint values from the latest replies; the state's time is its oldest reply's arrival."""
        t_oldest = np.inf
        for i, a in enumerate(self.config.joints):
            latest = self._bus.latest(a.name)
            r = latest.reply
            self._q[i] = a.joint(r.position)
            self._dq[i] = a.direction * r.velocity
            self._tau[i] = a.direction * r.torque
            t_oldest = min(t_oldest, latest.t)
        self._t = max(self._t, t_oldest)
        if self.gripper is not None:
            latest = self._bus.latest(GRIPPER)
            a = self.config.gripper
            self._grip.theta = a.joint(latest.reply.position)
            self._grip.rate = a.direction * latest.reply.velocity
            self._grip.torque = a.direction * latest.reply.torque
            self._grip.t = latest.t
        self.stats.reads += 1

    # -- internals: commands and faults ------------------------------------------------------
    def _send_goal(self, rate: np.ndarray) -> None:
        """One MIT command per actuator: the arm's goal with its rate, the gripper's latest goal."""
        self._since = time.monotonic()
        try:
            for i, a in enumerate(self.config.joints):
                v = float(np.clip(a.direction * rate[i], -a.model.v_max, a.model.v_max))
                self._bus.command(a, can_mit.Command(a.shaft(self._goal[i]), v, a.kp, a.kd, 0.0))
            if self.gripper is not None:
                a = self.config.gripper
                self._bus.command(a, can_mit.Command(a.shaft(self._grip.goal_theta), 0.0, a.kp, a.kd, 0.0))
        except CanBusError as exc:
            self._trip(f"{self.name}: commanding the arm failed: {exc}")
        self._last_goal[:] = self._goal
        self._consumed = False

    def _confirm(self, since: float, accepted: Callable[[int], bool]) -> list[str]:
        """Actuators whose reply after ``since`` is missing or has an error field ``accepted`` refuses."""
        missing = self._bus.wait_replies(self._names, since, self._confirm_wait())
        bad = [f"{self._label(n)} (no reply)" for n in missing]
        refused = [n for n in self._names if n not in missing and not accepted(self._bus.latest(n).reply.error)]
        if refused:  # a reply owed to an earlier frame may have arrived first: wait for the next one
            self._bus.wait_replies(refused, min(self._bus.latest(n).t for n in refused), self._confirm_wait())
        for n in refused:
            reply = self._bus.latest(n).reply
            if not accepted(reply.error):
                bad.append(f"{self._label(n)} ({can_mit.describe_error(reply.error)})")
        self._consumed = True
        return bad

    def _torque_off_all(self) -> list[str]:
        """Disable every actuator (each one tried), then confirm: failures named."""
        t = time.monotonic()
        failures = []
        for a in self.config.actuators:
            try:
                self._bus.special(a, can_mit.Special.DISABLE)
            except CanBusError as exc:
                failures.append(f"{self._label(a.name)} ({exc})")
        sent = [n for n in self._names if not any(f.startswith(self._label(n) + " ") for f in failures)]
        missing = self._bus.wait_replies(sent, t, self._confirm_wait())
        failures += [f"{self._label(n)} (no reply)" for n in missing]
        still = self._still_enabled([n for n in sent if n not in missing])
        failures += [f"{self._label(n)} (still enabled)" for n in still]
        self._consumed = True
        return failures

    def _still_enabled(self, names) -> list[str]:
        """Those of ``names`` whose latest reply says enabled, after one more wait: a reply owed to an
        earlier frame may have arrived first."""
        on = [n for n in names if self._bus.latest(n).reply.error == can_mit.ErrorCode.ENABLED]
        if on:
            since = min(self._bus.latest(n).t for n in on)
            self._bus.wait_replies(on, since, self._confirm_wait())
        return [n for n in on if self._bus.latest(n).reply.error == can_mit.ErrorCode.ENABLED]

    def _reply_wait(self) -> float:
        return self.config.timing.reply_timeout_s

    def _confirm_wait(self) -> float:
        """How long a lifecycle step (connect, enable, disable) waits for its replies: not the loop's budget."""
        return max(self.config.timing.lost_after_s, self._reply_wait() * (1 + self.config.timing.retries))

    def _actuator(self, name: str) -> ActuatorConfig:
        for a in self.config.actuators:
            if a.name == name:
                return a
        raise RigvidError(f"{self.name}: no actuator {name!r}; actuators: {', '.join(self._names)}")

    def _label(self, name: str) -> str:
        a = self._actuator(name)
        return f"actuator {a.name} (CAN id 0x{a.can_id:02X}, {a.model.name})"

    # -- internals: gripper ------------------------------------------------------------------
    def _command_gripper(self, width: float, force: float | None = None) -> None:
        """MIT-mode actuators take no force limit: ``force`` is ignored (see :class:`CanGripper`)."""
        with self._lock:
            self._require_enabled()
            self._check_gripper_width(width)
            self._grip.goal_theta = self.config.gripper_map.horn(width)
            self._grip.goal_width = float(width)
            self._grip.command_t = time.monotonic()
            a = self.config.gripper
            try:  # now, loop or no loop; then it rides on every arm command
                self._bus.command(a, can_mit.Command(a.shaft(self._grip.goal_theta), 0.0, a.kp, a.kd, 0.0))
            except CanBusError as exc:
                self._trip(f"{self.gripper.name}: commanding the gripper failed: {exc}")

    def _gripper_state(self) -> GripperState:
        with self._lock:
            self._require_connected()
            if time.monotonic() - self._grip.t > 1.5 / self.control_rate_hz:
                self._refresh()
            g, grip = self.config.gripper_map, self._grip
            width = g.width(grip.theta)
            rate = g.metres_per_rad * grip.rate
            grasped = grasp_stalled(grip.goal_width, width, rate, grip.t - grip.command_t)
            return GripperState(width=width, grasped=grasped, force=abs(g.force(grip.torque)), t=grip.t)


@dataclass
class _GripState:
    theta: float = 0.0  # joint-side angle of the gripper actuator (rad)
    rate: float = 0.0
    torque: float = 0.0
    t: float = -np.inf
    goal_theta: float = 0.0
    goal_width: float | None = None
    command_t: float = -np.inf


class CanGripper(BusGripper):
    """The arm's gripper actuator: width in metres through the config's linear angle <-> width map.

    It shares the arm's bus and tick (its state comes from the arm's replies, read afresh when
    older than 1.5 control periods). MIT-mode actuators take no force limit: ``force`` is
    accepted and ignored (the config's kp bounds the squeeze); the reported force is the
    measured torque over the map's lever.
    """

    @property
    def width_range(self) -> tuple[float, float]:
        return 0.0, self._arm.config.gripper_map.width_max_m
