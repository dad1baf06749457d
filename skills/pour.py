"""The pour task as data: scene, command, a human-like demonstration of the can, and the success check.

World frame (z up, table top at z = 0, the xArm7 base at the origin, x forward): the
watering can stands about 0.58 m in front of the robot with its spout pointing back
towards the robot (-x) and its bail handle's bar along y; the potted plant stands 0.20 m
nearer the robot on the same line. The side camera (a Femto Bolt at 640x360) looks
across the table from -y, so the handle's bar runs along its viewing direction: the bar's
two sides, where the jaws close, are on the silhouette in the image, which is what a
single-view antipodal grasp sampler needs.

Demonstration (T_world_can(t), quintic blends): lift, carry towards and above the plant
while rising, tilt the spout down about the bar's axis (world y) by ``tilt_deg``, hold.
Its end pose is solved so the spout tip ends ``tip_clearance_m`` above the foliage, over
the plant's axis. Seeds jitter the can's start (position, yaw), the timing and the tilt.

Success (:func:`spout_above_plant`): at the end the spout tip is within the plant's
radius of its axis horizontally and above the top of the foliage.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from rigvid.drivers.frames import look_at, make_T
from rigvid.runtime.trajectory.path import quintic
from rigvid.sim_backends.robots import femto_bolt, xarm7_scene
from rigvid.sim_backends.scene import SceneSpec
from rigvid.skills.grasp_sampler import GraspConfig
from rigvid.skills.objects import PottedPlant, WateringCan, object_spec, potted_plant, watering_can
from rigvid.skills.task import GraspHint

COMMAND = "pour water on the plant"
SCENE_NAME = "pour"
CAN, PLANT, CAMERA = "can", "plant", "side"

CAN_START_XY = (0.45, -0.10)
PLANT_XY = (0.45, 0.12)
#: Side camera: eye and look-at target (world, m).
CAMERA_EYE = (0.45, -0.72, 0.42)
CAMERA_TARGET = (0.45, 0.02, 0.15)
#: The xArm7 turned away (joint 1 at pi) while the demonstration is filmed: not in the can's way.
PARKED_Q = np.array([np.pi, -0.3, 0.0, 0.8, 0.0, 1.1, 0.0])
#: Sampler settings for the can's handle crop: the bar is ~2.4 cm across and ~170 pixels in view, so
#: normals are estimated over 6 mm (the default 12 mm blends its sides into its top) on a
#: 1.5 mm voxel grid, and two supporting points between the fingers suffice.
HANDLE_GRASP_CONFIG = GraspConfig(normal_radius_m=0.006, voxel_m=0.0015, min_support=2)


@dataclass(frozen=True)
class Demonstration:
    """Parameters of one demonstration (seconds, metres, degrees)."""

    duration_s: float = 4.5
    fps: float = 30.0
    start_xy: tuple[float, float] = CAN_START_XY
    start_yaw_deg: float = 90.0  # spout towards +y
    lift_m: float = 0.16
    tilt_deg: float = 60.0
    tip_clearance_m: float = 0.05

    @property
    def n_frames(self) -> int:
        return int(round(self.duration_s * self.fps)) + 1


@dataclass(frozen=True)
class PourTask:
    """Everything that defines one pour: models, placement, demonstration, scene (a ``SimTask``)."""

    can: WateringCan
    plant: PottedPlant
    demo: Demonstration
    plant_xy: tuple[float, float]
    seed: int
    name: str = SCENE_NAME
    robot: str = "sim-xarm7"
    release: bool = False
    command: str = COMMAND
    active: str = CAN
    camera: str = CAMERA

    @property
    def active_model(self):
        return self.can.model

    @property
    def fps(self) -> float:
        return self.demo.fps

    @property
    def T_world_can_start(self) -> np.ndarray:
        return can_pose_at(self, 0.0)

    @property
    def T_world_plant(self) -> np.ndarray:
        return make_T(t=(self.plant_xy[0], self.plant_xy[1], 0.0))

    def scene(self, parked: bool = False) -> SceneSpec:
        """The xArm7 scene with the can (free), the plant (fixed) and the side camera; ``parked``: arm turned away."""
        base = xarm7_scene(objects=[
            object_spec(self.can.model, self.T_world_can_start, free=True),
            object_spec(self.plant.model, self.T_world_plant, free=False),
        ])
        camera = femto_bolt(CAMERA, look_at(eye=CAMERA_EYE, target=CAMERA_TARGET))
        arms = base.arms
        if parked:
            arms = [dataclasses.replace(a, q_init=PARKED_Q.copy()) for a in base.arms]
        return dataclasses.replace(base, cameras=[camera], arms=arms)

    def demonstration_poses(self) -> np.ndarray:
        """T_world_can at every video frame, (N, 4, 4)."""
        return np.array([can_pose_at(self, k / self.demo.fps) for k in range(self.demo.n_frames)])

    def demonstration(self) -> dict[str, np.ndarray]:
        return {CAN: self.demonstration_poses()}

    def grasp_hint(self) -> GraspHint:
        return GraspHint("handle", self.can.handle_region_obj, self.can.T_obj_handle_grasp, HANDLE_GRASP_CONFIG)

    def check(self, world) -> "PourCheck":
        return spout_above_plant(world, self)


def pour_task(seed: int = 0, robot: str = "sim-xarm7") -> PourTask:
    """The pour; seed 0 is the nominal demonstration, others jitter start, timing and tilt."""
    if robot != "sim-xarm7":
        raise ValueError(f"pour: no scene for {robot!r} (known: sim-xarm7)")
    demo = Demonstration()
    if seed != 0:
        rng = np.random.default_rng(seed)
        demo = dataclasses.replace(
            demo,
            duration_s=float(rng.uniform(4.0, 5.0)),
            start_xy=(CAN_START_XY[0] + float(rng.uniform(-0.01, 0.01)), CAN_START_XY[1] + float(rng.uniform(-0.01, 0.01))),
            start_yaw_deg=90.0 + float(rng.uniform(-4.0, 4.0)),
            tilt_deg=float(rng.uniform(55.0, 62.0)),
            lift_m=float(rng.uniform(0.15, 0.17)),
        )
    return PourTask(watering_can(), potted_plant(), demo, PLANT_XY, seed)


def _end_pose(task: PourTask) -> np.ndarray:
    """T_world_can at the end: tilted, spout tip over the plant's axis, clearance above the foliage."""
    d = task.demo
    R = Rotation.from_euler("x", -d.tilt_deg, degrees=True).as_matrix() @ Rotation.from_euler(
        "z", 90.0, degrees=True).as_matrix()
    tip_target = np.array([task.plant_xy[0], task.plant_xy[1], task.plant.top_z_m + d.tip_clearance_m])
    return make_T(R, tip_target - R @ task.can.spout_tip_obj)


def can_pose_at(task: PourTask, t: float) -> np.ndarray:
    """T_world_can at time t: lift, carry (rising to the end height), tilt, hold."""
    d = task.demo
    T = d.duration_s
    lift = quintic(t / (0.3 * T))
    carry = quintic((t - 0.25 * T) / (0.45 * T))
    tilt = quintic((t - 0.45 * T) / (0.4 * T))
    end = _end_pose(task)
    start = np.array([d.start_xy[0], d.start_xy[1], 0.0])
    p = start + np.array([0.0, 0.0, d.lift_m * lift])
    p = p + carry * (end[:3, 3] - p) * np.array([1.0, 1.0, 0.0])
    p[2] = (1.0 - carry) * p[2] + carry * end[2, 3]
    yaw = Rotation.from_euler("z", d.start_yaw_deg + carry * (90.0 - d.start_yaw_deg), degrees=True)
    R = Rotation.from_euler("x", -d.tilt_deg * tilt, degrees=True) * yaw
    return make_T(R.as_matrix(), p)


@dataclass(frozen=True)
class PourCheck:
    """The success check's measurements (m): spout tip, its horizontal distance to the plant axis, height margin."""

    success: bool
    spout_tip_world: np.ndarray
    horizontal_m: float
    above_foliage_m: float

    def to_dict(self) -> dict:
        return {
            "success": self.success,
            "spout_tip_world_m": np.round(self.spout_tip_world, 4).tolist(),
            "spout_to_plant_axis_m": round(self.horizontal_m, 4),
            "spout_above_foliage_m": round(self.above_foliage_m, 4),
        }

    def summary(self) -> str:
        return (f"spout {self.horizontal_m * 1e3:.0f} mm from the plant's axis, "
                f"{self.above_foliage_m * 1e3:.0f} mm above the foliage")


def check_pour(task: PourTask, T_world_can: np.ndarray, T_world_plant: np.ndarray | None = None) -> PourCheck:
    """The spout tip within the plant's radius horizontally and above the foliage (given poses)."""
    T_plant = task.T_world_plant if T_world_plant is None else T_world_plant
    tip = T_world_can[:3, :3] @ task.can.spout_tip_obj + T_world_can[:3, 3]
    horizontal = float(np.linalg.norm(tip[:2] - T_plant[:2, 3]))
    above = float(tip[2] - (T_plant[2, 3] + task.plant.top_z_m))
    return PourCheck(horizontal <= task.plant.radius_m and above > 0.0, tip, horizontal, above)


def spout_above_plant(world, task: PourTask) -> PourCheck:
    """The task's success check on a simulated world (``SimWorld``): the can and plant as they are now."""
    return check_pour(task, world.object_pose(CAN), world.object_pose(PLANT))
