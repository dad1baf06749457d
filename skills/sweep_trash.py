"""The sweep-trash task as data: scene, command, a human-like demonstration of the brush, and the success check.

World frame (z up, table top at z = 0, the xArm7 base at the origin, x forward): a hand
brush lies on the table about 0.33 m in front of the robot, its bristle head long along y
with the bristles' front face towards +x, its handle rising from the head's +y end at
``handle_pitch_deg`` away from the camera (+y). A crumpled piece of paper (the trash) lies
about 5 cm in front of the head and a dustpan is fixed to the table further along +x, its
open side (a 2 mm base plate reached over a short sloped lip) facing the brush, low walls
on its other three sides. The side camera (a Femto Bolt at 640x360) looks across the table
from -y, along the handle: the handle's two sides, where the jaws close (along x), are on
the silhouette in the image, which is what a single-view antipodal sampler needs, and the
sweep (along x) runs across the image.

Demonstration (T_world_obj(t), quintic blends): the brush is lifted ``lift_m``, carried
forward (turned square to the sweep) until its front is ``gap_m`` behind the trash, lowered
to ``clearance_m`` above the table and swept along +x, its bristles keeping the clearance
over the lip and the base, until the trash's centre is ``onto_base_m`` past the base's front
edge; the brush holds there. The trash moves kinematically with the bristles' front face
once they reach it, resting on the surface beneath it (table, lip, base). Seeds jitter the
brush's start (position, yaw), the trash's start (position, yaw) and the timing.

In execution nothing moves the trash but the brush that the robot holds: it is a free
body pushed by the bristle block through MuJoCo contacts.

Success (:func:`trash_on_base`): a MuJoCo contact between a trash geom and the dustpan's
base plate geom (touching a wall or the lip alone is not enough).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from rigvid.drivers.frames import look_at, make_T
from rigvid.runtime.trajectory.path import quintic
from rigvid.sim_backends.robots import femto_bolt, XARM7_PARKED_Q, xarm7_scene
from rigvid.sim_backends.scene import SceneSpec
from rigvid.skills.objects import Part, PartModel, object_spec
from rigvid.skills.task import HANDLE_GRASP_CONFIG, GraspHint, task_scene

COMMAND = "sweep the trash into the dustpan"
SCENE_NAME = "sweep_trash"
BRUSH, TRASH, DUSTPAN, CAMERA = "brush", "trash", "dustpan", "side"

#: Start of the brush head's bottom centre and of the trash (world, m); the dustpan's base centre.
BRUSH_START_XY = (0.33, 0.0)
TRASH_START_XY = (0.40, 0.0)
DUSTPAN_XY = (0.555, 0.0)
#: Side camera: eye and look-at target (world, m).
CAMERA_EYE = (0.46, -0.34, 0.30)
CAMERA_TARGET = (0.46, 0.08, 0.0)
#: The dustpan's base plate is its first geom: the check looks for contacts with f"{DUSTPAN}/g0".
BASE_GEOM_INDEX = 0


@dataclass(frozen=True)
class Brush:
    """The brush's model and the points and regions that the task and the grasp need (object frame).

    Object frame: origin at the bottom centre of the bristle block, x towards its front face
    (the sweep direction), y along the head (the handle at +y), z up.
    """

    model: PartModel
    front_x_m: float  # the bristles' front face
    handle_region_obj: tuple[np.ndarray, np.ndarray]  # (lo, hi) corners of a box around the handle's middle
    T_obj_handle_grasp: np.ndarray  # tool z down onto the handle's axis, jaws closing along x
    handle_radius_m: float


@dataclass(frozen=True)
class Trash:
    """A crumpled piece of paper: object frame at its bottom centre."""

    model: PartModel
    height_m: float


@dataclass(frozen=True)
class Dustpan:
    """The dustpan (fixed): object frame at the base plate's bottom centre, x from the open side into the pan."""

    model: PartModel
    base_half_m: tuple[float, float]  # the base plate's half extents along x and y
    base_top_m: float  # height of the base plate's top above the table
    lip_length_m: float  # the sloped lip in front of the plate, along x
    wall_height_m: float
    part_names: tuple[str, ...]  # what each part (geom f"{DUSTPAN}/g{i}") is: "base", "lip", walls

    @property
    def base_front_x_m(self) -> float:
        return -self.base_half_m[0]

    def surface_z(self, x_pan: float) -> float:
        """Height of what an object slides on at x (pan frame): the table, the lip's slope, the base plate."""
        x0 = self.base_front_x_m - self.lip_length_m
        return float(np.clip((x_pan - x0) / self.lip_length_m, 0.0, 1.0) * self.base_top_m)


def _quat(R: Rotation) -> tuple[float, float, float, float]:
    return tuple(float(c) for c in R.as_quat())


def brush(
    head_half_m: tuple[float, float] = (0.018, 0.06),
    bristle_height_m: float = 0.024,
    back_height_m: float = 0.012,
    handle_radius_m: float = 0.011,
    handle_length_m: float = 0.13,
    handle_pitch_deg: float = 20.0,
    mass_kg: float = 0.12,
) -> Brush:
    """A hand brush: a bristle block, a wooden back on it and a round handle rising from the head's +y end."""
    wood, bristle = (0.55, 0.35, 0.18, 1.0), (0.15, 0.15, 0.17, 1.0)
    hx, hy = head_half_m
    block = Part("box", (hx, hy, bristle_height_m / 2), (0.0, 0.0, bristle_height_m / 2), rgba=bristle)
    back_z = bristle_height_m + back_height_m / 2
    back = Part("box", (hx - 0.002, hy + 0.002, back_height_m / 2), (0.0, 0.0, back_z), rgba=wood)
    pitch = np.deg2rad(handle_pitch_deg)
    axis = np.array([0.0, np.cos(pitch), np.sin(pitch)])
    root = np.array([0.0, hy, bristle_height_m + back_height_m / 2])  # inside the back's +y end
    half = handle_length_m / 2
    centre = root + half * axis
    # Capsule along its z: turn z onto the axis (a rotation about x by -(90 deg - pitch)).
    R_handle = Rotation.from_euler("x", -(90.0 - handle_pitch_deg), degrees=True)
    handle = Part("capsule", (handle_radius_m, half), tuple(centre), _quat(R_handle), rgba=wood)
    # MuJoCo takes the larger friction of a pair: 0.3 here and on the trash keeps the bristles' face from
    # wedging the trash down at the lip (it slides up); the table's 1.0 still holds the trash where it stops.
    model = PartModel(BRUSH, (block, back, handle), mass_kg=mass_kg, friction=0.3)
    # The grasp region: the handle's middle (from 30 % to 85 % of its length), with room around the bar.
    a, b = root + 0.3 * handle_length_m * axis, root + 0.85 * handle_length_m * axis
    pad = 2.5 * handle_radius_m
    region = (np.array([-pad, a[1], a[2] - pad]), np.array([pad, b[1], b[2] + pad]))
    # Tool z down (-z_obj), jaws closing along x_obj (tool y), tool x = y x z = +y_obj; TCP on the axis.
    R = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    T_grasp = make_T(R, root + 0.55 * handle_length_m * axis)
    return Brush(model, hx, region, T_grasp, handle_radius_m)


def trash(size_m: float = 0.026, height_m: float = 0.022, mass_kg: float = 0.01) -> Trash:
    """A crumpled ball of paper as three boxes at odd angles (it slides rather than rolls), light."""
    paper, shade = (0.92, 0.92, 0.86, 1.0), (0.8, 0.8, 0.74, 1.0)
    s = size_m / 2
    core = Part("box", (s, s, height_m / 2), (0.0, 0.0, height_m / 2), rgba=paper)
    turned = Part("box", (0.9 * s, 0.9 * s, 0.42 * height_m), (0.001, -0.001, 0.42 * height_m),
                  _quat(Rotation.from_euler("z", 45.0, degrees=True)), rgba=shade)
    crumple = Part("box", (0.55 * s, 0.7 * s, 0.25 * height_m), (-0.002, 0.002, 0.8 * height_m),
                   _quat(Rotation.from_euler("zx", [30.0, 12.0], degrees=True)), rgba=paper)
    return Trash(PartModel(TRASH, (core, turned, crumple), mass_kg=mass_kg, friction=0.3), height_m)


def dustpan(
    base_half_m: tuple[float, float] = (0.055, 0.09),
    base_top_m: float = 0.002,
    lip_slope_deg: float = 12.0,
    wall_height_m: float = 0.025,
    wall_thickness_m: float = 0.003,
) -> Dustpan:
    """A dustpan fixed to the table: a thin base plate, a sloped lip up to it, low back and side walls."""
    grey, dark = (0.3, 0.45, 0.75, 1.0), (0.2, 0.3, 0.55, 1.0)
    bx, by = base_half_m
    base = Part("box", (bx, by, base_top_m / 2), (0.0, 0.0, base_top_m / 2), rgba=grey)
    # The lip: a thin plate tilted about y whose top face runs from the table up to the base's front top edge.
    slope = np.deg2rad(lip_slope_deg)
    lip_length = base_top_m / np.tan(slope)
    t = 0.001  # half thickness
    top_mid = np.array([-bx - lip_length / 2, 0.0, base_top_m / 2])
    normal = np.array([-np.sin(slope), 0.0, np.cos(slope)])
    R_lip = Rotation.from_euler("y", -lip_slope_deg, degrees=True)
    lip = Part("box", (lip_length / (2 * np.cos(slope)), by, t), tuple(top_mid - t * normal), _quat(R_lip), rgba=dark)
    wz = wall_height_m / 2
    back = Part("box", (wall_thickness_m / 2, by + wall_thickness_m, wz), (bx + wall_thickness_m / 2, 0.0, wz), rgba=dark)
    sides = tuple(
        Part("box", (bx, wall_thickness_m / 2, wz), (0.0, s * (by + wall_thickness_m / 2), wz), rgba=dark) for s in (-1.0, 1.0)
    )
    model = PartModel(DUSTPAN, (base, lip, back, *sides), mass_kg=0.3, friction=0.4)
    names = ("base", "lip", "back wall", "side wall", "side wall")
    return Dustpan(model, base_half_m, base_top_m, float(lip_length), wall_height_m, names)


@dataclass(frozen=True)
class Demonstration:
    """Parameters of one demonstration (seconds, metres, degrees)."""

    duration_s: float = 5.0
    fps: float = 30.0
    brush_start_xy: tuple[float, float] = BRUSH_START_XY
    brush_start_yaw_deg: float = 0.0
    trash_start_xy: tuple[float, float] = TRASH_START_XY
    trash_yaw_deg: float = 0.0
    lift_m: float = 0.04
    gap_m: float = 0.015  # the bristles come down this far behind the trash
    clearance_m: float = 0.007  # bristles above the surface while sweeping
    onto_base_m: float = 0.045  # the trash's centre ends this far past the base's front edge (well in: margin)

    @property
    def n_frames(self) -> int:
        return int(round(self.duration_s * self.fps)) + 1


@dataclass(frozen=True)
class SweepTrashTask:
    """Everything that defines one sweep: models, placement, demonstration, scene (a ``SimTask``)."""

    brush: Brush
    trash: Trash
    dustpan: Dustpan
    demo: Demonstration
    dustpan_xy: tuple[float, float]
    seed: int
    name: str = SCENE_NAME
    robot: str = "sim-xarm7"
    release: bool = False
    command: str = COMMAND
    active: str = BRUSH
    camera: str = CAMERA

    @property
    def active_model(self):
        return self.brush.model

    @property
    def fps(self) -> float:
        return self.demo.fps

    @property
    def T_world_dustpan(self) -> np.ndarray:
        return make_T(t=(self.dustpan_xy[0], self.dustpan_xy[1], 0.0))

    @property
    def T_world_brush_start(self) -> np.ndarray:
        d = self.demo
        R = Rotation.from_euler("z", d.brush_start_yaw_deg, degrees=True).as_matrix()
        return make_T(R, (d.brush_start_xy[0], d.brush_start_xy[1], 0.0))

    @property
    def T_world_trash_start(self) -> np.ndarray:
        d = self.demo
        R = Rotation.from_euler("z", d.trash_yaw_deg, degrees=True).as_matrix()
        return make_T(R, (d.trash_start_xy[0], d.trash_start_xy[1], 0.0))

    def scene(self, parked: bool = False) -> SceneSpec:
        """The xArm7 scene with the brush and trash (free), the dustpan (fixed) and the side camera."""
        base = xarm7_scene(objects=[
            object_spec(self.brush.model, self.T_world_brush_start, free=True),
            object_spec(self.trash.model, self.T_world_trash_start, free=True),
            object_spec(self.dustpan.model, self.T_world_dustpan, free=False),
        ])
        camera = femto_bolt(CAMERA, look_at(eye=CAMERA_EYE, target=CAMERA_TARGET))
        return task_scene(base, camera, XARM7_PARKED_Q if parked else None)

    def demonstration_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(T_world_brush, T_world_trash) at every video frame, each (N, 4, 4)."""
        brushes = [brush_pose_at(self, k / self.demo.fps) for k in range(self.demo.n_frames)]
        return np.array(brushes), np.array([trash_pose_for(self, T) for T in brushes])

    def demonstration(self) -> dict[str, np.ndarray]:
        brushes, trashes = self.demonstration_poses()
        return {BRUSH: brushes, TRASH: trashes}

    def grasp_hint(self) -> GraspHint:
        return GraspHint("handle", self.brush.handle_region_obj, self.brush.T_obj_handle_grasp, HANDLE_GRASP_CONFIG)

    def check(self, world) -> "SweepCheck":
        return trash_on_base(world, self)


def sweep_trash_task(seed: int = 0, robot: str = "sim-xarm7") -> SweepTrashTask:
    """The sweep; seed 0 is the nominal demonstration, others jitter the starts and the timing."""
    if robot != "sim-xarm7":
        raise ValueError(f"sweep_trash: no scene for {robot!r} (known: sim-xarm7)")
    demo = Demonstration()
    if seed != 0:
        rng = np.random.default_rng(seed)
        bx, by = BRUSH_START_XY[0] + float(rng.uniform(-0.01, 0.01)), BRUSH_START_XY[1] + float(rng.uniform(-0.01, 0.01))
        demo = dataclasses.replace(
            demo,
            duration_s=float(rng.uniform(4.5, 5.5)),
            brush_start_xy=(bx, by),
            brush_start_yaw_deg=float(rng.uniform(-6.0, 6.0)),
            trash_start_xy=(TRASH_START_XY[0] + float(rng.uniform(-0.01, 0.01)), by + float(rng.uniform(-0.025, 0.025))),
            trash_yaw_deg=float(rng.uniform(-40.0, 40.0)),
            clearance_m=float(rng.uniform(0.006, 0.008)),
        )
    return SweepTrashTask(brush(), trash(), dustpan(), demo, DUSTPAN_XY, seed)


def trash_back_extent_m(task: SweepTrashTask) -> float:
    """How far the trash reaches behind its centre along -x (world), at its yaw: where the bristles meet it."""
    R_yaw = Rotation.from_euler("z", task.demo.trash_yaw_deg, degrees=True).as_matrix()
    extent = 0.0
    for p in task.trash.model.parts:
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * np.array(p.size)
        pts = (p.T_obj_part[:3, :3] @ corners.T).T + p.T_obj_part[:3, 3]
        extent = max(extent, float(-(pts @ R_yaw.T)[:, 0].min()))
    return extent


def _sweep_end_x(task: SweepTrashTask) -> tuple[float, float]:
    """(brush x where it is lowered, brush x at the end of the sweep), world."""
    d, b = task.demo, task.brush
    back = trash_back_extent_m(task)
    x_lower = d.trash_start_xy[0] - back - d.gap_m - b.front_x_m
    trash_end = task.dustpan_xy[0] + task.dustpan.base_front_x_m + d.onto_base_m
    return x_lower, trash_end - back - b.front_x_m


def brush_pose_at(task: SweepTrashTask, t: float) -> np.ndarray:
    """T_world_brush at time t: lift, carry square to the sweep behind the trash, lower, sweep, hold."""
    d = task.demo
    T = d.duration_s
    lift = quintic(t / (0.2 * T))
    carry = quintic((t - 0.15 * T) / (0.25 * T))
    lower = quintic((t - 0.38 * T) / (0.14 * T))
    sweep = quintic((t - 0.52 * T) / (0.38 * T))
    x_lower, x_end = _sweep_end_x(task)
    x = d.brush_start_xy[0] + carry * (x_lower - d.brush_start_xy[0]) + sweep * (x_end - x_lower)
    front = x + task.brush.front_x_m
    floor = task.dustpan.surface_z(front - task.dustpan_xy[0])
    z = (1.0 - lower) * lift * d.lift_m + lower * (d.clearance_m + floor)
    yaw = (1.0 - carry) * d.brush_start_yaw_deg
    return make_T(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), (x, d.brush_start_xy[1], z))


def trash_pose_for(task: SweepTrashTask, T_world_brush: np.ndarray) -> np.ndarray:
    """T_world_trash with the brush at T_world_brush: pushed ahead of the bristles' front face once they reach it."""
    start = task.T_world_trash_start
    low = T_world_brush[2, 3] < task.trash.height_m  # the bristles are down at the trash's height
    front = T_world_brush[0, 3] + task.brush.front_x_m
    x = max(start[0, 3], front + trash_back_extent_m(task)) if low else start[0, 3]
    z = task.dustpan.surface_z(x - task.dustpan_xy[0])
    return make_T(start[:3, :3], (x, start[1, 3], z))


@dataclass(frozen=True)
class SweepCheck:
    """The success check's measurements: base contact, the trash in the dustpan's frame (m), distance moved (m)."""

    success: bool
    base_contact: bool
    dustpan_geoms_touched: tuple[str, ...]
    trash_in_dustpan: np.ndarray  # trash origin in the dustpan frame (x into the pan from the base's centre)
    moved_m: float  # horizontal distance from the trash's start
    to_base_front_m: float  # trash centre past the base plate's front edge (negative: before it)

    def to_dict(self) -> dict:
        return {
            "success": self.success,
            "trash_touches_base": self.base_contact,
            "dustpan_geoms_touched": list(self.dustpan_geoms_touched),
            "trash_in_dustpan_m": np.round(self.trash_in_dustpan, 4).tolist(),
            "trash_past_base_front_m": round(self.to_base_front_m, 4),
            "trash_moved_m": round(self.moved_m, 4),
        }

    def summary(self) -> str:
        where = "touches the dustpan base" if self.base_contact else "does not touch the dustpan base"
        touched = f" (touching {', '.join(self.dustpan_geoms_touched)})" if self.dustpan_geoms_touched else ""
        return (f"trash {where}{touched}: centre {self.to_base_front_m * 1e3:.0f} mm past the base's front edge, "
                f"moved {self.moved_m * 1e3:.0f} mm")


def trash_on_base(world, task: SweepTrashTask) -> SweepCheck:
    """The task's success check on a simulated world (``SimWorld``): is a trash geom in contact with the base plate?

    The contacts are MuJoCo's of the world's last step (geoms named f"{object}/g{i}").
    """
    pan_geoms = {world.model.geom(f"{DUSTPAN}/g{i}").id: i for i in range(len(task.dustpan.model.parts))}
    touched = {pan_geoms[g] for _, g in world.contacts_between(TRASH, DUSTPAN)}
    T_world_trash = world.object_pose(TRASH)
    T_world_pan = world.object_pose(DUSTPAN)
    p_pan = (T_world_trash[:3, 3] - T_world_pan[:3, 3]) @ T_world_pan[:3, :3]
    moved = float(np.linalg.norm(T_world_trash[:2, 3] - task.T_world_trash_start[:2, 3]))
    names = tuple(task.dustpan.part_names[i] for i in sorted(touched))
    contact = BASE_GEOM_INDEX in touched
    return SweepCheck(contact, contact, names, p_pan, moved, float(p_pan[0] - task.dustpan.base_front_x_m))
