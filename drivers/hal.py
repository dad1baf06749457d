"""Hardware abstraction layer: the protocols real drivers and the simulator both implement.

The executive and everything above it see only these types. Lifecycle follows
ros2_control: ``connect`` -> ``enable`` -> (``read_state`` / ``write_position``)
every cycle -> ``stop`` / ``disable`` -> ``disconnect``. All times are seconds
from the robot's :class:`Clock` (a monotonic clock on hardware, sim time in a
lockstep simulation); all quantities are SI.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from rigvid.drivers.errors import RigvidError


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of an arm (radians, rad/s, rad/s^2, rad/s^3)."""

    names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    a_max: np.ndarray
    j_max: np.ndarray

    @property
    def dof(self) -> int:
        return len(self.names)


@dataclass
class ArmState:
    """One reading of an arm: joint positions (rad) and velocities (rad/s) at time ``t`` (s)."""

    q: np.ndarray
    dq: np.ndarray
    t: float


@dataclass
class GripperState:
    """Jaw opening (m), whether an object is held, grip force (N, NaN if unmeasured), time (s)."""

    width: float
    grasped: bool
    force: float
    t: float


class Pinhole:
    """Focal lengths and principal point (pixels) of anything with a 3x3 camera matrix ``K``."""

    K: np.ndarray

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])


@dataclass(frozen=True)
class CameraIntrinsics(Pinhole):
    """Pinhole intrinsics of a camera's optical frame (OpenCV convention)."""

    K: np.ndarray
    width: int
    height: int
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))


@dataclass
class RGBDFrame:
    """A time-stamped colour image (H x W x 3 uint8) with registered depth (H x W float32, metres; 0 = none)."""

    rgb: np.ndarray
    depth: np.ndarray
    t: float


@runtime_checkable
class Clock(Protocol):
    """Time source of the control path. Hardware uses the monotonic clock; a lockstep sim advances physics in ``sleep_until``."""

    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...


class MonotonicClock:
    """The OS monotonic clock, with a short busy-wait tail for sub-millisecond deadlines."""

    #: Below this remaining time we spin instead of sleeping (the OS sleep overshoots by ~0.1 ms).
    spin_s = 200e-6

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        remaining = t - time.monotonic()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.monotonic() < t:
            pass


@runtime_checkable
class Arm(Protocol):
    """A position-streamed arm (servo mode): one joint-position command per control period."""

    name: str

    @property
    def limits(self) -> JointLimits: ...

    @property
    def control_rate_hz(self) -> float: ...

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def enable(self) -> None: ...

    def disable(self) -> None: ...

    def read_state(self) -> ArmState: ...

    def write_position(self, q: np.ndarray) -> None:
        """Stream one joint-position command (rad). The arm executes only the latest one."""
        ...

    def stop(self) -> None:
        """Hold the current position (the driver's own stop; the executive plans smooth stops itself)."""
        ...


@runtime_checkable
class Gripper(Protocol):
    name: str

    @property
    def width_range(self) -> tuple[float, float]: ...

    def command_width(self, width: float, force: float | None = None) -> None:
        """Move the jaws to ``width`` (m); ``force`` (N) caps the grip where the hardware supports it."""
        ...

    def read_state(self) -> GripperState: ...


@runtime_checkable
class Camera(Protocol):
    name: str

    @property
    def intrinsics(self) -> CameraIntrinsics: ...

    def read(self, color: bool = True) -> RGBDFrame:
        """The newest frame; ``color=False`` lets a camera skip the colour image (rgb is then all zeros)."""
        ...


@dataclass
class Robot:
    """What the registry hands out: the arms, grippers and cameras of one robot setup and their shared clock."""

    name: str
    arms: dict[str, Arm]
    grippers: dict[str, Gripper]
    cameras: dict[str, Camera]
    clock: Clock
    #: Robot descriptions keyed like ``arms`` (kinematics, limits, frames).
    descriptions: dict
    #: Pose of each arm's base in the world frame (4x4), keyed like ``arms``.
    T_world_base: dict[str, np.ndarray]
    #: Backend-specific handle (e.g. the MuJoCo world) for tools that need it; None on hardware.
    backend: object | None = None

    @property
    def arm(self) -> Arm:
        """The only arm of a single-arm robot."""
        if len(self.arms) != 1:
            raise ValueError(f"{self.name} has {len(self.arms)} arms; pick one of {sorted(self.arms)}")
        return next(iter(self.arms.values()))

    def close(self) -> None:
        for arm in self.arms.values():
            arm.disconnect()
        self.close_cameras()

    def close_cameras(self) -> None:
        """Release the cameras that hold resources (a renderer, a device)."""
        for camera in self.cameras.values():
            close = getattr(camera, "close", None)
            if close is not None:
                close()


@dataclass
class RobotWithClosers(Robot):
    """A :class:`Robot` whose ``close`` disconnects every arm even if one fails, then runs ``closers``
    (e.g. stopping a bus emulator); the failures are raised together, as one RigvidError."""

    closers: tuple = field(default=())

    def close(self) -> None:
        errors = []
        for arm in self.arms.values():
            try:
                arm.disconnect()
            except RigvidError as exc:
                errors.append(str(exc))
        for closer in (*self.closers, self.close_cameras):
            try:
                closer()
            except (RigvidError, RuntimeError, OSError) as exc:
                errors.append(str(exc))
        if errors:
            raise RigvidError("; ".join(errors))
