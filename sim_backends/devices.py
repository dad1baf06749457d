"""The HAL protocols (drivers/hal.py) implemented on a :class:`SimWorld`."""
from __future__ import annotations

import threading

import numpy as np

from rigvid.drivers.errors import RigvidError
from rigvid.drivers.hal import ArmState, CameraIntrinsics, Clock, GripperState, JointLimits, RGBDFrame
from rigvid.sim_backends.rendering import ProcessRenderer, ThreadRenderer
from rigvid.sim_backends.world import SimWorld


class SimArm:
    """A simulated servo-mode arm. Commands are accepted only while connected and enabled."""

    def __init__(self, world: SimWorld, key: str, clock: Clock):
        self.world, self.key, self.clock = world, key, clock
        self.description = world.index.arms[key].description
        self.name = f"sim-{self.description.name}:{key}"
        self.connected = False
        self.enabled = False
        #: Fault injection (sim only): an exception raised by every call, and a frozen state.
        self.failure: Exception | None = None
        self.frozen_state: ArmState | None = None
        self.writes = 0  # commands the driver received

    @property
    def limits(self) -> JointLimits:
        return self.description.limits

    @property
    def control_rate_hz(self) -> float:
        return self.description.control_rate_hz

    def connect(self) -> None:
        self.connected = True

    def disconnect(self) -> None:
        self.disable()
        self.connected = False

    def enable(self) -> None:
        self._require_connected()
        self.world.hold_arm(self.key)  # never jump to a stale command
        self.enabled = True

    def disable(self) -> None:
        if self.connected:
            self.world.hold_arm(self.key)
        self.enabled = False

    def read_state(self) -> ArmState:
        self._require_connected()
        self.world.sync()
        if self.frozen_state is not None:
            return self.frozen_state
        q, dq = self.world.arm_state(self.key)
        return ArmState(q=q, dq=dq, t=self.clock.now())

    def write_position(self, q: np.ndarray) -> None:
        if not self.enabled:
            raise RigvidError(f"{self.name}: not enabled; call enable() before streaming commands")
        self._require_connected()
        self.world.sync()
        self.writes += 1
        self.world.command_arm(self.key, np.asarray(q, dtype=float))

    def true_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The simulated joints as they are, whatever faults are injected (for measuring stops)."""
        return self.world.arm_state(self.key)

    def stop(self) -> None:
        self._require_connected()
        self.world.hold_arm(self.key)

    def _require_connected(self) -> None:
        if self.failure is not None:
            raise self.failure
        if not self.connected:
            raise RigvidError(f"{self.name}: not connected")


class SimGripper:
    def __init__(self, world: SimWorld, key: str, clock: Clock):
        self.world, self.key, self.clock = world, key, clock
        self.description = world.index.arms[key].description.gripper
        self.name = f"sim-gripper:{key}"

    @property
    def width_range(self) -> tuple[float, float]:
        return self.description.width_min, self.description.width_max

    def command_width(self, width: float, force: float | None = None) -> None:
        lo, hi = self.width_range
        if not lo <= width <= hi:
            raise RigvidError(f"{self.name}: width {width:.4f} m outside [{lo}, {hi}] m")
        self.world.command_gripper(self.key, width, force)

    def read_state(self) -> GripperState:
        self.world.sync()
        left, right = self.world.gripper_contacts(self.key)
        return GripperState(
            width=self.world.gripper_width(self.key),
            grasped=bool(left & right),  # one body squeezed between both pads
            force=self.world.gripper_force(self.key),
            t=self.clock.now(),
        )


#: A camera read steps physics itself only when nothing else has for this long (s).
SYNC_LAG_S = 0.05


class SimCamera:
    """Offscreen RGB-D rendering of a scene camera. Depth is z-depth in metres (0 where nothing is seen).

    Rendering works on a copy of the world's kinematic state, so a slow render never holds
    the physics lock, and any thread may call :meth:`read`. With ``own_process`` the camera
    renders in a child process (see sim_backends/rendering.py), as a real camera images on
    its own hardware: real-time sim robots do this, so the control loop keeps its rate.
    """

    def __init__(self, world: SimWorld, name: str, clock: Clock, own_process: bool = False):
        self.world, self.name, self.clock = world, name, clock
        self.spec = world.index.cameras[name]
        renderer = ProcessRenderer if own_process else ThreadRenderer
        self._renderer = renderer(world.model, name, self.spec.height, self.spec.width)
        self._lock = threading.Lock()
        self._closed = False

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.spec.intrinsics

    @property
    def T_world_cam(self) -> np.ndarray:
        return self.spec.T_world_cam.copy()

    def read(self, color: bool = True) -> RGBDFrame:
        """RGB and depth; with ``color=False`` depth only (one render instead of two; rgb all zeros)."""
        with self._lock:
            if self._closed:
                raise RigvidError(f"camera {self.name!r} is closed")
            # Physics is kept current by the arm's loop; stepping it from here (a lower-priority thread)
            # would hold the world's lock where a preempted reader could keep the loop waiting for it.
            self.world.sync(max_lag_s=SYNC_LAG_S)
            t = self.clock.now()
            rgb, depth = self._renderer.render(self.world.kinematic_state(), color)
        far = self.world.model.vis.map.zfar * self.world.model.stat.extent
        depth[depth >= 0.999 * far] = 0.0  # background: no reading, as on a real sensor
        return RGBDFrame(rgb=rgb, depth=depth, t=t)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._renderer.close()
