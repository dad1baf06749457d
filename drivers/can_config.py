"""The CAN arm config file (``rigvid.can_arm`` v1): which actuator drives which joint, and how.

A YAML document (docs/formats.md, "CAN arm config")::

    format: rigvid.can_arm
    version: 1
    description: rigvid.drivers.descriptions.aloha:vx300s   # module:function -> RobotDescription
    bus: {interface: socketcan, channel: can0, bitrate: 1000000}
    timing: {reply_timeout_s: 0.005, lost_after_s: 0.1, retries: 2}   # optional
    max_step_rad: 0.2            # optional: largest step from the present position per command
    max_temperature_c: 80        # optional: the driver faults above this (either sensor)
    joints:                      # every arm joint of the description, once
      - {joint: waist, can_id: 0x01, master_id: 0x11, model: DM-J4340, direction: 1,
         zero_offset_rad: 0.0, kp: 60, kd: 1.5}          # optional: q_min, q_max (rad)
    gripper:                     # optional
      {can_id: 0x07, master_id: 0x17, model: DM-J4310, direction: 1, zero_offset_rad: 0.0,
       closed_rad: -0.62, open_rad: 1.49, width_max_m: 0.072, kp: 20, kd: 0.5}

Mounting: the joint angle is ``q = direction * (theta - zero_offset_rad)`` for the actuator's
shaft angle ``theta``. Everything is checked here, before a bus is opened: unknown or missing
keys, ids, models, gains against the model's ranges, and that every joint limit maps inside
the actuator's position range. Errors name the file and the entry.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rigvid.drivers import can_mit
from rigvid.drivers.aloha_calibration import GripperCalibration
from rigvid.drivers.config_files import read_yaml
from rigvid.drivers.description import RobotDescription
from rigvid.drivers.errors import ValidationError

FORMAT_NAME = "rigvid.can_arm"
FORMAT_VERSION = 1


@dataclass(frozen=True)
class BusConfig:
    interface: str
    channel: str
    bitrate: int = 1_000_000


@dataclass(frozen=True)
class Timing:
    #: How long a read waits for the replies to the last command before asking again (s).
    reply_timeout_s: float = 0.005
    #: An actuator that has not replied for this long is lost: a fault (s).
    lost_after_s: float = 0.1
    #: State requests re-sent to actuators whose reply is missing, per read.
    retries: int = 2


@dataclass(frozen=True)
class ActuatorConfig:
    """One actuator: its ids, model, mounting and gains."""

    name: str  # the joint it drives, or "gripper"
    can_id: int
    master_id: int
    model: can_mit.ActuatorModel
    direction: int
    zero_offset_rad: float
    kp: float
    kd: float

    def shaft(self, q: float) -> float:
        """Shaft angle (rad) of joint angle ``q``."""
        return self.direction * q + self.zero_offset_rad

    def joint(self, theta: float) -> float:
        """Joint angle (rad) of shaft angle ``theta``."""
        return self.direction * (theta - self.zero_offset_rad)


@dataclass(frozen=True)
class CanArmConfig:
    source: str
    description_path: str
    bus: BusConfig
    joints: tuple[ActuatorConfig, ...]  # in the description's joint order
    q_min: np.ndarray
    q_max: np.ndarray
    gripper: ActuatorConfig | None = None
    gripper_map: GripperCalibration | None = None
    timing: Timing = field(default_factory=Timing)
    max_step_rad: float = 0.2
    max_temperature_c: float = 80.0

    @property
    def actuators(self) -> tuple[ActuatorConfig, ...]:
        """Arm joints in order, then the gripper."""
        return self.joints + ((self.gripper,) if self.gripper else ())

    def description(self) -> RobotDescription:
        return load_description(self.description_path, self.source)


def load_description(path: str, source: str = "config") -> RobotDescription:
    module, sep, func = path.partition(":")
    if not sep:
        raise ValidationError(f"{source}: description {path!r} must be 'module:function'")
    try:
        made = getattr(importlib.import_module(module), func)()
    except (ImportError, AttributeError) as exc:
        raise ValidationError(f"{source}: description {path!r} cannot be loaded ({exc})") from None
    if not isinstance(made, RobotDescription):
        raise ValidationError(f"{source}: description {path!r} did not return a RobotDescription")
    return made


def load_can_config(path: str | Path) -> CanArmConfig:
    """Read and validate a CAN arm config file."""
    path = Path(path)
    return parse_can_config(read_yaml(path, "CAN arm config"), str(path))


# ------------------------------------------------------------------------------ parsing

_TOP = {"format", "version", "description", "bus", "timing", "max_step_rad", "max_temperature_c", "joints", "gripper"}
_ACTUATOR = {"can_id", "master_id", "model", "direction", "zero_offset_rad", "kp", "kd"}
_JOINT = _ACTUATOR | {"joint", "q_min", "q_max"}
_GRIPPER = _ACTUATOR | {"closed_rad", "open_rad", "width_max_m"}


def parse_can_config(data: Any, source: str) -> CanArmConfig:
    top = _mapping(data, source, _TOP, required={"format", "version", "description", "bus", "joints"})
    if top["format"] != FORMAT_NAME or top["version"] != FORMAT_VERSION:
        raise ValidationError(f"{source}: expected format {FORMAT_NAME} version {FORMAT_VERSION}, "
                              f"got {top['format']!r} version {top['version']!r}")
    description = load_description(_text(top["description"], f"{source}: description"), source)
    bus = _bus(top["bus"], f"{source}: bus")
    timing = _timing(top.get("timing", {}), f"{source}: timing")
    joints, q_min, q_max = _joints(top["joints"], description, source)
    gripper, gripper_map = (None, None)
    if top.get("gripper") is not None:
        gripper, gripper_map = _gripper(top["gripper"], f"{source}: gripper")
    config = CanArmConfig(
        source=source, description_path=top["description"], bus=bus, joints=joints, q_min=q_min, q_max=q_max,
        gripper=gripper, gripper_map=gripper_map, timing=timing,
        max_step_rad=_number(top.get("max_step_rad", 0.2), f"{source}: max_step_rad", 0.0, 1.0, lo_open=True),
        max_temperature_c=_number(top.get("max_temperature_c", 80.0), f"{source}: max_temperature_c", 20.0, 150.0),
    )
    _check_ids(config.actuators, source)
    return config


def _joints(items: Any, description: RobotDescription, source: str):
    if not isinstance(items, list):
        raise ValidationError(f"{source}: joints must be a list, one entry per arm joint")
    by_joint: dict[str, tuple[ActuatorConfig, float, float]] = {}
    lim = description.limits
    for k, item in enumerate(items):
        where = f"{source}: joints[{k}]"
        entry = _mapping(item, where, _JOINT, required=_ACTUATOR | {"joint"})
        name = _text(entry["joint"], f"{where}.joint")
        if name not in description.arm_joints:
            raise ValidationError(f"{where}: joint {name!r} is not in {description.name} ({', '.join(description.arm_joints)})")
        if name in by_joint:
            raise ValidationError(f"{where}: joint {name!r} appears twice")
        i = description.arm_joints.index(name)
        actuator = _actuator(entry, name, f"{where} ({name})")
        lo = _number(entry.get("q_min", lim.q_min[i]), f"{where}.q_min", lim.q_min[i], lim.q_max[i])
        hi = _number(entry.get("q_max", lim.q_max[i]), f"{where}.q_max", lo, lim.q_max[i], lo_open=True)
        _check_reach(actuator, lo, hi, f"{where} ({name})")
        by_joint[name] = (actuator, lo, hi)
    missing = [j for j in description.arm_joints if j not in by_joint]
    if missing:
        raise ValidationError(f"{source}: joints {', '.join(missing)} of {description.name} have no actuator")
    ordered = [by_joint[j] for j in description.arm_joints]
    return tuple(a for a, _, _ in ordered), np.array([lo for _, lo, _ in ordered]), np.array([hi for _, _, hi in ordered])


def _gripper(item: Any, where: str) -> tuple[ActuatorConfig, GripperCalibration]:
    entry = _mapping(item, where, _GRIPPER, required=_GRIPPER)
    actuator = _actuator(entry, "gripper", where)
    closed = _number(entry["closed_rad"], f"{where}.closed_rad", -20.0, 20.0)
    opened = _number(entry["open_rad"], f"{where}.open_rad", -20.0, 20.0)
    if opened == closed:
        raise ValidationError(f"{where}: open_rad and closed_rad must differ")
    width = _number(entry["width_max_m"], f"{where}.width_max_m", 0.0, 0.5, lo_open=True)
    mapping = GripperCalibration(closed_rad=closed, open_rad=opened, width_max_m=width)
    _check_reach(actuator, min(closed, opened), max(closed, opened), where)
    return actuator, mapping


def _actuator(entry: dict, name: str, where: str) -> ActuatorConfig:
    m = _model(entry["model"], f"{where}.model")
    direction = entry["direction"]
    if direction not in (1, -1) or isinstance(direction, bool):
        raise ValidationError(f"{where}.direction: must be 1 or -1, got {direction!r}")
    return ActuatorConfig(
        name=name,
        can_id=_can_id(entry["can_id"], f"{where}.can_id"),
        master_id=_can_id(entry["master_id"], f"{where}.master_id"),
        model=m,
        direction=int(direction),
        zero_offset_rad=_number(entry["zero_offset_rad"], f"{where}.zero_offset_rad", -m.p_max, m.p_max),
        kp=_number(entry["kp"], f"{where}.kp", *m.kp_range),
        kd=_number(entry["kd"], f"{where}.kd", *m.kd_range),
    )


def _check_reach(a: ActuatorConfig, q_lo: float, q_hi: float, where: str) -> None:
    """Every joint angle in [q_lo, q_hi] must be a shaft angle the protocol can carry."""
    ends = sorted((a.shaft(q_lo), a.shaft(q_hi)))
    if ends[0] < -a.model.p_max or ends[1] > a.model.p_max:
        raise ValidationError(
            f"{where}: joint range [{q_lo:.3f}, {q_hi:.3f}] rad needs shaft angles [{ends[0]:.3f}, {ends[1]:.3f}] rad, "
            f"beyond the {a.model.name}'s +-{a.model.p_max} rad: check zero_offset_rad")


def _check_ids(actuators, source: str) -> None:
    seen: dict[int, str] = {}
    for a in actuators:
        for kind, value in (("can_id", a.can_id), ("master_id", a.master_id)):
            if value == can_mit.REFRESH_CAN_ID:
                raise ValidationError(f"{source}: {a.name}.{kind} 0x{value:X} is reserved for state requests")
            if value in seen:
                raise ValidationError(f"{source}: {a.name}.{kind} 0x{value:X} is already used by {seen[value]}")
            seen[value] = f"{a.name}.{kind}"


def _bus(item: Any, where: str) -> BusConfig:
    entry = _mapping(item, where, {"interface", "channel", "bitrate"}, required={"interface", "channel"})
    bitrate = entry.get("bitrate", 1_000_000)
    if not isinstance(bitrate, int) or isinstance(bitrate, bool) or not 10_000 <= bitrate <= 1_000_000:
        raise ValidationError(f"{where}.bitrate: a CAN bit rate in 10000..1000000 bit/s, got {bitrate!r}")
    return BusConfig(_text(entry["interface"], f"{where}.interface"), str(entry["channel"]), bitrate)


def _timing(item: Any, where: str) -> Timing:
    entry = _mapping(item, where, {"reply_timeout_s", "lost_after_s", "retries"}, required=set())
    d = Timing()
    reply = _number(entry.get("reply_timeout_s", d.reply_timeout_s), f"{where}.reply_timeout_s", 0.0, 1.0, lo_open=True)
    lost = _number(entry.get("lost_after_s", d.lost_after_s), f"{where}.lost_after_s", reply, 5.0, lo_open=True)
    retries = entry.get("retries", d.retries)
    if not isinstance(retries, int) or isinstance(retries, bool) or not 0 <= retries <= 10:
        raise ValidationError(f"{where}.retries: an integer in 0..10, got {retries!r}")
    return Timing(reply, lost, retries)


# ------------------------------------------------------------------------------ primitives


def _mapping(item: Any, where: str, allowed: set, required: set) -> dict:
    if not isinstance(item, dict):
        raise ValidationError(f"{where}: expected a mapping, got {type(item).__name__}")
    unknown = sorted(set(item) - allowed)
    if unknown:
        raise ValidationError(f"{where}: unknown key(s) {', '.join(map(str, unknown))}; allowed: {', '.join(sorted(allowed))}")
    missing = sorted(required - set(item))
    if missing:
        raise ValidationError(f"{where}: missing key(s) {', '.join(missing)}")
    return item


def _text(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValidationError(f"{where}: expected a non-empty string, got {value!r}")
    return value


def _model(value: Any, where: str) -> can_mit.ActuatorModel:
    try:
        return can_mit.model(_text(value, where))
    except ValidationError as exc:
        raise ValidationError(f"{where}: {exc}") from None


def _can_id(value: Any, where: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= can_mit.MAX_STANDARD_ID:
        raise ValidationError(f"{where}: a standard CAN id in 0x001..0x7FF, got {value!r}")
    return value


def _number(value: Any, where: str, lo: float, hi: float, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValidationError(f"{where}: expected a finite number, got {value!r}")
    value = float(value)
    if value > hi or value < lo or (lo_open and value == lo):
        bracket = "(" if lo_open else "["
        raise ValidationError(f"{where}: {value} outside {bracket}{lo:g}, {hi:g}]")
    return value
