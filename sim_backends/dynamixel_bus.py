"""An emulated Dynamixel X-series bus on a pseudo-terminal, so real drivers run in CI.

The emulator opens a pty pair, serves Dynamixel Protocol 2.0 on the master side in a
background thread and exposes the slave side as :attr:`DynamixelBusEmulator.device_path`,
which the vendor client (``dynamixel_sdk.PortHandler``, i.e. pyserial) opens like a USB
serial adapter. Behind the protocol sit:

- :class:`EmulatedMotor`: one X-series motor, a byte-accurate little-endian control table
  (EEPROM 0-63, RAM 64-147) with the firmware's semantics for the registers a driver uses.
- :class:`MotorPlant`: the mechanics the motors drive, addressed by joint name so several
  motors (a primary and its shadow) can share one joint. :class:`RateLimitedPlant` is the
  built-in test plant; the MuJoCo stand-in can implement the same protocol.
- :class:`FaultSpec`: injectable faults (dropped / corrupted status packets, latency,
  hardware-error bits, overload), parsed from a compact spec string.

Units: SI inside (rad, rad/s, N·m, A, s). Dynamixel units appear only in the control table
and are converted by the named functions below (4096 ticks/rev with 2048 at 0 rad,
0.229 rev/min per velocity unit, 2.69 mA per current unit).

Joint ↔ register mapping for a motor with Drive Mode reverse bit ``r`` (direction
``d = -1 if r else +1``), homing offset ``h`` and a fixed mounting sign ``m``::

    shaft angle      θ = m · q                           (q: joint angle of the plant)
    Present Position P = 2048 + d · θ · 4096 / 2π + h     (+ whole turns kept by the encoder)

``m`` is the direction implied by the Drive Mode the motor was *configured* with, i.e. the
motor is mounted so that, as configured, ``q = (P − 2048 − h) · 2π / 4096``. Flipping the
reverse bit later mirrors the readings, as on a real arm. This is why the vx300s shadow
motors (Drive Mode 0, mounted mirrored to their Drive Mode 1 primaries) read the same
positions as their primaries.
"""
from __future__ import annotations

import argparse
import errno
import math
import os
import random
import select
import signal
import sys
import threading
import time
import tty
from dataclasses import dataclass, field, replace
from enum import Enum
from types import MappingProxyType
from typing import Callable, Mapping, Protocol, Sequence, runtime_checkable

from rigvid.drivers.errors import ValidationError
from rigvid.drivers.units import (
    DXL_AMPS_PER_CURRENT_UNIT as AMPS_PER_CURRENT_UNIT,
    DXL_CENTRE_TICK as CENTRE_TICK,
    DXL_RPM_PER_VELOCITY_UNIT as RPM_PER_VELOCITY_UNIT,
    DXL_TICKS_PER_REVOLUTION as TICKS_PER_REVOLUTION,
    dxl_amps_to_current_units as amps_to_current_units,
    dxl_current_units_to_amps as current_units_to_amps,
    dxl_position_ticks_to_rad as position_ticks_to_rad,
    dxl_rad_s_to_velocity_units as rad_s_to_velocity_units,
    dxl_rad_to_position_ticks as rad_to_position_ticks,
    dxl_rad_to_ticks as rad_to_ticks,
    dxl_ticks_to_rad as ticks_to_rad,
    dxl_velocity_units_to_rad_s as velocity_units_to_rad_s,
)
from rigvid.sim_backends import dynamixel_protocol as proto
from rigvid.sim_backends.dynamixel_protocol import (
    BROADCAST_ID,
    CrcMismatch,
    ErrorCode,
    FactoryResetOption,
    Instruction,
    Packet,
    PacketParser,
)
from rigvid.sim_backends.fault_spec import fault_float, fault_fraction, fault_int, fault_items

# =========================================================================== units
# Position, velocity and current conversions are the drivers' own (drivers/units.py, imported
# above under their historical names here), so the emulator and the real driver cannot disagree
# about a register's meaning.

SECONDS_PER_RETURN_DELAY_UNIT = 2e-6
RPM_PER_MINUTE_PER_ACCELERATION_UNIT = 214.577
SECONDS_PER_WATCHDOG_UNIT = 0.020
EXTENDED_POSITION_LIMIT_TICKS = 1_048_575


def acceleration_units_to_rad_s2(units: float) -> float:
    """Angular acceleration of a Profile Acceleration value (214.577 rev/min² per unit)."""
    return units * RPM_PER_MINUTE_PER_ACCELERATION_UNIT * 2.0 * math.pi / 3600.0


def return_delay_units_to_s(units: int) -> float:
    """Return Delay Time register value in seconds (2 µs per unit)."""
    return units * SECONDS_PER_RETURN_DELAY_UNIT


# =========================================================================== motor models


@dataclass(frozen=True)
class MotorModel:
    """Per-model constants of an X-series motor (datasheet values at 12 V)."""

    name: str
    model_number: int
    current_limit_max: int
    default_velocity_limit: int
    torque_constant_nm_per_a: float
    firmware_version: int = 48


XM540_W270 = MotorModel(
    name="XM540-W270",
    model_number=1120,
    current_limit_max=2047,
    default_velocity_limit=128,
    torque_constant_nm_per_a=10.6 / 4.4,  # stall torque / stall current at 12 V
)
XM430_W350 = MotorModel(
    name="XM430-W350",
    model_number=1020,
    current_limit_max=1193,
    default_velocity_limit=200,
    torque_constant_nm_per_a=4.1 / 2.3,
)
MOTOR_MODELS: Mapping[str, MotorModel] = MappingProxyType(
    {model.name: model for model in (XM540_W270, XM430_W350)}
)


class HardwareError:
    """Bits of Hardware Error Status (70) and Shutdown (63)."""

    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20
    ALL = INPUT_VOLTAGE | OVERHEATING | MOTOR_ENCODER | ELECTRICAL_SHOCK | OVERLOAD


class OperatingMode:
    """Values of Operating Mode (11)."""

    CURRENT = 0
    VELOCITY = 1
    POSITION = 3
    EXTENDED_POSITION = 4
    CURRENT_BASED_POSITION = 5
    PWM = 16
    ALL = frozenset((CURRENT, VELOCITY, POSITION, EXTENDED_POSITION, CURRENT_BASED_POSITION, PWM))


class DriveMode:
    """Bits of Drive Mode (10)."""

    REVERSE = 0x01
    DUAL_SLAVE = 0x02
    TIME_BASED_PROFILE = 0x04
    TORQUE_ON_BY_GOAL_UPDATE = 0x08
    ALL = REVERSE | DUAL_SLAVE | TIME_BASED_PROFILE | TORQUE_ON_BY_GOAL_UPDATE


# =========================================================================== control table

EEPROM_END = 64
"""First RAM address; addresses below are EEPROM, writable only with torque off."""

CONTROL_TABLE_SIZE = 148
"""Bytes of the emulated table (through Backup Ready, 147); indirect addresses are not emulated."""

DYNAMIC_LIMIT = "dynamic"
"""Marker for a range that depends on other registers (checked by the motor)."""


@dataclass(frozen=True)
class Register:
    """One control-table item: ``size`` little-endian bytes at ``address``."""

    name: str
    address: int
    size: int
    writable: bool
    signed: bool = False
    default: int = 0
    minimum: int | None = None
    maximum: int | None = None

    @property
    def in_eeprom(self) -> bool:
        """True for items of the EEPROM area."""
        return self.address < EEPROM_END

    @property
    def end(self) -> int:
        """One past the last byte."""
        return self.address + self.size


def x_series_registers(model: MotorModel) -> tuple[Register, ...]:
    """The emulated X-series control table of ``model`` (e-manual order)."""
    R = Register
    return (
        R("model_number", 0, 2, False, default=model.model_number),
        R("model_information", 2, 4, False),
        R("firmware_version", 6, 1, False, default=model.firmware_version),
        R("id", 7, 1, True, default=1, minimum=0, maximum=252),
        R("baud_rate", 8, 1, True, default=1, minimum=0, maximum=7),
        R("return_delay_time", 9, 1, True, default=250, minimum=0, maximum=254),
        R("drive_mode", 10, 1, True, default=0, minimum=0, maximum=DriveMode.ALL),
        R("operating_mode", 11, 1, True, default=OperatingMode.POSITION, minimum=0, maximum=16),
        R("secondary_id", 12, 1, True, default=255, minimum=0, maximum=255),
        R("protocol_type", 13, 1, True, default=2, minimum=1, maximum=2),
        R("homing_offset", 20, 4, True, signed=True, minimum=-1_044_479, maximum=1_044_479),
        R("moving_threshold", 24, 4, True, default=10, minimum=0, maximum=1023),
        R("temperature_limit", 31, 1, True, default=80, minimum=0, maximum=100),
        R("max_voltage_limit", 32, 2, True, default=160, minimum=95, maximum=160),
        R("min_voltage_limit", 34, 2, True, default=95, minimum=95, maximum=160),
        R("pwm_limit", 36, 2, True, default=885, minimum=0, maximum=885),
        R("current_limit", 38, 2, True, default=model.current_limit_max, minimum=0,
          maximum=model.current_limit_max),
        R("velocity_limit", 44, 4, True, default=model.default_velocity_limit, minimum=0,
          maximum=1023),
        R("max_position_limit", 48, 4, True, default=4095, minimum=0, maximum=4095),
        R("min_position_limit", 52, 4, True, default=0, minimum=0, maximum=4095),
        R("startup_configuration", 60, 1, True, default=0, minimum=0, maximum=3),
        R("shutdown", 63, 1, True, default=0x34, minimum=0, maximum=HardwareError.ALL),
        R("torque_enable", 64, 1, True, default=0, minimum=0, maximum=1),
        R("led", 65, 1, True, default=0, minimum=0, maximum=1),
        R("status_return_level", 68, 1, True, default=2, minimum=0, maximum=2),
        R("registered_instruction", 69, 1, False),
        R("hardware_error_status", 70, 1, False),
        R("velocity_i_gain", 76, 2, True, default=1920, minimum=0, maximum=16383),
        R("velocity_p_gain", 78, 2, True, default=100, minimum=0, maximum=16383),
        R("position_d_gain", 80, 2, True, default=0, minimum=0, maximum=16383),
        R("position_i_gain", 82, 2, True, default=0, minimum=0, maximum=16383),
        R("position_p_gain", 84, 2, True, default=800, minimum=0, maximum=16383),
        R("feedforward_2nd_gain", 88, 2, True, default=0, minimum=0, maximum=16383),
        R("feedforward_1st_gain", 90, 2, True, default=0, minimum=0, maximum=16383),
        R("bus_watchdog", 98, 1, True, signed=True, default=0, minimum=0, maximum=127),
        R("goal_pwm", 100, 2, True, signed=True, default=885),
        R("goal_current", 102, 2, True, signed=True, default=model.current_limit_max),
        R("goal_velocity", 104, 4, True, signed=True, default=0),
        R("profile_acceleration", 108, 4, True, default=0, minimum=0, maximum=32767),
        R("profile_velocity", 112, 4, True, default=0, minimum=0, maximum=32767),
        R("goal_position", 116, 4, True, signed=True),
        R("realtime_tick", 120, 2, False),
        R("moving", 122, 1, False),
        R("moving_status", 123, 1, False),
        R("present_pwm", 124, 2, False, signed=True),
        R("present_current", 126, 2, False, signed=True),
        R("present_velocity", 128, 4, False, signed=True),
        R("present_position", 132, 4, False, signed=True),
        R("velocity_trajectory", 136, 4, False, signed=True),
        R("position_trajectory", 140, 4, False, signed=True),
        R("present_input_voltage", 144, 2, False, default=120),
        R("present_temperature", 146, 1, False, default=40),
        R("backup_ready", 147, 1, False),
    )


def _encode_value(register: Register, value: int) -> bytes:
    return int(value).to_bytes(register.size, "little", signed=register.signed)


def _decode_value(register: Register, raw: bytes | bytearray | memoryview) -> int:
    return int.from_bytes(raw, "little", signed=register.signed)


def _saturate(register: Register, value: int) -> int:
    """Clamp ``value`` to what the register's storage can hold."""
    bits = 8 * register.size
    low, high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if register.signed else (0, (1 << bits) - 1)
    return max(low, min(high, int(value)))


class ControlTable:
    """Byte storage of one motor's control table with named, typed access."""

    def __init__(self, registers: Sequence[Register], size: int = CONTROL_TABLE_SIZE) -> None:
        self.size = size
        self._registers = tuple(registers)
        self._by_name = {register.name: register for register in self._registers}
        self._owner: list[Register | None] = [None] * size
        for register in self._registers:
            for address in range(register.address, register.end):
                self._owner[address] = register
        self._bytes = bytearray(size)

    @property
    def registers(self) -> tuple[Register, ...]:
        """All items, in address order."""
        return self._registers

    def register(self, name: str) -> Register:
        """The item called ``name``."""
        try:
            return self._by_name[name]
        except KeyError:
            raise ValidationError(f"unknown control-table item {name!r}") from None

    def get(self, name: str) -> int:
        """Decoded value of item ``name``."""
        register = self.register(name)
        return _decode_value(register, self._bytes[register.address : register.end])

    def set(self, name: str, value: int) -> None:
        """Store ``value`` (saturated to the item's width) without any access check."""
        register = self.register(name)
        self._bytes[register.address : register.end] = _encode_value(register, _saturate(register, value))

    def read(self, address: int, length: int) -> bytes:
        """Raw bytes; undefined (reserved) bytes read as zero."""
        return bytes(self._bytes[address : address + length])

    def snapshot(self) -> bytearray:
        """Copy of the raw bytes."""
        return bytearray(self._bytes)

    def restore(self, raw: bytearray) -> None:
        """Replace the raw bytes with ``raw`` (from :meth:`snapshot`)."""
        self._bytes[:] = raw

    def store(self, address: int, data: bytes) -> None:
        """Write raw bytes without any check."""
        self._bytes[address : address + len(data)] = data

    def covered(self, address: int, length: int) -> tuple[list[Register], bool, bool]:
        """Items touched by a byte range, whether an undefined byte is touched, and whether
        an item is only partly covered."""
        touched: list[Register] = []
        undefined = partial = False
        for offset in range(address, address + length):
            owner = self._owner[offset]
            if owner is None:
                undefined = True
            elif not touched or touched[-1] is not owner:
                touched.append(owner)
        for register in touched:
            if register.address < address or register.end > address + length:
                partial = True
        return touched, undefined, partial

    def load_defaults(self, *, eeprom: bool, ram: bool, keep: Sequence[str] = ()) -> None:
        """Reset the chosen areas to their defaults, keeping the items named in ``keep``."""
        for register in self._registers:
            if register.name in keep or (register.in_eeprom and not eeprom) or (not register.in_eeprom and not ram):
                continue
            self.set(register.name, register.default)


# =========================================================================== plant


class ControlMode(Enum):
    """What a joint is asked to track."""

    POSITION = "position"
    VELOCITY = "velocity"
    CURRENT = "current"


@dataclass(frozen=True)
class JointGoal:
    """A joint command in SI units, as the commanding motor's registers define it."""

    mode: ControlMode
    position_rad: float = 0.0
    velocity_rad_s: float = 0.0
    effort_nm: float = 0.0
    max_velocity_rad_s: float = math.inf
    max_acceleration_rad_s2: float = math.inf
    effort_limit_nm: float = math.inf


@dataclass(frozen=True)
class JointState:
    """Measured joint state in SI units."""

    position_rad: float
    velocity_rad_s: float = 0.0
    effort_nm: float = 0.0


@runtime_checkable
class MotorPlant(Protocol):
    """The mechanics behind the motors, addressed by joint name.

    Several motors may drive one joint (a primary and its shadows); the emulator decides which
    motor commands the joint and calls :meth:`set_goal` / :meth:`set_torque` with joint-frame
    SI values. :meth:`step` is called by the emulator's thread unless the emulator was built
    with ``step_plant=False`` (then the plant's owner steps it and must make the plant safe to
    use from two threads).
    """

    def joint_names(self) -> Sequence[str]:
        """Joints this plant simulates."""
        ...

    def set_goal(self, joint: str, goal: JointGoal) -> None:
        """Set what ``joint`` tracks while its torque is on."""
        ...

    def set_torque(self, joint: str, enabled: bool) -> None:
        """Energise (track the goal) or release (hold still / be back-drivable) ``joint``."""
        ...

    def read(self, joint: str) -> JointState:
        """Present position, velocity and effort of ``joint``."""
        ...

    def step(self, dt_s: float) -> None:
        """Advance the simulation by ``dt_s`` seconds."""
        ...


@dataclass
class _SimJoint:
    position_rad: float
    velocity_rad_s: float = 0.0
    effort_nm: float = 0.0
    torque: bool = False
    goal: JointGoal = field(default_factory=lambda: JointGoal(ControlMode.POSITION))


class RateLimitedPlant:
    """Test plant: each joint moves toward its goal at a bounded velocity and acceleration.

    Position goals are approached at ``min(goal.max_velocity, max_velocity_rad_s)`` with the
    goal's acceleration bound (braking so as not to overshoot); velocity goals are tracked
    with the same bounds; current goals hold still and report the commanded effort. With
    torque off a joint holds still (no gravity) unless moved with :meth:`set_position`.
    Effort is viscous, ``damping × velocity``, clipped to the goal's effort limit.
    """

    def __init__(
        self,
        initial_positions_rad: Mapping[str, float],
        *,
        max_velocity_rad_s: float = math.pi,
        damping_nm_per_rad_s: float = 0.5,
    ) -> None:
        if max_velocity_rad_s <= 0.0:
            raise ValidationError(f"max_velocity_rad_s must be positive, got {max_velocity_rad_s}")
        self.max_velocity_rad_s = max_velocity_rad_s
        self.damping_nm_per_rad_s = damping_nm_per_rad_s
        self._joints = {name: _SimJoint(float(q)) for name, q in initial_positions_rad.items()}

    def joint_names(self) -> Sequence[str]:
        """Joints this plant simulates."""
        return tuple(self._joints)

    def _joint(self, joint: str) -> _SimJoint:
        try:
            return self._joints[joint]
        except KeyError:
            raise ValidationError(f"plant has no joint {joint!r}") from None

    def set_goal(self, joint: str, goal: JointGoal) -> None:
        """Set what ``joint`` tracks while its torque is on."""
        self._joint(joint).goal = goal

    def set_torque(self, joint: str, enabled: bool) -> None:
        """Energise or release ``joint``."""
        sim = self._joint(joint)
        sim.torque = enabled
        if not enabled:
            sim.velocity_rad_s = 0.0
            sim.effort_nm = 0.0

    def set_position(self, joint: str, position_rad: float) -> None:
        """Move ``joint`` by hand (back-driving; also works against torque, like a collision)."""
        sim = self._joint(joint)
        sim.position_rad = float(position_rad)
        sim.velocity_rad_s = 0.0

    def read(self, joint: str) -> JointState:
        """Present position, velocity and effort of ``joint``."""
        sim = self._joint(joint)
        return JointState(sim.position_rad, sim.velocity_rad_s, sim.effort_nm)

    def step(self, dt_s: float) -> None:
        """Advance every joint by ``dt_s`` seconds."""
        if dt_s <= 0.0:
            return
        for sim in self._joints.values():
            self._step_joint(sim, dt_s)

    def _step_joint(self, sim: _SimJoint, dt_s: float) -> None:
        goal = sim.goal
        if not sim.torque:
            sim.velocity_rad_s = 0.0
            sim.effort_nm = 0.0
            return
        if goal.mode is ControlMode.CURRENT:
            sim.velocity_rad_s = 0.0
            sim.effort_nm = _clip(goal.effort_nm, goal.effort_limit_nm)
            return
        v_max = min(goal.max_velocity_rad_s, self.max_velocity_rad_s)
        a_max = goal.max_acceleration_rad_s2
        if goal.mode is ControlMode.VELOCITY:
            desired = _clip(goal.velocity_rad_s, v_max)
            sim.velocity_rad_s = _ramp(sim.velocity_rad_s, desired, a_max * dt_s)
            sim.position_rad += sim.velocity_rad_s * dt_s
        else:
            error = goal.position_rad - sim.position_rad
            speed = 0.0
            if error != 0.0:
                speed = min(v_max, abs(error) / dt_s, _braking_speed(abs(error), a_max, dt_s))
            desired = math.copysign(speed, error)
            velocity = _ramp(sim.velocity_rad_s, desired, a_max * dt_s)
            new_position = sim.position_rad + velocity * dt_s
            if (goal.position_rad - new_position) * error <= 0.0:  # reached or crossed the goal
                new_position, velocity = goal.position_rad, 0.0
            sim.position_rad, sim.velocity_rad_s = new_position, velocity
        sim.effort_nm = _clip(self.damping_nm_per_rad_s * sim.velocity_rad_s, goal.effort_limit_nm)


def _braking_speed(distance: float, max_acceleration: float, dt_s: float) -> float:
    """Largest speed from which steps of ``max_acceleration · dt_s`` deceleration stop within
    ``distance`` (the discrete-time form of sqrt(2·a·d))."""
    if math.isinf(max_acceleration):
        return math.inf
    dv = max_acceleration * dt_s
    steps = (math.sqrt(1.0 + 8.0 * distance / (dv * dt_s)) - 1.0) / 2.0
    return dv * steps


def _clip(value: float, bound: float) -> float:
    return max(-bound, min(bound, value))


def _ramp(current: float, target: float, max_change: float) -> float:
    return current + _clip(target - current, max_change)


# =========================================================================== motors


@dataclass(frozen=True)
class MotorSpec:
    """How one motor is configured on the bus (EEPROM values set at commissioning)."""

    id: int
    model: MotorModel
    joint: str
    name: str = ""
    drive_mode: int = 0
    operating_mode: int = OperatingMode.POSITION
    secondary_id: int = 255
    min_position_limit: int = 0
    max_position_limit: int = 4095
    velocity_limit: int | None = None
    return_delay_time: int = 250
    baud_rate: int = 1
    homing_offset: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.id <= proto.MAX_DEVICE_ID:
            raise ValidationError(f"motor ID {self.id} outside 0..{proto.MAX_DEVICE_ID}")
        if not self.joint:
            raise ValidationError(f"motor {self.id} has no joint")
        if self.drive_mode & ~DriveMode.ALL:
            raise ValidationError(f"motor {self.id}: invalid drive mode {self.drive_mode}")
        if self.operating_mode not in OperatingMode.ALL:
            raise ValidationError(f"motor {self.id}: invalid operating mode {self.operating_mode}")
        if not 0 <= self.min_position_limit <= self.max_position_limit <= 4095:
            raise ValidationError(f"motor {self.id}: invalid position limits")


_COMMAND_ADDRESSES = range(10, 120)
"""Writes touching these bytes may change what the joint is commanded to do."""


class EmulatedMotor:
    """One X-series motor: control table, access rules and the unit conversions to its joint.

    Not thread-safe; the emulator serialises access (see :attr:`DynamixelBusEmulator.lock`).
    """

    def __init__(self, spec: MotorSpec) -> None:
        self.spec = spec
        self.model = spec.model
        self.table = ControlTable(x_series_registers(spec.model))
        self._mount_sign = -1 if spec.drive_mode & DriveMode.REVERSE else 1
        self._turn_offset_ticks = 0
        self._pending_write: tuple[int, bytes] | None = None
        self._last_instruction_s: float | None = None
        self._present_rad = 0.0
        self.command_dirty = True
        self.table.load_defaults(eeprom=True, ram=True)
        self._commission(spec)
        self._reset_ram()

    def _commission(self, spec: MotorSpec) -> None:
        table = self.table
        table.set("id", spec.id)
        table.set("baud_rate", spec.baud_rate)
        table.set("return_delay_time", spec.return_delay_time)
        table.set("drive_mode", spec.drive_mode)
        table.set("operating_mode", spec.operating_mode)
        table.set("secondary_id", spec.secondary_id)
        table.set("homing_offset", spec.homing_offset)
        table.set("min_position_limit", spec.min_position_limit)
        table.set("max_position_limit", spec.max_position_limit)
        if spec.velocity_limit is not None:
            table.set("velocity_limit", spec.velocity_limit)

    # ------------------------------------------------------------------ properties

    @property
    def id(self) -> int:
        """Present ID (register 7)."""
        return self.table.get("id")

    @property
    def joint(self) -> str:
        """Joint this motor drives."""
        return self.spec.joint

    @property
    def secondary_id(self) -> int | None:
        """Active Secondary (Shadow) ID, or None when disabled (>= 253)."""
        value = self.table.get("secondary_id")
        return value if value <= proto.MAX_DEVICE_ID else None

    @property
    def speaks_protocol_2(self) -> bool:
        """False once Protocol Type was set to 1 (the motor then ignores 2.0 packets)."""
        return self.table.get("protocol_type") == 2

    @property
    def torque_enabled(self) -> bool:
        """Torque Enable (64)."""
        return self.table.get("torque_enable") == 1

    @property
    def hardware_error(self) -> int:
        """Hardware Error Status (70)."""
        return self.table.get("hardware_error_status")

    @property
    def status_return_level(self) -> int:
        """Status Return Level (68)."""
        return self.table.get("status_return_level")

    @property
    def return_delay_s(self) -> float:
        """Return Delay Time in seconds."""
        return return_delay_units_to_s(self.table.get("return_delay_time"))

    @property
    def _direction(self) -> int:
        return -1 if self.table.get("drive_mode") & DriveMode.REVERSE else 1

    @property
    def _shut_down(self) -> bool:
        return bool(self.hardware_error & self.table.get("shutdown"))

    @property
    def watchdog_tripped(self) -> bool:
        """True after the Bus Watchdog expired (register reads -1)."""
        return self.table.get("bus_watchdog") < 0

    def register(self, name: str) -> int:
        """Decoded value of control-table item ``name``."""
        return self.table.get(name)

    def status_error(self, code: int) -> int:
        """Error byte for ``code``, with the alert bit while a hardware error is latched."""
        return proto.status_error_byte(code, alert=self.hardware_error != 0)

    def replies_to(self, instruction: int) -> bool:
        """Whether Status Return Level lets this motor answer ``instruction`` (unicast)."""
        if instruction == Instruction.PING:
            return True
        if instruction in (Instruction.READ, Instruction.SYNC_READ, Instruction.BULK_READ):
            return self.status_return_level >= 1
        return self.status_return_level >= 2

    # ------------------------------------------------------------------ conversions

    def _position_ticks(self, joint_rad: float) -> int:
        shaft_rad = self._mount_sign * joint_rad
        return (
            CENTRE_TICK
            + round(self._direction * rad_to_ticks(shaft_rad))
            + self.table.get("homing_offset")
            + self._turn_offset_ticks
        )

    def _ticks_to_joint_rad(self, position_ticks: int) -> float:
        raw = position_ticks - self.table.get("homing_offset") - self._turn_offset_ticks - CENTRE_TICK
        return self._mount_sign * self._direction * ticks_to_rad(raw)

    def _joint_rate_to_register(self, joint_rad_s: float) -> int:
        return self._direction * rad_s_to_velocity_units(self._mount_sign * joint_rad_s)

    def _register_rate_to_joint(self, units: int) -> float:
        return self._mount_sign * self._direction * velocity_units_to_rad_s(units)

    def _current_to_joint_effort(self, units: int) -> float:
        amps = current_units_to_amps(units)
        return self._mount_sign * self._direction * amps * self.model.torque_constant_nm_per_a

    # ------------------------------------------------------------------ present values

    def update_present(self, state: JointState, effort_share: float, now_s: float) -> None:
        """Refresh the Present* registers from the joint ``state`` (this motor carries
        ``effort_share`` of the joint's effort)."""
        table = self.table
        self._present_rad = state.position_rad
        position = self._position_ticks(state.position_rad)
        velocity = self._joint_rate_to_register(state.velocity_rad_s)
        motor_effort = self._mount_sign * state.effort_nm * effort_share
        amps = motor_effort / self.model.torque_constant_nm_per_a
        table.set("present_position", position)
        table.set("present_velocity", velocity)
        table.set("present_current", self._direction * amps_to_current_units(amps))
        table.set("realtime_tick", int(now_s * 1000.0) % 32768)
        moving = abs(velocity) > table.get("moving_threshold")
        table.set("moving", int(moving))
        in_position = self.torque_enabled and abs(table.get("goal_position") - position) <= 10
        table.set("moving_status", int(in_position) | (0x02 if moving else 0))
        table.set("position_trajectory", table.get("goal_position") if self.torque_enabled else position)
        table.set("velocity_trajectory", velocity)

    def position_error_rad(self) -> float:
        """|goal − present| in the joint frame, for position modes (0 otherwise)."""
        goal = self.joint_goal(self._present_rad)
        if goal is None or goal.mode is not ControlMode.POSITION:
            return 0.0
        return abs(goal.position_rad - self._present_rad)

    # ------------------------------------------------------------------ command

    def joint_goal(self, present_rad: float) -> JointGoal | None:
        """The joint command this motor asks for, or None while its torque is off."""
        if not self.torque_enabled:
            return None
        table = self.table
        mode = table.get("operating_mode")
        kt = self.model.torque_constant_nm_per_a
        velocity_limit = velocity_units_to_rad_s(table.get("velocity_limit")) or math.inf
        if self.watchdog_tripped:
            return JointGoal(ControlMode.POSITION, position_rad=present_rad, max_velocity_rad_s=0.0)
        if mode == OperatingMode.VELOCITY:
            return JointGoal(
                ControlMode.VELOCITY,
                velocity_rad_s=self._register_rate_to_joint(table.get("goal_velocity")),
                max_velocity_rad_s=velocity_limit,
                max_acceleration_rad_s2=self._max_acceleration(),
            )
        if mode in (OperatingMode.CURRENT, OperatingMode.PWM):
            effort = self._current_to_joint_effort(table.get("goal_current")) if mode == OperatingMode.CURRENT else 0.0
            limit = current_units_to_amps(table.get("current_limit")) * kt
            return JointGoal(ControlMode.CURRENT, effort_nm=effort, effort_limit_nm=limit)
        goal_ticks = table.get("goal_position")
        if mode == OperatingMode.POSITION:
            goal_ticks = min(max(goal_ticks, table.get("min_position_limit")), table.get("max_position_limit"))
        goal_rad = self._ticks_to_joint_rad(goal_ticks)
        effort_limit = math.inf
        if mode == OperatingMode.CURRENT_BASED_POSITION:
            effort_limit = abs(current_units_to_amps(table.get("goal_current"))) * kt
        return JointGoal(
            ControlMode.POSITION,
            position_rad=goal_rad,
            max_velocity_rad_s=self._profile_velocity(goal_rad - present_rad, velocity_limit),
            max_acceleration_rad_s2=self._max_acceleration(),
            effort_limit_nm=effort_limit,
        )

    def _profile_velocity(self, distance_rad: float, velocity_limit_rad_s: float) -> float:
        profile = self.table.get("profile_velocity")
        if profile == 0:
            return velocity_limit_rad_s
        if self.table.get("drive_mode") & DriveMode.TIME_BASED_PROFILE:
            return min(velocity_limit_rad_s, abs(distance_rad) / (profile / 1000.0)) or velocity_limit_rad_s
        return min(velocity_limit_rad_s, velocity_units_to_rad_s(profile))

    def _max_acceleration(self) -> float:
        profile = self.table.get("profile_acceleration")
        if profile == 0 or self.table.get("drive_mode") & DriveMode.TIME_BASED_PROFILE:
            return math.inf
        return acceleration_units_to_rad_s2(profile)

    # ------------------------------------------------------------------ instructions

    def read(self, address: int, length: int) -> tuple[int, bytes]:
        """READ: (error number, data). Reserved bytes read as zero."""
        if length == 0:
            return ErrorCode.DATA_LENGTH, b""
        if address + length > self.table.size:
            return ErrorCode.ACCESS, b""
        return ErrorCode.NONE, self.table.read(address, length)

    def write(self, address: int, data: bytes, *, via_secondary: bool = False) -> int:
        """WRITE with the firmware's checks; returns the error number (0 = written)."""
        error = self._check_write(address, data, via_secondary)
        if error:
            return error
        table = self.table
        before = table.snapshot()
        table.store(address, data)
        self._after_write(address, len(data), before)
        return ErrorCode.NONE

    def reg_write(self, address: int, data: bytes, *, via_secondary: bool = False) -> int:
        """REG_WRITE: check now, execute on ACTION."""
        error = self._check_write(address, data, via_secondary)
        if error:
            return error
        self._pending_write = (address, bytes(data))
        self.table.set("registered_instruction", 1)
        return ErrorCode.NONE

    def action(self) -> int:
        """ACTION: execute the registered write (instruction error when there is none)."""
        if self._pending_write is None:
            return ErrorCode.INSTRUCTION
        address, data = self._pending_write
        self._pending_write = None
        self.table.set("registered_instruction", 0)
        return self.write(address, data)

    def reboot(self) -> None:
        """REBOOT: RAM to defaults, hardware errors cleared, torque off, goal := present."""
        self._pending_write = None
        self._reset_ram()

    def factory_reset(self, option: int) -> int:
        """FACTORY_RESET with ``option`` (0xFF all, 0x01 keep ID, 0x02 keep ID and baud)."""
        keep = {
            FactoryResetOption.ALL: (),
            FactoryResetOption.KEEP_ID: ("id",),
            FactoryResetOption.KEEP_ID_AND_BAUD: ("id", "baud_rate"),
        }.get(option)
        if keep is None:
            return ErrorCode.DATA_RANGE
        self.table.load_defaults(eeprom=True, ram=False, keep=keep)
        self.reboot()
        return ErrorCode.NONE

    def clear_multi_turn(self) -> int:
        """CLEAR 0x01: keep only the position within one revolution (refused while moving)."""
        if self.table.get("moving"):
            return ErrorCode.RESULT_FAIL
        self._fold_turns()
        return ErrorCode.NONE

    def raise_hardware_error(self, bits: int) -> None:
        """Latch hardware error ``bits``; bits enabled in Shutdown drop the torque."""
        self.table.set("hardware_error_status", self.hardware_error | bits)
        if self._shut_down and self.torque_enabled:
            self.table.set("torque_enable", 0)
        self.command_dirty = True

    def note_instruction(self, now_s: float) -> None:
        """Record that an instruction addressed this motor (feeds the Bus Watchdog)."""
        self._last_instruction_s = now_s

    def check_watchdog(self, now_s: float) -> None:
        """Trip the Bus Watchdog when no instruction arrived within its period."""
        period_units = self.table.get("bus_watchdog")
        if period_units <= 0 or self._last_instruction_s is None:
            return
        if now_s - self._last_instruction_s > period_units * SECONDS_PER_WATCHDOG_UNIT:
            self.table.set("bus_watchdog", -1)
            self.command_dirty = True

    # ------------------------------------------------------------------ internals

    def _reset_ram(self) -> None:
        table = self.table
        table.load_defaults(eeprom=False, ram=True)
        table.set("goal_current", table.get("current_limit"))
        table.set("goal_pwm", table.get("pwm_limit"))
        self._fold_turns()
        table.set("goal_position", self._position_ticks(self._present_rad))
        table.set("present_position", self._position_ticks(self._present_rad))
        self.command_dirty = True

    def _fold_turns(self) -> None:
        """Drop whole revolutions so that the raw position lies in [0, 4096)."""
        self._turn_offset_ticks = 0
        raw = self._position_ticks(self._present_rad) - self.table.get("homing_offset")
        self._turn_offset_ticks = -(raw // TICKS_PER_REVOLUTION) * TICKS_PER_REVOLUTION

    def _check_write(self, address: int, data: bytes, via_secondary: bool) -> int:
        if not data:
            return ErrorCode.DATA_LENGTH
        if address + len(data) > self.table.size:
            return ErrorCode.ACCESS
        touched, undefined, partial = self.table.covered(address, len(data))
        if undefined or any(not register.writable for register in touched):
            return ErrorCode.ACCESS
        if partial:
            return ErrorCode.DATA_LENGTH
        if any(register.in_eeprom for register in touched) and (self.torque_enabled or via_secondary):
            return ErrorCode.ACCESS
        if self.watchdog_tripped and any(100 <= register.address < 120 for register in touched):
            return ErrorCode.DATA_RANGE
        tentative = ControlTable(self.table.registers)
        tentative.restore(self.table.snapshot())
        tentative.store(address, data)
        for register in touched:
            error = self._check_value(register, tentative)
            if error:
                return error
        return ErrorCode.NONE

    def _check_value(self, register: Register, table: ControlTable) -> int:
        value = table.get(register.name)
        if register.minimum is not None and not register.minimum <= value <= register.maximum:
            return ErrorCode.DATA_RANGE
        name = register.name
        if name == "operating_mode" and value not in OperatingMode.ALL:
            return ErrorCode.DATA_RANGE
        limit_of = {"goal_pwm": "pwm_limit", "goal_current": "current_limit", "goal_velocity": "velocity_limit"}
        if name in limit_of and abs(value) > table.get(limit_of[name]):
            return ErrorCode.DATA_LIMIT
        if name == "goal_position" and table.get("operating_mode") in (
            OperatingMode.EXTENDED_POSITION,
            OperatingMode.CURRENT_BASED_POSITION,
        ) and abs(value) > EXTENDED_POSITION_LIMIT_TICKS:
            return ErrorCode.DATA_LIMIT
        return ErrorCode.NONE

    def _after_write(self, address: int, length: int, before: bytearray) -> None:
        table = self.table
        old = ControlTable(table.registers)
        old.restore(before)
        written = range(address, address + length)
        if old.get("torque_enable") == 0 and table.get("torque_enable") == 1 and self._shut_down:
            table.set("torque_enable", 0)  # only REBOOT re-enables a motor after a shutdown
        if old.get("operating_mode") != table.get("operating_mode"):
            table.set("profile_velocity", 0)
            table.set("profile_acceleration", 0)
            table.set("goal_current", table.get("current_limit"))
            table.set("goal_pwm", table.get("pwm_limit"))
        goal_written = any(100 <= offset < 120 for offset in written)
        if (
            goal_written
            and not self.torque_enabled
            and table.get("drive_mode") & DriveMode.TORQUE_ON_BY_GOAL_UPDATE
            and not self._shut_down
        ):
            table.set("torque_enable", 1)
        if any(offset in _COMMAND_ADDRESSES for offset in written) or 64 in written:
            self.command_dirty = True


# =========================================================================== faults


@dataclass(frozen=True)
class HardwareErrorFault:
    """Latch Hardware Error Status ``bits`` on motor ``motor_id`` (cleared by REBOOT)."""

    motor_id: int
    bits: int


@dataclass(frozen=True)
class OverloadFault:
    """Overload the joint of ``motor_id`` after ``after_s`` seconds of driven motion.

    Every motor on that joint then latches the overload bit (0x20) and, as Shutdown has the
    bit by default, drops its torque: the joint stops following. REBOOT clears the latch; the
    fault stays armed and trips again after another ``after_s`` of motion.
    """

    motor_id: int
    after_s: float = 0.2


@dataclass(frozen=True)
class FaultSpec:
    """Faults to inject; the empty spec injects nothing."""

    drop_fraction: float = 0.0
    corrupt_fraction: float = 0.0
    latency_s: float = 0.0
    hardware_errors: tuple[HardwareErrorFault, ...] = ()
    overloads: tuple[OverloadFault, ...] = ()
    seed: int | None = None


FAULT_SPEC_HELP = (
    "comma-separated: drop=FRACTION, corrupt=FRACTION, latency_ms=MS, "
    "hwerror=ID:BITS (repeatable), overload=ID[@SECONDS] (repeatable), seed=INT"
)


def _parse_motor_id(key: str, text: str) -> int:
    motor_id = fault_int(key, text)
    if not 0 <= motor_id <= proto.MAX_DEVICE_ID:
        raise ValidationError(f"fault {key}: motor ID {motor_id} outside 0..{proto.MAX_DEVICE_ID}")
    return motor_id


def parse_fault_spec(text: str) -> FaultSpec:
    """Parse e.g. ``"drop=0.05,corrupt=0.01,latency_ms=3,hwerror=4:0x20,overload=2"``."""
    spec = FaultSpec()
    for key, value in fault_items(text, FAULT_SPEC_HELP):
        if key == "drop":
            spec = replace(spec, drop_fraction=fault_fraction(key, value))
        elif key == "corrupt":
            spec = replace(spec, corrupt_fraction=fault_fraction(key, value))
        elif key == "latency_ms":
            latency_ms = fault_float(key, value)
            if latency_ms < 0.0:
                raise ValidationError(f"fault latency_ms={value}: must be >= 0")
            spec = replace(spec, latency_s=latency_ms / 1000.0)
        elif key == "hwerror":
            motor_text, colon, bits_text = value.partition(":")
            if not colon:
                raise ValidationError(f"fault hwerror={value}: expected ID:BITS")
            bits = fault_int(key, bits_text)
            if bits <= 0 or bits & ~HardwareError.ALL:
                raise ValidationError(f"fault hwerror={value}: bits must be a non-empty subset of 0x3D")
            fault = HardwareErrorFault(_parse_motor_id(key, motor_text), bits)
            spec = replace(spec, hardware_errors=spec.hardware_errors + (fault,))
        elif key == "overload":
            motor_text, at, after_text = value.partition("@")
            after_s = fault_float(key, after_text) if at else OverloadFault.after_s
            if after_s < 0.0:
                raise ValidationError(f"fault overload={value}: delay must be >= 0")
            fault = OverloadFault(_parse_motor_id(key, motor_text), after_s)
            spec = replace(spec, overloads=spec.overloads + (fault,))
        elif key == "seed":
            spec = replace(spec, seed=fault_int(key, value))
        else:
            raise ValidationError(f"unknown fault {key!r} ({FAULT_SPEC_HELP})")
    return spec


# =========================================================================== robot presets


@dataclass(frozen=True)
class BusPreset:
    """A robot's motors and the joint positions the arm rests in at power-on."""

    name: str
    motors: tuple[MotorSpec, ...]
    initial_positions_rad: Mapping[str, float]


def _vx300s_motor(motor_id: int, name: str, joint: str, model: MotorModel, **overrides: int) -> MotorSpec:
    """A vx300s motor as the Interbotix commissioning leaves it (baud 1 Mbps, no delay)."""
    return MotorSpec(
        id=motor_id, model=model, joint=joint, name=name, baud_rate=3, return_delay_time=0,
        velocity_limit=131, **overrides,
    )


def aloha_vx300s_preset() -> BusPreset:
    """ALOHA follower arm (Interbotix ViperX 300 6DOF) on one bus.

    ====  ===============  ============  ==========  ==========  ============  =========
    ID    motor            joint         model       Drive Mode  Secondary ID  limits
    ====  ===============  ============  ==========  ==========  ============  =========
    1     waist            waist         XM540-W270  0           -             0..4095
    2     shoulder         shoulder      XM540-W270  1 (rev)     -             841..2867
    3     shoulder_shadow  shoulder      XM540-W270  0           2             841..2867
    4     elbow            elbow         XM540-W270  1 (rev)     -             898..3094
    5     elbow_shadow     elbow         XM540-W270  0           4             898..3094
    6     forearm_roll     forearm_roll  XM540-W270  0           -             0..4095
    7     wrist_angle      wrist_angle   XM540-W270  1 (rev)     -             830..3504
    8     wrist_rotate     wrist_rotate  XM430-W350  0           -             0..4095
    9     gripper          gripper       XM430-W350  0           -             0..4095
    ====  ===============  ============  ==========  ==========  ============  =========

    IDs, drive modes, shadow IDs, limits, Velocity Limit 131, baud 1 Mbps and Return Delay 0
    follow Interbotix's ``interbotix_xsarm_control/config/vx300s.yaml``; the models follow
    LeRobot's ALOHA follower config. Operating modes are left at the factory value (3); the
    driver sets them (ALOHA: position for the arm, current-based position for the gripper).
    The ``gripper`` joint is the servo horn angle, not finger travel. The arm rests in the
    Interbotix sleep pose.
    """
    m = _vx300s_motor
    motors = (
        m(1, "waist", "waist", XM540_W270),
        m(2, "shoulder", "shoulder", XM540_W270, drive_mode=1, min_position_limit=841, max_position_limit=2867),
        m(3, "shoulder_shadow", "shoulder", XM540_W270, secondary_id=2, min_position_limit=841,
          max_position_limit=2867),
        m(4, "elbow", "elbow", XM540_W270, drive_mode=1, min_position_limit=898, max_position_limit=3094),
        m(5, "elbow_shadow", "elbow", XM540_W270, secondary_id=4, min_position_limit=898,
          max_position_limit=3094),
        m(6, "forearm_roll", "forearm_roll", XM540_W270),
        m(7, "wrist_angle", "wrist_angle", XM540_W270, drive_mode=1, min_position_limit=830,
          max_position_limit=3504),
        m(8, "wrist_rotate", "wrist_rotate", XM430_W350),
        m(9, "gripper", "gripper", XM430_W350),
    )
    sleep_pose = {
        "waist": 0.0, "shoulder": -1.85, "elbow": 1.55, "forearm_roll": 0.0,
        "wrist_angle": 0.8, "wrist_rotate": 0.0, "gripper": 0.0,
    }
    return BusPreset("aloha-vx300s", motors, MappingProxyType(sleep_pose))


ROBOT_PRESETS: Mapping[str, Callable[[], BusPreset]] = MappingProxyType(
    {"aloha-vx300s": aloha_vx300s_preset}
)


def robot_preset(name: str) -> BusPreset:
    """The preset called ``name``."""
    try:
        return ROBOT_PRESETS[name]()
    except KeyError:
        raise ValidationError(f"unknown robot {name!r}; known: {', '.join(sorted(ROBOT_PRESETS))}") from None


# =========================================================================== emulator


@dataclass
class BusStats:
    """Counters of the emulator's traffic."""

    instruction_packets: int = 0
    crc_errors: int = 0
    status_sent: int = 0
    status_dropped: int = 0
    status_corrupted: int = 0
    bytes_unsent: int = 0


@dataclass(frozen=True)
class _Reply:
    motor: EmulatedMotor
    packet: bytes


class DynamixelBusEmulator:
    """Motors + plant behind a pseudo-terminal that speaks Dynamixel Protocol 2.0.

    Use as a context manager (starts the serving thread, closes the pty on exit)::

        with DynamixelBusEmulator.from_preset("aloha-vx300s") as bus:
            port = PortHandler(bus.device_path)

    Any baud rate the client sets is accepted (a pty has no line rate); Baud Rate (8) is
    stored only. Replies are delayed by Return Delay Time and by the injected latency.
    """

    def __init__(
        self,
        motors: Sequence[MotorSpec],
        plant: MotorPlant | None = None,
        *,
        initial_positions_rad: Mapping[str, float] | None = None,
        faults: FaultSpec = FaultSpec(),
        step_plant: bool = True,
        max_plant_step_s: float = 0.005,
        idle_period_s: float = 0.005,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Create the motors and the pty (not yet serving; see :meth:`start`).

        Args:
            motors: the bus's motors; several may name the same joint (primary + shadows).
            plant: mechanics behind the joints; default a :class:`RateLimitedPlant` starting
                at ``initial_positions_rad`` (which is used only for that default).
            faults: faults to inject from the start (see :meth:`set_faults`).
            step_plant: step the plant from the serving thread; False when its owner does.
            max_plant_step_s: longest single ``plant.step`` (longer gaps are subdivided).
            idle_period_s: how often the plant is stepped while the line is quiet.
            clock: monotonic time source in seconds.
        """
        ids = [spec.id for spec in motors]
        if not motors or len(set(ids)) != len(ids):
            raise ValidationError(f"motor IDs must be unique and non-empty, got {ids}")
        joints = list(dict.fromkeys(spec.joint for spec in motors))
        if plant is None:
            positions = dict(initial_positions_rad or {})
            plant = RateLimitedPlant({joint: positions.get(joint, 0.0) for joint in joints})
        missing = sorted(set(joints) - set(plant.joint_names()))
        if missing:
            raise ValidationError(f"plant has no joint(s) {', '.join(missing)}")
        self.plant = plant
        self.lock = threading.RLock()
        """Hold while touching :attr:`plant` or a motor from another thread."""
        self.stats = BusStats()
        self._clock = clock
        self._step_plant = step_plant
        self._max_plant_step_s = max_plant_step_s
        self._idle_period_s = idle_period_s
        self._motors = tuple(EmulatedMotor(spec) for spec in motors)
        self._by_spec_id = {motor.spec.id: motor for motor in self._motors}
        self._joint_motors = {
            joint: sorted(
                (motor for motor in self._motors if motor.joint == joint),
                key=lambda motor: motor.secondary_id is not None,  # primaries command first
            )
            for joint in joints
        }
        self._parser = PacketParser()
        self._overload_time_s: dict[int, float] = {}
        self._faults = FaultSpec()
        self._rng = random.Random()
        self._last_advance_s = clock()
        self._refresh_present(self._last_advance_s)
        for motor in self._motors:
            motor.reboot()  # power-on: Goal Position := Present Position
        self.set_faults(faults)
        self._master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd)
        os.set_blocking(self._master_fd, False)
        self._device_path = os.ttyname(self._slave_fd)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._closed = False

    @classmethod
    def from_preset(cls, name: str, **kwargs: object) -> "DynamixelBusEmulator":
        """Emulator of robot preset ``name`` (see :data:`ROBOT_PRESETS`)."""
        preset = robot_preset(name)
        kwargs.setdefault("initial_positions_rad", preset.initial_positions_rad)
        return cls(preset.motors, **kwargs)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ public API

    @property
    def device_path(self) -> str:
        """Path of the pty slave to open as the serial port (e.g. ``/dev/pts/3``)."""
        return self._device_path

    @property
    def motors(self) -> tuple[EmulatedMotor, ...]:
        """All motors, in the order they were given."""
        return self._motors

    @property
    def error(self) -> BaseException | None:
        """Exception that stopped the serving thread, if any."""
        return self._error

    def motor(self, motor_id: int) -> EmulatedMotor:
        """The motor created with ID ``motor_id`` (even if its ID register changed since)."""
        try:
            return self._by_spec_id[motor_id]
        except KeyError:
            raise ValidationError(f"no emulated motor with ID {motor_id}") from None

    def set_faults(self, faults: FaultSpec) -> None:
        """Replace the injected faults; hardware-error faults are latched immediately."""
        for fault in faults.hardware_errors + faults.overloads:
            self.motor(fault.motor_id)
        with self.lock:
            self._faults = faults
            self._rng = random.Random(faults.seed)
            self._overload_time_s = {fault.motor_id: 0.0 for fault in faults.overloads}
            for fault in faults.hardware_errors:
                self.motor(fault.motor_id).raise_hardware_error(fault.bits)
            self._sync_dirty_joints()

    def start(self) -> "DynamixelBusEmulator":
        """Start serving in a background thread."""
        if self._closed:
            raise ValidationError("emulator already closed")
        if self._thread is None:
            self._thread = threading.Thread(target=self._serve, name="dynamixel-bus", daemon=True)
            self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the pty; re-raises a failure of the serving thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if not self._closed:
            self._closed = True
            os.close(self._master_fd)
            os.close(self._slave_fd)
        if self._error is not None:
            raise RuntimeError(f"dynamixel bus emulator failed: {self._error!r}") from self._error

    def __enter__(self) -> "DynamixelBusEmulator":
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ serving loop

    def _serve(self) -> None:
        try:
            while not self._stop.is_set():
                data = self._receive()
                now = self._clock()
                with self.lock:
                    self._advance(now)
                    events = self._parser.feed(data, now) + self._parser.expire(now)
                for event in events:
                    with self.lock:
                        now = self._clock()
                        self._advance(now)
                        replies = self._handle(event, now)
                    self._send(replies)
        except Exception as exc:  # the thread boundary: keep the failure for stop() to raise
            self._error = exc

    def _receive(self) -> bytes:
        readable, _, _ = select.select([self._master_fd], [], [], self._idle_period_s)
        if not readable:
            return b""
        try:
            return os.read(self._master_fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno != errno.EIO:  # EIO: no process holds the slave open right now
                raise
            time.sleep(self._idle_period_s)
            return b""

    def _send(self, replies: list[_Reply]) -> None:
        if not replies:
            return
        faults, rng = self._faults, self._rng
        if faults.latency_s > 0.0:
            time.sleep(faults.latency_s)
        for reply in replies:
            delay_s = reply.motor.return_delay_s
            if delay_s > 0.0:
                time.sleep(delay_s)
            if faults.drop_fraction and rng.random() < faults.drop_fraction:
                self.stats.status_dropped += 1
                continue
            packet = reply.packet
            if faults.corrupt_fraction and rng.random() < faults.corrupt_fraction:
                packet = packet[:-1] + bytes((packet[-1] ^ 0xFF,))
                self.stats.status_corrupted += 1
            self._write_all(packet)
            self.stats.status_sent += 1

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                written = os.write(self._master_fd, view)
            except BlockingIOError:
                _, writable, _ = select.select([], [self._master_fd], [], 0.05)
                if not writable:  # nobody drains the pty: drop the rest like a dead line
                    self.stats.bytes_unsent += len(view)
                    return
                continue
            view = view[written:]

    # ------------------------------------------------------------------ time

    def _advance(self, now_s: float) -> None:
        dt_s = now_s - self._last_advance_s
        if dt_s <= 0.0:
            return
        self._last_advance_s = now_s
        if self._step_plant:
            steps = max(1, math.ceil(dt_s / self._max_plant_step_s))
            for _ in range(steps):
                self.plant.step(dt_s / steps)
        self._refresh_present(now_s)
        self._update_overloads(dt_s)
        for motor in self._motors:
            motor.check_watchdog(now_s)
        self._sync_dirty_joints()

    def _refresh_present(self, now_s: float) -> None:
        for joint, motors in self._joint_motors.items():
            state = self.plant.read(joint)
            carrying = [motor for motor in motors if motor.torque_enabled] or motors
            share = 1.0 / len(carrying)
            for motor in motors:
                motor.update_present(state, share if motor in carrying else 0.0, now_s)

    def _update_overloads(self, dt_s: float) -> None:
        for fault in self._faults.overloads:
            motor = self.motor(fault.motor_id)
            if not motor.torque_enabled:
                continue
            state = self.plant.read(motor.joint)
            if abs(state.velocity_rad_s) < 1e-9 and motor.position_error_rad() < ticks_to_rad(2):
                continue
            elapsed = self._overload_time_s.get(fault.motor_id, 0.0) + dt_s
            self._overload_time_s[fault.motor_id] = elapsed
            if elapsed >= fault.after_s:
                self._overload_time_s[fault.motor_id] = 0.0
                for sibling in self._joint_motors[motor.joint]:
                    sibling.raise_hardware_error(HardwareError.OVERLOAD)

    def _sync_dirty_joints(self) -> None:
        for joint, motors in self._joint_motors.items():
            if not any(motor.command_dirty for motor in motors):
                continue
            for motor in motors:
                motor.command_dirty = False
            present = self.plant.read(joint).position_rad
            commanding = next((motor for motor in motors if motor.torque_enabled), None)
            goal = commanding.joint_goal(present) if commanding is not None else None
            if goal is None:
                self.plant.set_torque(joint, False)
            else:
                self.plant.set_goal(joint, goal)
                self.plant.set_torque(joint, True)

    # ------------------------------------------------------------------ dispatch

    def _handle(self, event: Packet | CrcMismatch, now_s: float) -> list[_Reply]:
        if isinstance(event, CrcMismatch):
            self.stats.crc_errors += 1
            motor = self._responder(event.id)
            if motor is None or not motor.replies_to(event.instruction):
                return []
            return [self._status(motor, event.id, ErrorCode.CRC)]
        if event.is_status:
            return []
        self.stats.instruction_packets += 1
        if event.id == BROADCAST_ID:
            replies = self._handle_broadcast(event, now_s)
        else:
            replies = self._handle_unicast(event, now_s)
        self._refresh_present(now_s)
        self._sync_dirty_joints()
        return replies

    def _responder(self, device_id: int) -> EmulatedMotor | None:
        return next((m for m in self._motors if m.speaks_protocol_2 and m.id == device_id), None)

    def _followers(self, device_id: int) -> list[EmulatedMotor]:
        return [
            m for m in self._motors
            if m.speaks_protocol_2 and m.secondary_id == device_id and m.id != device_id
        ]

    def _listeners(self) -> list[EmulatedMotor]:
        return [m for m in self._motors if m.speaks_protocol_2]

    def _status(self, motor: EmulatedMotor, reply_id: int, code: int, data: bytes = b"") -> _Reply:
        return _Reply(motor, proto.encode_status(reply_id, motor.status_error(code), data))

    def _handle_unicast(self, packet: Packet, now_s: float) -> list[_Reply]:
        responder = self._responder(packet.id)
        followers = self._followers(packet.id)
        for motor in ([responder] if responder else []) + followers:
            motor.note_instruction(now_s)
        code, data = ErrorCode.NONE, b""
        instruction = packet.instruction
        # Status Return Level as received decides, so a write that lowers it is still answered.
        answers = responder is not None and responder.replies_to(instruction)
        try:
            if instruction == Instruction.PING:
                if responder is not None:
                    data = proto.ping_reply_data(responder.register("model_number"),
                                                 responder.register("firmware_version"))
            elif instruction == Instruction.READ:
                request = proto.decode_read(packet.params)
                if responder is not None:
                    code, data = responder.read(request.address, request.length)
            elif instruction in (Instruction.WRITE, Instruction.REG_WRITE):
                request = proto.decode_write(packet.params)
                method = "write" if instruction == Instruction.WRITE else "reg_write"
                for follower in followers:
                    getattr(follower, method)(request.address, request.data, via_secondary=True)
                if responder is not None:
                    code = getattr(responder, method)(request.address, request.data)
            elif instruction == Instruction.ACTION:
                for follower in followers:
                    follower.action()
                if responder is not None:
                    code = responder.action()
            elif instruction == Instruction.REBOOT:
                for follower in followers:
                    follower.reboot()
                if responder is not None:
                    # The reply leaves before the reboot takes effect.
                    reply = self._status(responder, packet.id, ErrorCode.NONE)
                    responder.reboot()
                    return [reply] if answers else []
            elif instruction == Instruction.FACTORY_RESET:
                if responder is not None:
                    if len(packet.params) != 1:
                        code = ErrorCode.DATA_LENGTH
                    elif packet.params[0] not in tuple(FactoryResetOption):
                        code = ErrorCode.DATA_RANGE
                    else:
                        reply = self._status(responder, packet.id, ErrorCode.NONE)
                        responder.factory_reset(packet.params[0])
                        return [reply] if answers else []
            elif instruction == Instruction.CLEAR:
                code = self._clear(packet.params, ([responder] if responder else []) + followers)
            else:
                code = ErrorCode.INSTRUCTION  # unknown, or a sync/bulk instruction not broadcast
        except ValidationError:
            code = ErrorCode.DATA_LENGTH
        if responder is None or not answers:
            return []
        return [self._status(responder, packet.id, code, data)]

    @staticmethod
    def _clear(params: bytes, motors: list[EmulatedMotor]) -> int:
        if len(params) != len(proto.CLEAR_MULTI_TURN_PARAMS):
            return ErrorCode.DATA_LENGTH
        if params != proto.CLEAR_MULTI_TURN_PARAMS:
            return ErrorCode.DATA_RANGE
        results = [motor.clear_multi_turn() for motor in motors]
        return results[0] if results else ErrorCode.NONE

    def _handle_broadcast(self, packet: Packet, now_s: float) -> list[_Reply]:
        instruction = packet.instruction
        listeners = self._listeners()
        try:
            if instruction == Instruction.PING:
                for motor in listeners:
                    motor.note_instruction(now_s)
                return [
                    self._status(motor, motor.id, ErrorCode.NONE,
                                 proto.ping_reply_data(motor.register("model_number"),
                                                       motor.register("firmware_version")))
                    for motor in sorted(listeners, key=lambda m: m.id)
                ]
            if instruction == Instruction.SYNC_READ:
                request = proto.decode_sync_read(packet.params)
                items = [(device_id, request.address, request.length) for device_id in request.ids]
                return self._group_read(items, instruction, now_s)
            if instruction == Instruction.BULK_READ:
                return self._group_read(list(proto.decode_bulk_read(packet.params).items), instruction, now_s)
            if instruction == Instruction.SYNC_WRITE:
                request = proto.decode_sync_write(packet.params)
                self._group_write([(i, request.address, d) for i, d in request.items], now_s)
            elif instruction == Instruction.BULK_WRITE:
                self._group_write(list(proto.decode_bulk_write(packet.params).items), now_s)
            elif instruction in (Instruction.WRITE, Instruction.REG_WRITE):
                request = proto.decode_write(packet.params)
                for motor in listeners:
                    motor.note_instruction(now_s)
                    if instruction == Instruction.WRITE:
                        motor.write(request.address, request.data)
                    else:
                        motor.reg_write(request.address, request.data)
            elif instruction == Instruction.ACTION:
                for motor in listeners:
                    motor.note_instruction(now_s)
                    motor.action()
            elif instruction == Instruction.REBOOT:
                for motor in listeners:
                    motor.reboot()
            elif instruction == Instruction.FACTORY_RESET:
                option = packet.params[0] if len(packet.params) == 1 else None
                if option is not None and option != FactoryResetOption.ALL:  # 0xFF is refused on broadcast
                    for motor in listeners:
                        motor.factory_reset(option)
            elif instruction == Instruction.CLEAR:
                self._clear(packet.params, listeners)
        except ValidationError:
            return []  # a malformed broadcast gets no reply, like any broadcast
        return []

    def _group_read(self, items: list[tuple[int, int, int]], instruction: int, now_s: float) -> list[_Reply]:
        replies = []
        for device_id, address, length in items:
            motor = self._responder(device_id)
            if motor is None:
                continue
            motor.note_instruction(now_s)
            if not motor.replies_to(instruction):
                continue
            code, data = motor.read(address, length)
            replies.append(self._status(motor, device_id, code, data))
        return replies

    def _group_write(self, items: list[tuple[int, int, bytes]], now_s: float) -> None:
        for device_id, address, data in items:
            responder = self._responder(device_id)
            if responder is not None:
                responder.note_instruction(now_s)
                responder.write(address, data)
            for follower in self._followers(device_id):
                follower.note_instruction(now_s)
                follower.write(address, data, via_secondary=True)


# =========================================================================== CLI entry point


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``rigvid sim dynamixel-bus`` (shared by the CLI and ``python -m``)."""
    parser.add_argument("--robot", default="aloha-vx300s", choices=sorted(ROBOT_PRESETS))
    parser.add_argument("--faults", default="", metavar="SPEC", help=FAULT_SPEC_HELP)
    parser.add_argument("--link", default=None, metavar="PATH",
                        help="also expose the port as a symlink at PATH (a stable name, like a udev rule)")


def main(argv: Sequence[str] | None = None) -> int:
    """``rigvid sim dynamixel-bus``: print the device path, serve until SIGINT/SIGTERM."""
    parser = argparse.ArgumentParser(
        prog="rigvid sim dynamixel-bus",
        description="Serve an emulated Dynamixel bus on a pseudo-terminal; prints its path first.",
    )
    add_arguments(parser)
    return serve(parser.parse_args(argv))


def serve(args: argparse.Namespace) -> int:
    """Serve the emulated bus described by parsed ``add_arguments`` options until SIGINT/SIGTERM."""
    try:
        faults = parse_fault_spec(args.faults)
        emulator = DynamixelBusEmulator.from_preset(args.robot, faults=faults)
    except ValidationError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with emulator:
            if args.link:
                os.symlink(emulator.device_path, args.link)
            print(emulator.device_path, flush=True)
            while not stop.wait(0.2) and emulator.error is None:
                pass
    except (RuntimeError, OSError) as exc:  # serving thread failed, or --link path unusable
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        if args.link and os.path.islink(args.link):
            os.unlink(args.link)
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
