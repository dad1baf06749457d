"""Per-robot safety configuration (YAML), validated at load against the robot's own limits.

The shipped files are ``runtime/configs/<description name>.yaml``; a field
engineer passes another with ``--safety FILE``. Loading fails with a
ValidationError naming the file, the key and the offending value when anything
is missing, non-positive, outside the robot's own limits or inconsistent
(a box with min >= max, a table above the workspace). Units: metres, radians,
seconds.
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from rigvid.drivers.config_files import read_yaml
from rigvid.drivers.description import RobotDescription
from rigvid.drivers.errors import ValidationError
from rigvid.drivers.hal import JointLimits


@dataclass(frozen=True)
class Box:
    name: str
    min: np.ndarray
    max: np.ndarray

    def contains(self, p: np.ndarray) -> bool:
        return bool(np.all(p >= self.min) and np.all(p <= self.max))


@dataclass(frozen=True)
class SafetyConfig:
    robot: str
    source: str
    joint_margin: float
    velocity_scale: float
    acceleration_scale: float
    jerk_scale: float
    max_step: float  # rad per tick
    manual_speed: float  # m/s
    auto_speed: float
    auto_angular_speed: float  # rad/s
    auto_acceleration: float  # m/s^2
    auto_angular_acceleration: float  # rad/s^2
    table_z: float
    table_clearance: float
    workspace: tuple[Box, ...]
    keep_out: tuple[Box, ...]
    monitored_links: tuple[str, ...]

    def joint_limits(self, robot: JointLimits) -> JointLimits:
        """The robot's limits narrowed by this configuration (what automatic motion may use)."""
        return JointLimits(
            names=robot.names,
            q_min=robot.q_min + self.joint_margin,
            q_max=robot.q_max - self.joint_margin,
            v_max=robot.v_max * self.velocity_scale,
            a_max=robot.a_max * self.acceleration_scale,
            j_max=robot.j_max * self.jerk_scale,
        )

    def tcp_violation(self, p: np.ndarray) -> str | None:
        """Why a TCP (or link point) position is not allowed, or None."""
        if p[2] < self.table_z + self.table_clearance:
            return f"z {p[2]:.4f} m is below the table plane + clearance ({self.table_z + self.table_clearance:.4f} m)"
        if not any(box.contains(p) for box in self.workspace):
            return f"{np.round(p, 4).tolist()} m is outside the workspace ({', '.join(b.name for b in self.workspace)})"
        for box in self.keep_out:
            if box.contains(p):
                return f"{np.round(p, 4).tolist()} m is inside keep-out box {box.name!r}"
        return None

    def as_dict(self) -> dict:
        def box(b: Box) -> dict:
            return {"name": b.name, "min": b.min.tolist(), "max": b.max.tolist()}

        return {
            "robot": self.robot,
            "source": self.source,
            "joints": {
                "margin_rad": self.joint_margin,
                "velocity_scale": self.velocity_scale,
                "acceleration_scale": self.acceleration_scale,
                "jerk_scale": self.jerk_scale,
                "max_step_rad": self.max_step,
            },
            "tcp": {
                "manual_speed_m_s": self.manual_speed,
                "auto_speed_m_s": self.auto_speed,
                "auto_angular_speed_rad_s": self.auto_angular_speed,
                "auto_acceleration_m_s2": self.auto_acceleration,
                "auto_angular_acceleration_rad_s2": self.auto_angular_acceleration,
            },
            "table": {"z_m": self.table_z, "clearance_m": self.table_clearance},
            "workspace": [box(b) for b in self.workspace],
            "keep_out": [box(b) for b in self.keep_out],
            "monitored_links": list(self.monitored_links),
        }


def default_config_path(description: RobotDescription) -> Path:
    return Path(str(resources.files("rigvid.runtime") / "configs" / f"{description.name}.yaml"))


def load_safety_config(description: RobotDescription, path: str | Path | None = None) -> SafetyConfig:
    """Load and validate the safety configuration of ``description`` (the shipped one by default)."""
    path = Path(path) if path is not None else default_config_path(description)
    return parse_safety_config(read_yaml(path, "safety config"), description, str(path))


def parse_safety_config(data, description: RobotDescription, source: str) -> SafetyConfig:
    r = _Reader(data, source)
    if r.get("robot", str) != description.name:
        raise ValidationError(f"{source}: robot is {data.get('robot')!r}, expected {description.name!r}")
    cfg = SafetyConfig(
        robot=description.name,
        source=source,
        joint_margin=r.number("joints.margin_rad", lo=0.0, hi=0.5),
        velocity_scale=r.number("joints.velocity_scale", lo=0.0, hi=1.0, lo_open=True),
        acceleration_scale=r.number("joints.acceleration_scale", lo=0.0, hi=1.0, lo_open=True),
        jerk_scale=r.number("joints.jerk_scale", lo=0.0, hi=1.0, lo_open=True),
        max_step=r.number("joints.max_step_rad", lo=0.0, hi=0.5, lo_open=True),
        manual_speed=r.number("tcp.manual_speed_m_s", lo=0.0, hi=0.25, lo_open=True),
        auto_speed=r.number("tcp.auto_speed_m_s", lo=0.0, hi=1.0, lo_open=True),
        auto_angular_speed=r.number("tcp.auto_angular_speed_rad_s", lo=0.0, hi=np.pi, lo_open=True),
        auto_acceleration=r.number("tcp.auto_acceleration_m_s2", lo=0.0, hi=50.0, lo_open=True),
        auto_angular_acceleration=r.number("tcp.auto_angular_acceleration_rad_s2", lo=0.0, hi=100.0, lo_open=True),
        table_z=r.number("table.z_m", lo=-2.0, hi=2.0),
        table_clearance=r.number("table.clearance_m", lo=0.0, hi=0.5),
        workspace=r.boxes("workspace", required=True),
        keep_out=r.boxes("keep_out", required=False),
        monitored_links=tuple(r.get("monitored_links", list)),
    )
    _check_consistency(cfg, description)
    return cfg


def _check_consistency(cfg: SafetyConfig, description: RobotDescription) -> None:
    lim = description.limits
    span = lim.q_max - lim.q_min
    if np.any(2 * cfg.joint_margin >= span):
        raise ValidationError(f"{cfg.source}: joints.margin_rad {cfg.joint_margin} leaves no range for some joint")
    per_tick = float(np.min(lim.v_max)) / description.control_rate_hz
    if cfg.max_step > per_tick + 1e-9:
        raise ValidationError(
            f"{cfg.source}: joints.max_step_rad {cfg.max_step} exceeds what the joint speed limits allow per tick "
            f"({per_tick:.4f} rad at {description.control_rate_hz:.0f} Hz)"
        )
    if cfg.manual_speed > cfg.auto_speed:
        raise ValidationError(f"{cfg.source}: tcp.manual_speed_m_s {cfg.manual_speed} exceeds tcp.auto_speed_m_s {cfg.auto_speed}")
    if all(cfg.table_z + cfg.table_clearance >= b.max[2] for b in cfg.workspace):
        raise ValidationError(f"{cfg.source}: table.z_m {cfg.table_z} + clearance is above every workspace box")
    model = description.pinocchio_model
    for link in cfg.monitored_links:
        if not model.existFrame(link):
            raise ValidationError(f"{cfg.source}: monitored_links: {link!r} is not a frame of {description.name}")


class _Reader:
    """Typed access to nested YAML keys with errors that name the file and the key."""

    def __init__(self, data, source: str):
        if not isinstance(data, dict):
            raise ValidationError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
        self.data, self.source = data, source

    def get(self, dotted: str, kind: type):
        node = self.data
        for part in dotted.split("."):
            if not isinstance(node, dict) or part not in node:
                raise ValidationError(f"{self.source}: missing key {dotted}")
            node = node[part]
        if kind is float:
            if isinstance(node, bool) or not isinstance(node, (int, float)):
                raise ValidationError(f"{self.source}: {dotted} must be a number, got {node!r}")
            return float(node)
        if not isinstance(node, kind):
            raise ValidationError(f"{self.source}: {dotted} must be a {kind.__name__}, got {node!r}")
        return node

    def number(self, dotted: str, lo: float, hi: float, lo_open: bool = False) -> float:
        v = self.get(dotted, float)
        if not np.isfinite(v) or v > hi or v < lo or (lo_open and v <= lo):
            bound = f"({lo}, {hi}]" if lo_open else f"[{lo}, {hi}]"
            raise ValidationError(f"{self.source}: {dotted} = {v} is outside {bound}")
        return v

    def boxes(self, key: str, required: bool) -> tuple[Box, ...]:
        items = self.data.get(key, [] if not required else None)
        if items is None or (required and not items):
            raise ValidationError(f"{self.source}: {key} needs at least one box")
        if not isinstance(items, list):
            raise ValidationError(f"{self.source}: {key} must be a list of boxes")
        boxes = []
        for i, item in enumerate(items):
            where = f"{self.source}: {key}[{i}]"
            if not isinstance(item, dict) or not {"min", "max"} <= set(item):
                raise ValidationError(f"{where} needs min and max")
            try:
                lo, hi = np.asarray(item["min"], float), np.asarray(item["max"], float)
            except (TypeError, ValueError):
                raise ValidationError(f"{where}: min and max must be [x, y, z] in metres") from None
            if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                raise ValidationError(f"{where}: min and max must be [x, y, z] in metres")
            if np.any(lo >= hi):
                raise ValidationError(f"{where}: min {lo.tolist()} is not below max {hi.tolist()}")
            if np.any(np.abs(np.r_[lo, hi]) > 10.0):
                raise ValidationError(f"{where}: coordinates beyond 10 m; the file looks like millimetres")
            boxes.append(Box(str(item.get("name", f"{key}{i}")), lo, hi))
        return tuple(boxes)
