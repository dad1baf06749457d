"""The "MIT mode" CAN actuator protocol: 8-byte command and reply frames, and the special frames.

Frames are plain bytes here (the bus layer, drivers/can_bus.py, wraps them in ``can.Message``),
so the driver and the emulator share one definition. SI units: rad, rad/s, N m; kp in N m/rad,
kd in N m s/rad; temperatures in degrees Celsius.

Command (host -> actuator, on the actuator's CAN id; big-endian bit fields, 64 bits)::

    position 16 | velocity 12 | kp 12 | kd 12 | feed-forward torque 12

Reply (actuator -> host, on its master id; the layout of the Damiao DM-J series)::

    error 4 | id 4 | position 16 | velocity 12 | torque 12 | T_MOS 8 | T_rotor 8

Each field maps linearly onto its model's range ``[lo, hi]`` with ``2**bits - 1`` steps; a value
outside the range is refused (:func:`pack_command` raises), never silently clipped: the driver
clips to the joint limits before it gets here, so an out-of-range value is a bug or a bad config.
The actuator applies ``torque = kp (p_des - p) + kd (v_des - v) + t_ff``.

Special frames (host -> actuator, on its CAN id): seven 0xFF then 0xFC enable (motor mode),
0xFD disable (torque off), 0xFE set the present position as zero, 0xFB clear a latched error.
Each is answered with a reply. A state request that moves nothing ("refresh", Damiao): on id
0x7FF, data ``[id_lo, id_hi, 0xCC, 0, 0, 0, 0, 0]``.

Sources: the MIT Mini Cheetah actuator protocol as implemented by Damiao (DM-J series) and
documented by Seeed Studio's "Damiao Series Motors" wiki (default PMAX / VMAX / TMAX per
model) and the OpenArm project's Damiao module (same limits; reply layout with T_MOS and
T_rotor; refresh frame). kp 0..500 and kd 0..5 are the common MIT-mode ranges (Damiao, CubeMars).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from types import MappingProxyType
from typing import Mapping

from rigvid.drivers.errors import ValidationError

FRAME_BYTES = 8
POSITION_BITS, VELOCITY_BITS, GAIN_BITS, TORQUE_BITS = 16, 12, 12, 12
KP_RANGE = (0.0, 500.0)  # N m / rad
KD_RANGE = (0.0, 5.0)  # N m s / rad
#: CAN id of the Damiao state request (refresh).
REFRESH_CAN_ID = 0x7FF
REFRESH_CODE = 0xCC
MAX_STANDARD_ID = 0x7FF


class Special(IntEnum):
    """Last byte of a special frame (the other seven are 0xFF)."""

    CLEAR_ERROR = 0xFB
    ENABLE = 0xFC
    DISABLE = 0xFD
    SET_ZERO = 0xFE


class ErrorCode(IntEnum):
    """The reply's 4-bit state/error field (Damiao)."""

    DISABLED = 0x0
    ENABLED = 0x1
    VOLTAGE_HIGH = 0x8
    VOLTAGE_LOW = 0x9
    OVER_CURRENT = 0xA
    MOS_OVER_TEMPERATURE = 0xB
    ROTOR_OVER_TEMPERATURE = 0xC
    COMMUNICATION_LOST = 0xD
    OVERLOAD = 0xE


_ERROR_TEXT = {
    ErrorCode.VOLTAGE_HIGH: "supply voltage out of range (error 0x8)",
    ErrorCode.VOLTAGE_LOW: "supply voltage out of range (error 0x9)",
    ErrorCode.OVER_CURRENT: "over-current (error 0xA)",
    ErrorCode.MOS_OVER_TEMPERATURE: "driver (MOS) over-temperature (error 0xB)",
    ErrorCode.ROTOR_OVER_TEMPERATURE: "motor coil over-temperature (error 0xC)",
    ErrorCode.COMMUNICATION_LOST: "CAN command timeout: the actuator stopped itself (error 0xD)",
    ErrorCode.OVERLOAD: "overload (error 0xE)",
}


def is_fault(code: int) -> bool:
    """Whether a reply's error field reports a fault (anything but disabled / enabled)."""
    return code not in (ErrorCode.DISABLED, ErrorCode.ENABLED)


def describe_error(code: int) -> str:
    """Plain-language text of a reply's error field."""
    try:
        return _ERROR_TEXT[ErrorCode(code)]
    except (ValueError, KeyError):
        return "enabled" if code == ErrorCode.ENABLED else "disabled" if code == 0 else f"unknown error 0x{code:X}"


@dataclass(frozen=True)
class ActuatorModel:
    """The MIT-mode ranges of one actuator model: position, velocity and torque are symmetric."""

    name: str
    p_max: float  # rad
    v_max: float  # rad/s
    t_max: float  # N m
    kp_range: tuple[float, float] = KP_RANGE
    kd_range: tuple[float, float] = KD_RANGE


#: Damiao DM-J defaults (PMAX, VMAX, TMAX), 24 V versions: Seeed Studio wiki and OpenArm (see module doc).
MODELS: Mapping[str, ActuatorModel] = MappingProxyType({m.name: m for m in (
    ActuatorModel("DM-J3507", 12.566, 50.0, 5.0),
    ActuatorModel("DM-J4310", 12.5, 30.0, 10.0),
    ActuatorModel("DM-J4340", 12.5, 8.0, 28.0),
    ActuatorModel("DM-J6006", 12.5, 45.0, 20.0),
    ActuatorModel("DM-J8006", 12.5, 45.0, 40.0),
    ActuatorModel("DM-J8009", 12.5, 45.0, 54.0),
    ActuatorModel("DM-J10010L", 12.5, 25.0, 200.0),
)})


def model(name: str) -> ActuatorModel:
    try:
        return MODELS[name]
    except KeyError:
        raise ValidationError(f"unknown actuator model {name!r}; known: {', '.join(MODELS)}") from None


# ------------------------------------------------------------------------------ fixed point


def float_to_uint(x: float, lo: float, hi: float, bits: int, what: str = "value") -> int:
    """``x`` in ``[lo, hi]`` as an unsigned ``bits``-bit integer (rounded to the nearest step)."""
    if not lo <= x <= hi:  # also refuses NaN
        raise ValidationError(f"{what} {x!r} outside the actuator's range [{lo}, {hi}]")
    steps = (1 << bits) - 1
    return int(round((x - lo) * steps / (hi - lo)))


def uint_to_float(u: int, lo: float, hi: float, bits: int) -> float:
    return lo + u * (hi - lo) / ((1 << bits) - 1)


# ------------------------------------------------------------------------------ frames


@dataclass(frozen=True)
class Command:
    """One MIT-mode command in SI units."""

    position: float
    velocity: float
    kp: float
    kd: float
    torque: float


@dataclass(frozen=True)
class Reply:
    """One actuator reply in SI units; ``error`` is the raw 4-bit field (:class:`ErrorCode`)."""

    can_id_nibble: int
    error: int
    position: float
    velocity: float
    torque: float
    t_mos_c: int
    t_rotor_c: int


def pack_command(cmd: Command, m: ActuatorModel) -> bytes:
    p = float_to_uint(cmd.position, -m.p_max, m.p_max, POSITION_BITS, "position (rad)")
    v = float_to_uint(cmd.velocity, -m.v_max, m.v_max, VELOCITY_BITS, "velocity (rad/s)")
    kp = float_to_uint(cmd.kp, *m.kp_range, GAIN_BITS, "kp (N m/rad)")
    kd = float_to_uint(cmd.kd, *m.kd_range, GAIN_BITS, "kd (N m s/rad)")
    t = float_to_uint(cmd.torque, -m.t_max, m.t_max, TORQUE_BITS, "torque (N m)")
    word = p << 48 | v << 36 | kp << 24 | kd << 12 | t
    return word.to_bytes(FRAME_BYTES, "big")


def unpack_command(data: bytes, m: ActuatorModel) -> Command:
    word = _word(data)
    return Command(
        position=uint_to_float(word >> 48, -m.p_max, m.p_max, POSITION_BITS),
        velocity=uint_to_float(word >> 36 & 0xFFF, -m.v_max, m.v_max, VELOCITY_BITS),
        kp=uint_to_float(word >> 24 & 0xFFF, *m.kp_range, GAIN_BITS),
        kd=uint_to_float(word >> 12 & 0xFFF, *m.kd_range, GAIN_BITS),
        torque=uint_to_float(word & 0xFFF, -m.t_max, m.t_max, TORQUE_BITS),
    )


def pack_reply(reply: Reply, m: ActuatorModel) -> bytes:
    """The actuator's side. Measured values beyond the range saturate, as the firmware's do."""
    def sat(x: float, lim: float) -> float:
        return min(max(x, -lim), lim)

    p = float_to_uint(sat(reply.position, m.p_max), -m.p_max, m.p_max, POSITION_BITS)
    v = float_to_uint(sat(reply.velocity, m.v_max), -m.v_max, m.v_max, VELOCITY_BITS)
    t = float_to_uint(sat(reply.torque, m.t_max), -m.t_max, m.t_max, TORQUE_BITS)
    head = (reply.error & 0xF) << 4 | (reply.can_id_nibble & 0xF)
    word = head << 56 | p << 40 | v << 28 | t << 16 | _byte(reply.t_mos_c) << 8 | _byte(reply.t_rotor_c)
    return word.to_bytes(FRAME_BYTES, "big")


def unpack_reply(data: bytes, m: ActuatorModel) -> Reply:
    word = _word(data)
    return Reply(
        can_id_nibble=word >> 56 & 0xF,
        error=word >> 60,
        position=uint_to_float(word >> 40 & 0xFFFF, -m.p_max, m.p_max, POSITION_BITS),
        velocity=uint_to_float(word >> 28 & 0xFFF, -m.v_max, m.v_max, VELOCITY_BITS),
        torque=uint_to_float(word >> 16 & 0xFFF, -m.t_max, m.t_max, TORQUE_BITS),
        t_mos_c=word >> 8 & 0xFF,
        t_rotor_c=word & 0xFF,
    )


def special_frame(kind: Special) -> bytes:
    return b"\xff" * 7 + bytes([kind])


def parse_special(data: bytes) -> Special | None:
    """The special frame ``data`` is, or None for anything else (e.g. a command)."""
    if len(data) == FRAME_BYTES and data[:7] == b"\xff" * 7:
        try:
            return Special(data[7])
        except ValueError:
            return None
    return None


def refresh_frame(can_id: int) -> bytes:
    return bytes([can_id & 0xFF, can_id >> 8 & 0xFF, REFRESH_CODE, 0, 0, 0, 0, 0])


def parse_refresh(data: bytes) -> int | None:
    """The CAN id a refresh request asks for, or None."""
    if len(data) == FRAME_BYTES and data[2] == REFRESH_CODE:
        return data[0] | data[1] << 8
    return None


def _word(data: bytes) -> int:
    if len(data) != FRAME_BYTES:
        raise ValidationError(f"MIT-mode frames carry {FRAME_BYTES} bytes, got {len(data)}")
    return int.from_bytes(bytes(data), "big")


def _byte(celsius: int) -> int:
    return min(max(int(celsius), 0), 0xFF)
