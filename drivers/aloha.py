"""The ALOHA follower-arm driver: one Interbotix ViperX 300 6DOF (vx300s) and its gripper on one Dynamixel bus.

:class:`AlohaArm` implements the HAL's :class:`~rigvid.drivers.hal.Arm` and its :attr:`AlohaArm.gripper`
the :class:`~rigvid.drivers.hal.Gripper`, on ``dynamixel_sdk`` through :mod:`rigvid.drivers.aloha_bus`.
SI inside; ticks only at this edge, through the arm's calibration (drivers/aloha_calibration.py).

Motors (Interbotix ``vx300s.yaml`` commissioning; models as in LeRobot's ALOHA follower)::

    ID  motor            model       Drive Mode   Secondary ID   mode
    1   waist            XM540-W270  0            -              arm mode
    2   shoulder         XM540-W270  1 (reverse)  -              arm mode
    3   shoulder_shadow  XM540-W270  0            2              arm mode
    4   elbow            XM540-W270  1 (reverse)  -              arm mode
    5   elbow_shadow     XM540-W270  0            4              arm mode
    6   forearm_roll     XM540-W270  0            -              arm mode
    7   wrist_angle      XM540-W270  1 (reverse)  -              arm mode
    8   wrist_rotate     XM430-W350  0            -              arm mode
    9   gripper          XM430-W350  0            -              current-based position (5)

The arm mode is position (3, the motors' own position limits apply) or extended position (4).
The shadows are mounted mirrored to their primaries and follow them through Secondary ID: the
driver configures and checks them but never commands them (it writes their torque only to
switch it off).

Lifecycle:

* ``connect()``: open the port; ping all nine IDs and check model numbers; refuse a latched
  hardware error (Hardware Error Status, 70) in plain language; check the Baud Rate register;
  set, where they differ, Return Delay Time 0, Drive Mode, Operating Mode and Secondary ID
  (EEPROM: that motor's torque goes off first, as the firmware requires); no motion profile
  (goals are streamed); check the shadows read like their primaries; read a first state.
  Torque is otherwise left as found.
* ``enable()``: Goal Position := Present Position (never a stale goal), then torque on for the
  seven primaries (the shadows follow), checked on all nine.
* every tick: ``read_state()`` is ONE sync read of addresses 126..135 (present current,
  velocity, position) from the seven primaries, arm and gripper; ``write_position(q)`` clips to
  the limits, caps the step from the present position (``max_step_rad``, a second line of
  defence behind the safety supervisor) and sends ONE sync write of Goal Position (116) to the
  seven primaries, the gripper's latest goal included.
* ``stop()``: Goal := Present. ``disable()``: torque off on every motor. ``disconnect()``:
  disable, then close the port.

Faults: a status packet with the alert bit makes the driver read Hardware Error Status and
report it in plain language; missing status packets are retried (bounded, counted in
:attr:`AlohaArm.bus_stats`), and a state older than ``stale_after_s`` is a fault. On every
fault the driver turns torque off on every motor (each one is tried; failures are named in the
message), latches the fault and raises :class:`AlohaFault` from that call and every later one
until ``connect()`` succeeds again. The executive turns the exception into its FAULT state.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, fields

import numpy as np

from rigvid.drivers.aloha_bus import (
    BAUD_RATE_CODES,
    BusConnectionError,
    BusStats,
    DynamixelBus,
    DynamixelError,
    NoReplyError,
    SyncReply,
    describe_hardware_error,
    unpack_present,
)
from rigvid.drivers.aloha_calibration import ArmCalibration, default_calibration, load_calibration
from rigvid.drivers.bus_arm import BusArm, BusGripper, grasp_stalled
from rigvid.drivers.description import RobotDescription
from rigvid.drivers.descriptions.aloha import JOINTS, bimanual_base_poses, vx300s
from rigvid.drivers.errors import RigvidError
from rigvid.drivers.hal import GripperState, MonotonicClock, Robot, RobotWithClosers
from rigvid.drivers.units import dxl_amps_to_current_units, dxl_current_units_to_amps, dxl_velocity_units_to_rad_s

# ------------------------------------------------------------------------------ the hardware

ADDR_BAUD_RATE = 8  # EEPROM block 8..12: baud, return delay, drive mode, operating mode, secondary ID
ADDR_RETURN_DELAY = 9
ADDR_DRIVE_MODE = 10
ADDR_OPERATING_MODE = 11
ADDR_SECONDARY_ID = 12
ADDR_TORQUE_ENABLE = 64
ADDR_HARDWARE_ERROR = 70
ADDR_GOAL_CURRENT = 102
ADDR_PROFILE_ACCELERATION = 108  # + Profile Velocity at 112: one 8-byte block
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_CURRENT = 126  # present current (2), velocity (4), position (4)
ADDR_PRESENT_POSITION = 132
PRESENT_BLOCK_BYTES = 10

ARM_MODES = {"position": 3, "extended_position": 4}
CURRENT_BASED_POSITION = 5
DRIVE_MODE_REVERSE = 0x01
SECONDARY_ID_OFF = 255

MODEL_NAMES = {1120: "XM540-W270", 1020: "XM430-W350", 1030: "XM430-W210", 1130: "XM540-W150",
               1060: "XL430-W250", 1090: "2XL430-W250", 1200: "XC430-W150", 1070: "XC430-W240"}
XM540_W270, XM430_W350 = 1120, 1020
#: XM430-W350 torque constant at 12 V (stall torque / stall current), N m per A.
XM430_W350_NM_PER_A = 4.1 / 2.3
#: Largest Goal Current the XM430-W350 accepts (its Current Limit), register units.
XM430_W350_CURRENT_LIMIT = 1193


@dataclass(frozen=True)
class Motor:
    """One motor of the arm as commissioned."""

    id: int
    name: str
    joint: str  # an arm joint, or "gripper"
    model_number: int
    reverse: bool = False
    shadow_of: int | None = None

    @property
    def drive_mode(self) -> int:
        return DRIVE_MODE_REVERSE if self.reverse else 0


MOTORS = (
    Motor(1, "waist", "waist", XM540_W270),
    Motor(2, "shoulder", "shoulder", XM540_W270, reverse=True),
    Motor(3, "shoulder_shadow", "shoulder", XM540_W270, shadow_of=2),
    Motor(4, "elbow", "elbow", XM540_W270, reverse=True),
    Motor(5, "elbow_shadow", "elbow", XM540_W270, shadow_of=4),
    Motor(6, "forearm_roll", "forearm_roll", XM540_W270),
    Motor(7, "wrist_angle", "wrist_angle", XM540_W270, reverse=True),
    Motor(8, "wrist_rotate", "wrist_rotate", XM430_W350),
    Motor(9, "gripper", "gripper", XM430_W350),
)
MOTOR_NAMES = {m.id: m.name for m in MOTORS}
ALL_IDS = tuple(m.id for m in MOTORS)
SHADOWS = tuple(m for m in MOTORS if m.shadow_of is not None)
#: The commanded motors in joint order, then the gripper: the sync read and write address exactly these.
ARM_IDS = tuple(next(m.id for m in MOTORS if m.joint == j and m.shadow_of is None) for j in JOINTS)
GRIPPER_ID = 9
PRIMARY_IDS = ARM_IDS + (GRIPPER_ID,)


class AlohaFault(RigvidError):
    """The arm faulted (hardware error, lost bus, refused command); torque was switched off."""


REBOOT_HINT = (". A latched hardware error clears only when the motor reboots: fix the cause, then power-cycle the "
               "arm or connect once with clear_errors_on_connect=True")


# ------------------------------------------------------------------------------ configuration


@dataclass(frozen=True)
class AlohaConfig:
    """Options of one ALOHA arm (all SI; ticks never appear here)."""

    port: str
    baud: int = 1_000_000
    #: Joint calibration; default: the ViperX default (tick 2048 = 0 rad).
    calibration: ArmCalibration | None = None
    #: "position" (3: the motors' own position limits apply) or "extended_position" (4).
    arm_mode: str = "position"
    #: Largest step between the present position and a goal, per joint (rad).
    max_step_rad: float = 0.2
    #: Extra attempts after a missing or corrupt status packet.
    retries: int = 2
    #: A state older than this is a fault (s).
    stale_after_s: float = 0.1
    #: The USB adapter's latency timer (ms); default: read from sysfs, else the FTDI default 16.
    latency_timer_ms: float | None = None
    #: Grip force cap when a command gives none (N); default: the description's maximum.
    gripper_force_n: float | None = None
    #: A shadow may read this far from its primary (ticks) before connect refuses.
    shadow_tolerance_ticks: int = 40
    #: Every this many state reads, one shadow's Hardware Error Status is polled (shadows are not in the sync read).
    health_poll_reads: int = 25
    #: Reboot motors with a latched hardware error at connect (clears it) instead of refusing.
    clear_errors_on_connect: bool = False

    def __post_init__(self) -> None:
        if not self.port:
            raise RigvidError("the ALOHA driver needs a serial port (--port DEVICE, e.g. /dev/ttyUSB0 "
                              "or /dev/serial/by-id/usb-FTDI_...)")
        if self.arm_mode not in ARM_MODES:
            raise RigvidError(f"arm_mode {self.arm_mode!r}: use one of {', '.join(ARM_MODES)}")
        if not 0.0 < self.max_step_rad <= 1.0:
            raise RigvidError(f"max_step_rad {self.max_step_rad} outside (0, 1] rad")
        if self.retries < 0 or self.stale_after_s <= 0.0 or self.health_poll_reads < 1:
            raise RigvidError("retries must be >= 0, stale_after_s > 0 and health_poll_reads >= 1")


@dataclass
class DriverStats:
    """Counters of the driver's own decisions (bus traffic is in :class:`BusStats`)."""

    reads: int = 0
    stale_reads: int = 0
    limit_clipped: int = 0
    step_capped: int = 0
    health_polls: int = 0
    health_poll_failures: int = 0
    faults: int = 0


def default_arm_id(port: str) -> str:
    """An arm's id from its port: the device name (``/dev/serial/by-id/...`` names carry the adapter serial)."""
    return os.path.basename(port.rstrip("/")) or port


# ------------------------------------------------------------------------------ the arm


class AlohaArm(BusArm):
    """One vx300s follower arm on one bus (see the module docstring). Thread-safe: one lock per arm."""

    fault_type = AlohaFault
    torque_off_words = "torque off"
    all_off_note = "torque is off on every motor"

    def __init__(self, config: AlohaConfig, description: RobotDescription | None = None, name: str | None = None):
        self.calibration = config.calibration or default_calibration(default_arm_id(config.port))
        super().__init__(config, description or vx300s(), name or f"aloha:{self.calibration.arm_id}", len(JOINTS),
                         self.calibration.q_min, self.calibration.q_max)
        self.stats = DriverStats()
        self.bus_stats = BusStats()
        #: Notes from connect (configuration changed, slow USB latency timer, errors cleared).
        self.warnings: list[str] = []
        self._bus: DynamixelBus | None = None
        self._reader = self._writer = None
        n = len(JOINTS)
        self._ticks = np.zeros(n, dtype=np.int64)
        self._velocity_units = np.zeros(n, dtype=np.int64)
        self._currents = np.zeros(n + 1, dtype=np.int64)  # arm joints then gripper, register units
        self._gripper_ticks = 0
        self._gripper_velocity = 0
        self._goal = np.zeros(len(PRIMARY_IDS), dtype=np.int64)
        self._gripper_goal_width: float | None = None
        self._gripper_command_t = -np.inf
        self._gripper_force_n: float | None = None
        self._health_turn = 0
        self.gripper = AlohaGripper(self)

    @property
    def connected(self) -> bool:
        return self._bus is not None and self._bus.is_open

    # -- lifecycle (connect, disable, disconnect, read_state, write_position, stop: BusArm) --
    def _open(self) -> None:
        """Open, discover, check and configure the bus; see the module doc."""
        cfg = self.config
        bus = DynamixelBus(cfg.port, cfg.baud, MOTOR_NAMES, retries=cfg.retries,
                           latency_timer_ms=cfg.latency_timer_ms, stats=self.bus_stats)
        bus.open()
        done = False
        try:
            self.warnings = list(bus.warnings)
            self._discover(bus)
            self._check_hardware_errors(bus, clear=cfg.clear_errors_on_connect)
            self._configure(bus)
            self._check_shadows(bus)
            self._bus = bus
            self._reader = bus.sync_reader(PRIMARY_IDS, ADDR_PRESENT_CURRENT, PRESENT_BLOCK_BYTES)
            self._writer = bus.sync_writer(PRIMARY_IDS, ADDR_GOAL_POSITION, 4)
            self._apply(self._reader.read())
            done = True
        finally:
            if not done:
                self._bus = None
                bus.close()

    def enable(self) -> None:
        """Goal := present position, then torque on (shadows follow), checked on every motor."""
        with self._lock:
            self._require_connected()
            bus = self._bus
            try:
                errors = self._latched_errors(bus, ALL_IDS)
                if errors:
                    self._trip(self._hardware_error_text(errors) + REBOOT_HINT)
                self._apply(self._reader.read())  # a fresh present position: never a stale goal
                self._goal[: len(ARM_IDS)] = self._ticks
                self._goal[-1] = self._gripper_ticks
                self._writer.write(self._goal)
                self._gripper_goal_width = None
                self._write_grip_force(self._default_force())
                for motor_id in PRIMARY_IDS:
                    bus.write(motor_id, ADDR_TORQUE_ENABLE, 1, 1)
                for motor in MOTORS:
                    on, _ = bus.read(motor.id, ADDR_TORQUE_ENABLE, 1)
                    if on != 1:
                        via = f" (it takes torque from motor {motor.shadow_of} through Secondary ID)" if motor.shadow_of else ""
                        self._trip(f"{self.name}: {bus.label(motor.id)} did not switch its torque on{via}")
            except DynamixelError as exc:
                self._trip(f"{self.name}: enabling failed: {exc}")
            self._enabled = True

    # -- every tick (read_state: one sync read of present current/velocity/position, arm and gripper) --
    def _command(self, goal: np.ndarray) -> None:
        """One sync write of Goal Position."""
        self._goal[: len(ARM_IDS)] = self.calibration.ticks(goal)
        self._send_goal()

    def _hold(self) -> None:
        """Goal Position := the present position just read (the gripper keeps its goal)."""
        self._goal[: len(ARM_IDS)] = self._ticks
        self._send_goal()

    # -- extras ------------------------------------------------------------------------------
    def present_ticks(self) -> np.ndarray:
        """A fresh reading of the arm joints' Present Position registers (signed ticks, joint order)."""
        with self._lock:
            self._require_connected()
            self._apply(self._reader.read())
            return self._ticks.copy()

    @property
    def currents_a(self) -> np.ndarray:
        """Present current of the arm joints' primaries and the gripper (A), from the last read."""
        return dxl_current_units_to_amps(self._currents.astype(float))

    # -- internals: connect ------------------------------------------------------------------
    def _discover(self, bus: DynamixelBus) -> None:
        found = {m.id: bus.ping(m.id) for m in MOTORS}
        missing = [m for m in MOTORS if found[m.id] is None]
        port = self.config.port
        if len(missing) == len(MOTORS):
            raise BusConnectionError(
                f"no Dynamixel motor answered on {port} at {self.config.baud} bps: check that the arm is powered "
                "(12 V), the baud rate (the vx300s motors are commissioned at 1000000 bps) and that this is the "
                "arm's U2D2 adapter")
        if missing:
            raise BusConnectionError(
                f"{', '.join(bus.label(m.id) for m in missing)} did not answer on {port}: check the daisy-chain "
                "cables and that every motor has its ID (Dynamixel Wizard)")
        wrong = [(m, found[m.id]) for m in MOTORS if found[m.id] != m.model_number]
        if wrong:
            raise BusConnectionError("; ".join(
                f"{bus.label(m.id)} is a {MODEL_NAMES.get(model, 'motor')} (model {model}), expected a "
                f"{MODEL_NAMES[m.model_number]} (model {m.model_number})" for m, model in wrong)
                + f" on {port}: is this a ViperX 300 6DOF follower arm?")

    def _latched_errors(self, bus: DynamixelBus, ids) -> dict[int, int]:
        errors = {}
        for motor_id in ids:
            bits, _ = bus.read(motor_id, ADDR_HARDWARE_ERROR, 1)
            if bits:
                errors[motor_id] = bits
        return errors

    def _check_hardware_errors(self, bus: DynamixelBus, clear: bool) -> None:
        errors = self._latched_errors(bus, ALL_IDS)
        if not errors:
            return
        if not clear:
            failures = self._torque_off_all(bus)
            note = f" ({self._not_confirmed(failures)})" if failures else ""
            raise AlohaFault(self._hardware_error_text(errors, bus) + REBOOT_HINT + note)
        for motor_id, bits in errors.items():
            bus.reboot(motor_id)
            self.warnings.append(f"{bus.label(motor_id)}: rebooted to clear {describe_hardware_error(bits)}")
        time.sleep(0.05)  # the firmware restarts
        still = self._latched_errors(bus, errors)
        if still:
            raise AlohaFault(self._hardware_error_text(still, bus) + " (still latched after a reboot)")

    def _wanted_mode(self, motor: Motor) -> int:
        return CURRENT_BASED_POSITION if motor.joint == "gripper" else ARM_MODES[self.config.arm_mode]

    def _configure(self, bus: DynamixelBus) -> None:
        for motor in MOTORS:
            block, _ = bus.read_block(motor.id, ADDR_BAUD_RATE, 5)
            baud_code, delay, drive, mode, secondary = block
            motor_baud = BAUD_RATE_CODES.get(baud_code)
            if motor_baud != self.config.baud:
                raise BusConnectionError(
                    f"{bus.label(motor.id)} is set to {motor_baud or 'an unknown rate'} bps (Baud Rate register "
                    f"{baud_code}) but the port runs at {self.config.baud} bps: pass baud={motor_baud} or "
                    "re-commission the motors")
            wanted_secondary = motor.shadow_of if motor.shadow_of is not None else SECONDARY_ID_OFF
            secondary_ok = secondary == wanted_secondary or (motor.shadow_of is None and secondary > 252)
            changes = [(address, value) for address, value, ok in (
                (ADDR_RETURN_DELAY, 0, delay == 0),
                (ADDR_DRIVE_MODE, motor.drive_mode, drive == motor.drive_mode),
                (ADDR_OPERATING_MODE, self._wanted_mode(motor), mode == self._wanted_mode(motor)),
                (ADDR_SECONDARY_ID, wanted_secondary, secondary_ok),
            ) if not ok]
            if not changes:
                continue
            torque, _ = bus.read(motor.id, ADDR_TORQUE_ENABLE, 1)
            if torque:
                bus.write(motor.id, ADDR_TORQUE_ENABLE, 1, 0)  # EEPROM is writable only with torque off
                self.warnings.append(f"{bus.label(motor.id)}: torque switched off to update its configuration")
            for address, value in changes:
                bus.write(motor.id, address, 1, value)
            self.warnings.append(f"{bus.label(motor.id)}: configured " + ", ".join(
                f"{_REGISTER_NAMES[address]}={value}" for address, value in changes))
        bus.sync_writer(PRIMARY_IDS, ADDR_PROFILE_ACCELERATION, 8).write([0] * len(PRIMARY_IDS))  # no profile

    def _check_shadows(self, bus: DynamixelBus) -> None:
        for shadow in SHADOWS:
            mine, _ = bus.read(shadow.id, ADDR_PRESENT_POSITION, 4, signed=True)
            theirs, _ = bus.read(shadow.shadow_of, ADDR_PRESENT_POSITION, 4, signed=True)
            if abs(mine - theirs) > self.config.shadow_tolerance_ticks:
                raise BusConnectionError(
                    f"{bus.label(shadow.id)} reads {mine} ticks but its primary {bus.label(shadow.shadow_of)} "
                    f"reads {theirs}: check the horn mounting and Drive Mode of both")

    # -- internals: state --------------------------------------------------------------------
    def _apply(self, reply: SyncReply) -> None:
        """Decode one sync read (the alert bit faults first)."""
        alerts = reply.alerts()
        if alerts:
            self._trip(self._hardware_error_text(self._alert_bits(alerts) or {a: -1 for a in alerts}) + REBOOT_HINT)
        for i, motor_id in enumerate(ARM_IDS):
            self._currents[i], self._velocity_units[i], self._ticks[i] = unpack_present(reply.data[motor_id])
        self._q[:] = self.calibration.angles(self._ticks)
        self._dq[:] = self.calibration.rates(self._velocity_units)
        current, self._gripper_velocity, self._gripper_ticks = unpack_present(reply.data[GRIPPER_ID])
        self._currents[-1] = current
        self._t = time.monotonic()
        self.stats.reads += 1

    def _refresh(self) -> None:
        """Read the state; a missing reply keeps the last one until it is older than ``stale_after_s``."""
        try:
            reply = self._reader.read()
        except NoReplyError as exc:
            self.stats.stale_reads += 1
            age = time.monotonic() - self._t
            if age > self.config.stale_after_s:
                self._trip(f"{self.name}: no fresh state for {age * 1e3:.0f} ms (bound "
                           f"{self.config.stale_after_s * 1e3:.0f} ms): {exc}; check that motor's cable and power")
            return
        self._apply(reply)
        if self.stats.reads % self.config.health_poll_reads == 0:
            self._poll_shadow()

    def _poll_shadow(self) -> None:
        """Shadows answer no sync read: poll one's Hardware Error Status now and then."""
        shadow = SHADOWS[self._health_turn % len(SHADOWS)]
        self._health_turn += 1
        self.stats.health_polls += 1
        try:
            bits, _ = self._bus.read(shadow.id, ADDR_HARDWARE_ERROR, 1)
        except DynamixelError:
            self.stats.health_poll_failures += 1
            return
        if bits:
            self._trip(self._hardware_error_text({shadow.id: bits}) + REBOOT_HINT)

    def _alert_bits(self, ids) -> dict[int, int]:
        """Hardware Error Status of each alerting motor and its shadow (-1 where it cannot be read)."""
        bits = {}
        for motor_id in ids:
            for m in MOTORS:
                if m.id == motor_id or m.shadow_of == motor_id:
                    try:
                        bits[m.id] = self._bus.read(m.id, ADDR_HARDWARE_ERROR, 1)[0]
                    except DynamixelError:
                        bits[m.id] = -1
        return {k: v for k, v in bits.items() if v != 0}

    def _hardware_error_text(self, errors: dict[int, int], bus: DynamixelBus | None = None) -> str:
        bus = bus or self._bus
        parts = [
            f"{bus.label(motor_id)} signalled a hardware error but its Hardware Error Status could not be read"
            if bits < 0 else f"{bus.label(motor_id)}: {describe_hardware_error(bits)}"
            for motor_id, bits in errors.items()
        ]
        return f"{self.name}: hardware error: " + "; ".join(parts)

    # -- internals: commands and faults ------------------------------------------------------
    def _send_goal(self) -> None:
        try:
            self._writer.write(self._goal)
        except DynamixelError as exc:
            self._trip(f"{self.name}: commanding the arm failed: {exc}")

    def _torque_off_all(self, bus: DynamixelBus | None = None) -> list[str]:
        """Torque off on every motor: one sync write to all, then each one confirmed; failures named."""
        bus = bus or self._bus
        try:
            bus.sync_writer(ALL_IDS, ADDR_TORQUE_ENABLE, 1).write([0] * len(ALL_IDS))
        except DynamixelError:
            pass  # the confirmed writes below name each motor that does not answer
        failures = []
        for motor in MOTORS:
            try:
                bus.write(motor.id, ADDR_TORQUE_ENABLE, 1, 0)
            except DynamixelError as exc:
                failures.append(f"{bus.label(motor.id)} ({exc})")
        return failures

    def _close_bus(self) -> None:
        super()._close_bus()
        self._reader = self._writer = None

    # -- internals: gripper ------------------------------------------------------------------
    def _default_force(self) -> float:
        return self.config.gripper_force_n or self.description.gripper.max_force

    def _write_grip_force(self, force_n: float) -> None:
        torque = self.calibration.gripper.horn_torque(force_n)
        units = int(np.clip(dxl_amps_to_current_units(torque / XM430_W350_NM_PER_A), 1, XM430_W350_CURRENT_LIMIT))
        self._bus.write(GRIPPER_ID, ADDR_GOAL_CURRENT, 2, units)
        self._gripper_force_n = force_n

    def _command_gripper(self, width: float, force: float | None) -> None:
        with self._lock:
            self._require_enabled()
            self._check_gripper_width(width)
            max_force = self.description.gripper.max_force
            f = self._default_force() if force is None else float(np.clip(force, 0.0, max_force))
            self._goal[-1] = self.calibration.gripper.horn_ticks(width)
            self._gripper_goal_width = float(width)
            self._gripper_command_t = time.monotonic()
            try:
                if f != self._gripper_force_n:
                    self._write_grip_force(f)
                self._bus.write(GRIPPER_ID, ADDR_GOAL_POSITION, 4, int(self._goal[-1]))  # now, loop or no loop
            except DynamixelError as exc:
                self._trip(f"{self.gripper.name}: commanding the gripper failed: {exc}")

    def _gripper_state(self) -> GripperState:
        with self._lock:
            self._require_connected()
            if time.monotonic() - self._t > 1.5 / self.control_rate_hz:
                self._refresh()
            g = self.calibration.gripper
            width = g.width_of_ticks(self._gripper_ticks)
            rate = g.metres_per_rad * dxl_velocity_units_to_rad_s(float(self._gripper_velocity))
            torque = dxl_current_units_to_amps(float(self._currents[-1])) * XM430_W350_NM_PER_A
            grasped = grasp_stalled(self._gripper_goal_width, width, rate, self._t - self._gripper_command_t)
            return GripperState(width=width, grasped=grasped, force=abs(g.force(torque)), t=self._t)


_REGISTER_NAMES = {ADDR_RETURN_DELAY: "Return Delay Time", ADDR_DRIVE_MODE: "Drive Mode",
                   ADDR_OPERATING_MODE: "Operating Mode", ADDR_SECONDARY_ID: "Secondary ID"}


class AlohaGripper(BusGripper):
    """The arm's gripper (motor 9, current-based position): width in metres, force cap in newtons.

    It shares the arm's bus and tick: its state comes from the arm's sync read (read afresh when
    that is older than 1.5 control periods), and a command is written at once and then rides on
    the arm's sync write every tick. ``grasped``: the jaws stalled short of a closing goal.
    """

    @property
    def width_range(self) -> tuple[float, float]:
        g = self._arm.description.gripper
        return g.width_min, min(g.width_max, self._arm.calibration.gripper.width_max_m)


# ------------------------------------------------------------------------------ robots


_OPTION_NAMES = tuple(f.name for f in fields(AlohaConfig) if f.name not in ("port", "baud", "calibration"))


def aloha_config(port: str | None, baud: int, calibration: ArmCalibration, options: dict) -> AlohaConfig:
    """An :class:`AlohaConfig` from registry options; unknown option names are refused by name."""
    unknown = sorted(set(options) - set(_OPTION_NAMES))
    if unknown:
        raise RigvidError(f"unknown ALOHA option(s) {', '.join(unknown)}; known: port, baud, calibration, "
                          + ", ".join(_OPTION_NAMES))
    return AlohaConfig(port=port or "", baud=int(baud), calibration=calibration, **options)


def arm_calibration(calibration: str | ArmCalibration | None, arm_id: str | None, port: str | None) -> ArmCalibration:
    """The calibration to use: a file (``arm_id`` picks the entry), an object, or the ViperX default."""
    if isinstance(calibration, ArmCalibration):
        return calibration
    if calibration is None:
        return default_calibration(arm_id or default_arm_id(port or "aloha"))
    return load_calibration(calibration, arm_id)


def aloha_descriptions() -> dict:
    return {"arm": vx300s()}


def aloha_bimanual_descriptions() -> dict:
    return {"left": vx300s(), "right": vx300s()}


def aloha(port: str | None = None, calibration: str | None = None, baud: int = 1_000_000,
          arm_id: str | None = None, **options) -> Robot:
    """Registry ``aloha``: one follower arm on ``port``; ``calibration`` a file (entry ``arm_id``, or its only one)."""
    cal = arm_calibration(calibration, arm_id, port)
    arm = AlohaArm(aloha_config(port, baud, cal, options))
    return RobotWithClosers(
        name="aloha", arms={"arm": arm}, grippers={"arm": arm.gripper}, cameras={}, clock=MonotonicClock(),
        descriptions={"arm": arm.description}, T_world_base={"arm": np.eye(4)},
    )


def aloha_bimanual(port_left: str | None = None, port_right: str | None = None, calibration: str | None = None,
                   baud: int = 1_000_000, **options) -> Robot:
    """Registry ``aloha-bimanual``: arms ``left`` and ``right`` on two ports; ``calibration`` holds entries left/right."""
    if not port_left or not port_right:
        raise RigvidError("aloha-bimanual needs both serial ports: --port-left DEVICE --port-right DEVICE")
    if os.path.realpath(port_left) == os.path.realpath(port_right):
        raise RigvidError(f"aloha-bimanual: the left and right arms are on the same port {port_left}")
    arms = {}
    for key, port in (("left", port_left), ("right", port_right)):
        cal = arm_calibration(calibration, key, port)
        arms[key] = AlohaArm(aloha_config(port, baud, cal, options), name=f"aloha:{key}")
    return RobotWithClosers(
        name="aloha-bimanual", arms=arms, grippers={k: a.gripper for k, a in arms.items()}, cameras={},
        clock=MonotonicClock(), descriptions={k: a.description for k, a in arms.items()},
        T_world_base=bimanual_base_poses(),
    )
