"""The pour task as data: scene, command, a human-like demonstration of the can, and the success check.

World frame (z up, table top at z = 0, the robot's base at the origin, x forward). On the
xArm7 the watering can stands 0.45 m in front of the robot, 0.10 m to its right, with its
spout and its bail handle's bar towards +y; the potted plant stands 0.22 m further along +y.
The side camera (a Femto Bolt at 640x360) looks across the table from -y, so the handle's
bar runs along its viewing direction: the bar's two sides, where the jaws close, are on the
silhouette in the image, which is what a single-view antipodal grasp sampler needs. On the
shorter ViperX (sim-aloha) the same pour is laid out nearer the base and turned (see
:data:`LAYOUTS`); only the layout, the grasp transform and the robot model differ.

Demonstration (T_world_can(t), quintic blends): lift, carry towards and above the plant
while rising, tilt the spout down about the jaws' closing axis (horizontal, across the
spout) by ``tilt_deg``, hold. Its end pose is solved so the spout tip ends
``tip_clearance_m`` above the foliage, over the plant's axis. Seeds jitter the can's start
(position, yaw), the timing, the lift and the tilt.

Success (:func:`spout_above_plant`): at the end the spout tip is within the plant's
radius of its axis horizontally and above the top of the foliage.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from rigvid.drivers.frames import look_at, make_T
from rigvid.runtime.trajectory.path import quintic
from rigvid.sim_backends.robots import aloha_scene, femto_bolt, XARM7_PARKED_Q, xarm7_scene
from rigvid.sim_backends.scene import SceneSpec
from rigvid.skills.objects import PottedPlant, WateringCan, object_spec, potted_plant, watering_can
from rigvid.skills.task import HANDLE_GRASP_CONFIG, GraspHint, task_scene

COMMAND = "pour water on the plant"
SCENE_NAME = "pour"
CAN, PLANT, CAMERA = "can", "plant", "side"

CAN_START_XY = (0.45, -0.10)
PLANT_XY = (0.45, 0.12)
#: Side camera: eye and look-at target (world, m).
CAMERA_EYE = (0.45, -0.72, 0.42)
CAMERA_TARGET = (0.45, 0.02, 0.15)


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
    #: Phases in fractions of the duration: the lift ends at ``lift_end``; carry and tilt as (start, length).
    lift_end: float = 0.3
    carry_phase: tuple[float, float] = (0.25, 0.45)
    tilt_phase: tuple[float, float] = (0.45, 0.4)

    @property
    def n_frames(self) -> int:
        return int(round(self.duration_s * self.fps)) + 1


@dataclass(frozen=True)
class PourLayout:
    """What differs between robots (world frame, m, rad): the places, the demonstration, the camera, the parked arm."""

    plant_xy: tuple[float, float]
    demo: Demonstration  # the nominal demonstration (seed 0), which the seeds jitter
    spout_yaw_deg: float  # the spout's heading over the plant (about z; 90: towards +y)
    camera_eye: tuple[float, float, float]
    camera_target: tuple[float, float, float]
    parked_q: tuple[float, ...]
    scene: Callable[..., SceneSpec]  # the robot's table scene, given the objects


#: sim-aloha: the ViperX reaches ~0.6 m from its shoulder (less with the gripper pointing down) and
#: its wrist pitch stays within -107..128 deg and singular at 0 (gripper along the forearm). The
#: plant stands 0.32 m in front of it, the can 0.2 m to its right; the spout heads back towards the
#: robot at 45 deg (yaw 135), so the pour needs wrist pitch ~1.3 rad and a twist of the can in the
#: grasp by +-30 deg still keeps it within 0.95..1.5 rad (heading straight back, yaw 180, a twist
#: crosses the singularity; sideways, yaw 90, the pitch limit). The can is lifted 0.10 m and tilted
#: while carried: upright at the pour's height it would take the wrist out of reach. The camera
#: looks along the handle's bar from 0.56 m (0.66 m on the xArm: the handle ~20 % larger in view, which
#: the sampler needs on the ViperX's 2.4 cm bar). Parked: waist turned back, behind its base.
LAYOUTS = {
    "sim-xarm7": PourLayout(PLANT_XY, Demonstration(), 90.0, CAMERA_EYE, CAMERA_TARGET, tuple(XARM7_PARKED_Q), xarm7_scene),
    "sim-aloha": PourLayout(
        (0.32, 0.0), Demonstration(start_xy=(0.30, -0.20), start_yaw_deg=135.0, lift_m=0.10, tilt_phase=(0.3, 0.45)),
        135.0, (0.65, -0.55, 0.45), (0.30, -0.06, 0.20), (3.0, -1.2, 1.2, 0.0, 0.5, 0.0), aloha_scene),
}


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
    def layout(self) -> PourLayout:
        return LAYOUTS[self.robot]

    @property
    def T_world_can_start(self) -> np.ndarray:
        return can_pose_at(self, 0.0)

    @property
    def T_world_plant(self) -> np.ndarray:
        return make_T(t=(self.plant_xy[0], self.plant_xy[1], 0.0))

    def scene(self, parked: bool = False) -> SceneSpec:
        """The robot's scene with the can (free), the plant (fixed) and the side camera; ``parked``: arm turned away."""
        layout = self.layout
        base = layout.scene(objects=[
            object_spec(self.can.model, self.T_world_can_start, free=True),
            object_spec(self.plant.model, self.T_world_plant, free=False),
        ])
        camera = femto_bolt(CAMERA, look_at(eye=layout.camera_eye, target=layout.camera_target))
        return task_scene(base, camera, layout.parked_q if parked else None)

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
    """The pour on ``robot`` (a key of LAYOUTS); seed 0 is the nominal demonstration, others jitter it."""
    if robot not in LAYOUTS:
        raise ValueError(f"pour: no scene for {robot!r} (known: {', '.join(LAYOUTS)})")
    layout = LAYOUTS[robot]
    demo = layout.demo
    if seed != 0:
        x0, y0 = demo.start_xy
        rng = np.random.default_rng(seed)
        demo = dataclasses.replace(
            demo,
            duration_s=float(rng.uniform(4.0, 5.0)),
            start_xy=(x0 + float(rng.uniform(-0.01, 0.01)), y0 + float(rng.uniform(-0.01, 0.01))),
            start_yaw_deg=demo.start_yaw_deg + float(rng.uniform(-4.0, 4.0)),
            tilt_deg=float(rng.uniform(55.0, 62.0)),
            lift_m=float(rng.uniform(demo.lift_m - 0.01, demo.lift_m + 0.01)),
        )
    return PourTask(watering_can(), potted_plant(), demo, layout.plant_xy, seed, robot=robot)


def _end_pose(task: PourTask) -> np.ndarray:
    """T_world_can at the end: tilted, spout tip over the plant's axis, clearance above the foliage."""
    d = task.demo
    R = _heading(task).as_matrix() @ Rotation.from_euler("x", -d.tilt_deg, degrees=True).as_matrix() @ (
        Rotation.from_euler("z", 90.0, degrees=True).as_matrix())
    tip_target = np.array([task.plant_xy[0], task.plant_xy[1], task.plant.top_z_m + d.tip_clearance_m])
    return make_T(R, tip_target - R @ task.can.spout_tip_obj)


def can_pose_at(task: PourTask, t: float) -> np.ndarray:
    """T_world_can at time t: lift, carry (rising to the end height), tilt, hold."""
    d = task.demo
    T = d.duration_s
    (c0, c1), (t0, t1) = d.carry_phase, d.tilt_phase
    lift = quintic(t / (d.lift_end * T))
    carry = quintic((t - c0 * T) / (c1 * T))
    tilt = quintic((t - t0 * T) / (t1 * T))
    end = _end_pose(task)
    start = np.array([d.start_xy[0], d.start_xy[1], 0.0])
    p = start + np.array([0.0, 0.0, d.lift_m * lift])
    p = p + carry * (end[:3, 3] - p) * np.array([1.0, 1.0, 0.0])
    p[2] = (1.0 - carry) * p[2] + carry * end[2, 3]
    spout_yaw = task.layout.spout_yaw_deg
    yaw_deg = d.start_yaw_deg + carry * (spout_yaw - d.start_yaw_deg)
    yaw = Rotation.from_euler("z", yaw_deg - (spout_yaw - 90.0), degrees=True)  # written for a spout towards +y
    R = Rotation.from_euler("x", -d.tilt_deg * tilt, degrees=True) * yaw
    return make_T(_heading(task).as_matrix() @ R.as_matrix(), p)


def _heading(task: PourTask) -> Rotation:
    """The pour's heading: the tilt written for a spout towards +y (tilt about x), turned to the layout's spout yaw."""
    return Rotation.from_euler("z", task.layout.spout_yaw_deg - 90.0, degrees=True)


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
    return PourCheck(bool(horizontal <= task.plant.radius_m and above > 0.0), tip, horizontal, above)


def spout_above_plant(world, task: PourTask) -> PourCheck:
    """The task's success check on a simulated world (``SimWorld``): the can and plant as they are now."""
    return check_pour(task, world.object_pose(CAN), world.object_pose(PLANT))
