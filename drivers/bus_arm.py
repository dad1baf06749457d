"""What every arm on one bus of servo actuators shares: one lock, a latched fault, torque off on every exit.

:class:`BusArm` is the protocol-free half of such a driver (drivers/aloha.py on Dynamixel,
drivers/can_arm.py on MIT-mode CAN): the HAL lifecycle around the protocol's hooks, the checks
and bounds of a position command, and the fault latch. A subclass supplies the hooks:

* ``_open()``: open the bus and check every actuator (``connect`` has closed any old bus and
  cleared the latch first);
* ``_refresh()``: take a fresh state into ``_q``, ``_dq``, ``_t``;
* ``_command(goal)``: send a goal already checked and bounded by :meth:`BusArm._bounded_goal`;
* ``_hold()``: command the present position (after a ``_refresh``);
* ``_torque_off_all()``: torque off on every actuator, each one tried; the failures, named.

A fault (:meth:`BusArm._trip`) switches torque off on every actuator, latches the fault and
raises it from that call and every later one until ``connect()`` succeeds again. The words of
the messages are the subclass's: ``fault_type``, ``torque_off_words`` ("torque off",
"disable") and ``all_off_note`` ("torque is off on every motor").

:class:`BusGripper` is the gripper that shares such an arm's bus and tick, and
:func:`grasp_stalled` the grasp test both use.
"""
from __future__ import annotations

import threading
from typing import NoReturn

import numpy as np

from rigvid.drivers.description import RobotDescription
from rigvid.drivers.errors import RigvidError
from rigvid.drivers.hal import ArmState, GripperState, JointLimits

#: The jaws count as holding something when, this long after a command (s), they have stalled (m/s)
#: this far short of a closing goal (m).
GRASP_SETTLE_S = 0.25
GRASP_STALL_M_S = 0.005
GRASP_MARGIN_M = 0.003


def grasp_stalled(goal_width: float | None, width: float, rate: float, since_command_s: float) -> bool:
    """The jaws (at ``width`` m, moving at ``rate`` m/s) stalled short of a closing goal, settled after the command."""
    return bool(goal_width is not None and since_command_s > GRASP_SETTLE_S and goal_width < width - GRASP_MARGIN_M
                and abs(rate) < GRASP_STALL_M_S)


class BusArm:
    """The HAL lifecycle of an arm on one bus (see the module docstring). Thread-safe: one lock per arm.

    ``config`` must have ``max_step_rad``: the largest step between the present position and a
    goal, per joint (rad). ``stats`` (set by the subclass) counts ``reads``, ``limit_clipped``,
    ``step_capped`` and ``faults``.
    """

    fault_type: type[RigvidError] = RigvidError
    torque_off_words = "torque off"
    all_off_note = "torque is off on every actuator"

    def __init__(self, config, description: RobotDescription, name: str, dof: int, q_min: np.ndarray,
                 q_max: np.ndarray):
        self.config = config
        self.description = description
        self.name = name
        lim = description.limits
        self._limits = JointLimits(names=lim.names, q_min=np.maximum(lim.q_min, q_min),
                                   q_max=np.minimum(lim.q_max, q_max),
                                   v_max=lim.v_max.copy(), a_max=lim.a_max.copy(), j_max=lim.j_max.copy())
        self._lock = threading.RLock()
        self._bus = None
        self._enabled = False
        self._fault: RigvidError | None = None
        self._q, self._dq = np.zeros(dof), np.zeros(dof)
        self._t = -np.inf

    # -- HAL properties ----------------------------------------------------------------------
    @property
    def limits(self) -> JointLimits:
        return self._limits

    @property
    def control_rate_hz(self) -> float:
        return self.description.control_rate_hz

    @property
    def connected(self) -> bool:
        return self._bus is not None

    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def fault(self) -> RigvidError | None:
        """The latched fault, if any (cleared by a successful connect)."""
        return self._fault

    # -- lifecycle ---------------------------------------------------------------------------
    def connect(self) -> None:
        """Open, discover and check the bus (a reconnect starts over and clears the latched fault)."""
        with self._lock:
            self._close_bus()
            self._fault, self._enabled = None, False
            self._open()

    def disable(self) -> None:
        """Torque off on every actuator (each one tried); raises naming those that did not confirm."""
        with self._lock:
            self._enabled = False
            if not self.connected:
                return
            failures = self._torque_off_all()
            if failures:
                raise self.fault_type(f"{self.name}: {self.torque_off_words} not confirmed by {'; '.join(failures)}")

    def disconnect(self) -> None:
        """Torque off on every actuator, then close the bus (even if an actuator did not confirm)."""
        with self._lock:
            failures = self._torque_off_all() if self.connected else []
            self._enabled = False
            self._close_bus()
            if failures:
                raise self.fault_type(f"{self.name}: disconnected, but {self.torque_off_words} was not confirmed by "
                                      f"{'; '.join(failures)}")

    # -- every tick --------------------------------------------------------------------------
    def read_state(self) -> ArmState:
        with self._lock:
            self._require_connected()
            self._refresh()
            return ArmState(q=self._q.copy(), dq=self._dq.copy(), t=self._t)

    def write_position(self, q: np.ndarray) -> None:
        """Clip to the limits, cap the step from the present position, send the goal."""
        with self._lock:
            self._require_enabled()
            self._command(self._bounded_goal(q))

    def stop(self) -> None:
        """Hold: the goal := the present position just read."""
        with self._lock:
            self._require_connected()
            if not self._enabled:
                return
            self._refresh()
            self._hold()

    # -- hooks -------------------------------------------------------------------------------
    def _open(self) -> None:
        raise NotImplementedError

    def _refresh(self) -> None:
        raise NotImplementedError

    def _command(self, goal: np.ndarray) -> None:
        raise NotImplementedError

    def _hold(self) -> None:
        raise NotImplementedError

    def _torque_off_all(self) -> list[str]:
        raise NotImplementedError

    # -- internals ---------------------------------------------------------------------------
    def _bounded_goal(self, q: np.ndarray) -> np.ndarray:
        """``q`` (rad) checked, clipped to the limits, its step from the present position capped; counted."""
        q = np.asarray(q, dtype=float)
        if q.shape != self._q.shape or not np.all(np.isfinite(q)):
            raise RigvidError(f"{self.name}: command must be {self._q.size} finite joint angles, got {q.tolist()}")
        goal = np.clip(q, self._limits.q_min, self._limits.q_max)
        if np.any(goal != q):
            self.stats.limit_clipped += 1
        cap = self.config.max_step_rad
        if np.any(np.abs(goal - self._q) > cap):
            self.stats.step_capped += 1
            goal = self._q + np.clip(goal - self._q, -cap, cap)
        return goal

    def _not_confirmed(self, failures: list[str]) -> str:
        return f"{self.torque_off_words} NOT confirmed by {'; '.join(failures)}"

    def _trip(self, message: str) -> NoReturn:
        """Fault: torque off on every actuator, latch, raise."""
        failures = self._torque_off_all() if self.connected else []
        self._enabled = False
        note = self._not_confirmed(failures) if failures else self.all_off_note
        self._fault = self.fault_type(f"{message} ({note})")
        self.stats.faults += 1
        raise self._fault

    def _require_connected(self) -> None:
        if self._fault is not None:
            raise self._fault
        if not self.connected:
            raise RigvidError(f"{self.name}: not connected")

    def _require_enabled(self) -> None:
        self._require_connected()
        if not self._enabled:
            raise RigvidError(f"{self.name}: not enabled; call enable() before commanding")

    def _close_bus(self) -> None:
        if self._bus is not None:
            self._bus.close()
        self._bus = None

    def _check_gripper_width(self, width: float) -> None:
        lo, hi = self.gripper.width_range
        if not (np.isfinite(width) and lo <= width <= hi):
            raise RigvidError(f"{self.gripper.name}: width {width} m outside [{lo}, {hi}] m")


class BusGripper:
    """The gripper actuator of a :class:`BusArm`: it shares the arm's bus, lock and tick.

    The arm answers ``_command_gripper(width, force)`` and ``_gripper_state()``; the subclass
    gives ``width_range``.
    """

    def __init__(self, arm: BusArm):
        self._arm = arm
        self.name = f"{arm.name}:gripper"

    @property
    def width_range(self) -> tuple[float, float]:
        raise NotImplementedError

    def command_width(self, width: float, force: float | None = None) -> None:
        self._arm._command_gripper(width, force)

    def read_state(self) -> GripperState:
        return self._arm._gripper_state()
