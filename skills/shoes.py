"""The bimanual task as data: a pair of shoes put into a box, one shoe per ALOHA arm (the paper's bimanual demo).

World frame (z up, table top at z = 0, the origin between the two ViperX arms, which sit at
x = -0.47 (left) and x = +0.47 (right) facing each other, ``bimanual_base_poses``): the shoes
lie toe to +y in front of their arms at x = -/+0.17, y = -0.17; an open box (fixed, 0.34 x 0.28 m) stands
at the middle of the table, y = +0.11, 4 cm beyond the toes; the front camera looks down at the table from -y.

Shoe model (object frame: origin at the sole's bottom centre, x toward the toe, z up): a
sole, a raised rear upper, a lower toe box and a heel pull tab standing up at the back; the
tab is grasped from above, the jaws closing along the shoe's length across the tab's 12 mm.

Demonstration (both hands at once, quintic blends): each shoe is lifted, carried over the
box's wall, lowered to 2 cm above the box floor side by side (x = -/+0.08) and let go.
Seeds jitter the shoes' start positions and yaw, the timing and the end placement.

Success (:func:`shoes_in_box`): both shoes inside the box after release: each shoe's sole
centre within the box's inner walls (with its half width as margin) and the shoe below the
rim top, resting low (sole below 3 cm above the floor).

The robot side: :meth:`ShoesTask.arm_view` is the single-arm task of one arm (its shoe, its
base), which the front end runs per arm; skills/bimanual_demo.py executes both plans in one
run with collision-free timing (runtime/bimanual.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from rigvid.drivers.frames import invert, look_at, make_T
from rigvid.runtime.trajectory.path import quintic
from rigvid.sim_backends.robots import aloha_bimanual_scene, femto_bolt
from rigvid.sim_backends.scene import SceneSpec
from rigvid.skills.grasp_sampler import GraspConfig
from rigvid.skills.objects import Part, PartModel, object_spec
from rigvid.skills.task import GraspHint, task_scene

COMMAND = "put the shoes into the box"
TASK_NAME = "shoes"
ROBOT = "sim-aloha-bimanual"
ARMS = ("left", "right")
BOX, CAMERA = "box", "front"
#: Shoe start (x, y) per arm, and where the shoe ends in the box (world, m).
SHOE_START_XY = {"left": (-0.17, -0.17), "right": (0.17, -0.17)}
SHOE_END_XY = {"left": (-0.08, 0.11), "right": (0.08, 0.11)}
BOX_XY = (0.0, 0.11)
CAMERA_EYE = (0.0, -0.45, 0.9)
CAMERA_TARGET = (0.0, 0.03, 0.02)
#: Both ViperX arms folded back over their bases while the demonstration is filmed.
PARKED_Q = np.array([0.0, -1.75, 1.5, 0.0, 0.6, 0.0])
#: Where the arms wait at the start: tools 0.29 m in front of their bases, 0.2 m apart (at the ViperX's home
#: pose the two tools would overlap in the middle of the table).
READY_Q = np.array([0.0, -0.6, 0.6, 0.0, 0.9, 0.0])
#: The tab is thin and small in view: normals over 5 mm on a 1.5 mm grid, two supports suffice.
TAB_GRASP_CONFIG = GraspConfig(normal_radius_m=0.005, voxel_m=0.0015, min_support=2)


@dataclass(frozen=True)
class Shoe:
    model: PartModel
    tab_region_obj: tuple[np.ndarray, np.ndarray]  # (lo, hi) around the pull tab, object frame
    T_obj_tab_grasp: np.ndarray  # tool z down onto the tab, jaws closing along the shoe (x_obj)
    half_width_m: float
    length_m: float


@dataclass(frozen=True)
class OpenBox:
    model: PartModel
    inner_half_xy: tuple[float, float]  # inside the walls, m
    floor_top_m: float
    rim_top_m: float


def shoe(name: str, rgba=(0.2, 0.25, 0.6, 1.0)) -> Shoe:
    """A simple shoe of boxes (see the module docstring); 0.20 m long, 0.07 m wide, 0.15 kg."""
    dark = (0.12, 0.12, 0.14, 1.0)
    sole = Part("box", (0.10, 0.035, 0.0075), (0.0, 0.0, 0.0075), rgba=dark)
    upper = Part("box", (0.06, 0.033, 0.025), (-0.035, 0.0, 0.04), rgba=rgba)
    toe = Part("box", (0.035, 0.032, 0.0125), (0.06, 0.0, 0.0275), rgba=rgba)
    tab_half = (0.006, 0.02, 0.02)
    tab_centre = (-0.085, 0.0, 0.065 + tab_half[2] - 0.002)
    tab = Part("box", tab_half, tab_centre, rgba=dark)
    model = PartModel(name, (sole, upper, toe, tab), mass_kg=0.15, friction=1.0)
    cx, _, cz = tab_centre
    region = (np.array([cx - 0.015, -0.03, cz - 0.02]), np.array([cx + 0.015, 0.03, cz + 0.03]))
    # Tool z down (-z_obj), jaws along x_obj (tool y), tool x = y x z = y_obj.
    R = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    return Shoe(model, region, make_T(R, (cx, 0.0, cz + 0.005)), 0.035, 0.20)


def open_box(half_x: float = 0.17, half_y: float = 0.14, wall_m: float = 0.008, height_m: float = 0.045) -> OpenBox:
    """A cardboard box without a lid (fixed to the table): a floor and four walls."""
    card = (0.7, 0.55, 0.35, 1.0)
    floor_half = 0.004
    parts = [Part("box", (half_x, half_y, floor_half), (0.0, 0.0, floor_half), rgba=card)]
    wz = height_m / 2
    for s in (-1.0, 1.0):
        parts.append(Part("box", (wall_m / 2, half_y, wz), (s * (half_x - wall_m / 2), 0.0, wz), rgba=card))
        parts.append(Part("box", (half_x, wall_m / 2, wz), (0.0, s * (half_y - wall_m / 2), wz), rgba=card))
    model = PartModel(BOX, tuple(parts), mass_kg=1.0)
    return OpenBox(model, (half_x - wall_m, half_y - wall_m), 2 * floor_half, height_m)


@dataclass(frozen=True)
class ShoeMotion:
    """One shoe's demonstration parameters (seconds, metres, degrees)."""

    start_xy: tuple[float, float]
    start_yaw_deg: float
    end_xy: tuple[float, float]
    end_yaw_deg: float
    carry_height_m: float = 0.14
    end_clearance_m: float = 0.02  # sole above the box floor when let go (the shoe drops the rest)


@dataclass(frozen=True)
class ShoesTask:
    """Both shoes, the box, the demonstration; ``arm_view(key)`` is one arm's single-arm task."""

    shoes: dict
    box: OpenBox
    motions: dict
    duration_s: float
    seed: int
    fps: float = 30.0
    name: str = TASK_NAME
    robot: str = ROBOT
    command: str = COMMAND
    camera: str = CAMERA
    release: bool = True
    #: Back off 5 cm after letting go: 10 cm up over the box stretches the ViperX's elbow almost straight.
    retreat_m: float = 0.05

    @property
    def n_frames(self) -> int:
        return int(round(self.duration_s * self.fps)) + 1

    @property
    def T_world_box(self) -> np.ndarray:
        return make_T(t=(BOX_XY[0], BOX_XY[1], 0.0))

    def shoe_name(self, arm: str) -> str:
        return f"shoe_{arm}"

    def scene(self, parked: bool = False) -> SceneSpec:
        objects = [object_spec(self.shoes[a].model, self.shoe_pose(a, 0.0), free=True) for a in ARMS]
        objects.append(object_spec(self.box.model, self.T_world_box, free=False))
        base = aloha_bimanual_scene(objects=objects)
        camera = femto_bolt(CAMERA, look_at(eye=CAMERA_EYE, target=CAMERA_TARGET))
        return task_scene(base, camera, PARKED_Q if parked else READY_Q)

    def shoe_pose(self, arm: str, t: float) -> np.ndarray:
        """T_world_shoe of ``arm``'s shoe at time t: lift, carry over the wall, lower into the box."""
        m, T = self.motions[arm], self.duration_s
        lift = quintic(t / (0.25 * T))
        carry = quintic((t - 0.2 * T) / (0.45 * T))
        lower = quintic((t - 0.65 * T) / (0.25 * T))
        start = np.array([*m.start_xy, 0.0])
        end = np.array([*m.end_xy, self.box.floor_top_m + m.end_clearance_m])
        p = start + carry * (end - start)
        p[2] = m.carry_height_m * lift * (1.0 - lower) + lower * end[2]
        yaw = m.start_yaw_deg + carry * (m.end_yaw_deg - m.start_yaw_deg)
        return make_T(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), p)

    def demonstration(self) -> dict[str, np.ndarray]:
        times = np.arange(self.n_frames) / self.fps
        return {self.shoe_name(a): np.array([self.shoe_pose(a, t) for t in times]) for a in ARMS}

    def check(self, world) -> "ShoesCheck":
        return shoes_in_box(world, self)

    def arm_view(self, arm: str) -> "ShoeArmTask":
        if arm not in ARMS:
            from rigvid.drivers.errors import ValidationError

            raise ValidationError(f"shoes: no arm {arm!r} (arms: {', '.join(ARMS)})")
        return ShoeArmTask(self, arm)


@dataclass(frozen=True)
class ShoeArmTask:
    """One arm's part of the shoes task, a single-arm ``SimTask``: its shoe, its base frame, the shared scene."""

    parent: ShoesTask
    arm: str

    name = property(lambda self: f"{TASK_NAME}:{self.arm}")
    seed = property(lambda self: self.parent.seed)
    robot = property(lambda self: self.parent.robot)
    release = property(lambda self: self.parent.release)
    retreat_m = property(lambda self: self.parent.retreat_m)
    command = property(lambda self: self.parent.command)
    camera = property(lambda self: self.parent.camera)
    fps = property(lambda self: self.parent.fps)
    active = property(lambda self: self.parent.shoe_name(self.arm))
    active_model = property(lambda self: self.parent.shoes[self.arm].model)

    def scene(self, parked: bool = False) -> SceneSpec:
        return self.parent.scene(parked)

    def demonstration(self) -> dict[str, np.ndarray]:
        return self.parent.demonstration()

    def grasp_hint(self) -> GraspHint:
        s = self.parent.shoes[self.arm]
        return GraspHint("pull tab", s.tab_region_obj, s.T_obj_tab_grasp, TAB_GRASP_CONFIG)

    def check(self, world) -> "ShoesCheck":
        return self.parent.check(world)


def shoes_task(seed: int = 0, robot: str = ROBOT) -> ShoesTask:
    """The shoes task; seed 0 is nominal, others jitter the start, yaw, timing and end placement."""
    if robot != ROBOT:
        raise ValueError(f"shoes: a bimanual task for {ROBOT}, not {robot!r}")
    rng = np.random.default_rng(seed) if seed else None

    def jitter(scale: float) -> float:
        return float(rng.uniform(-scale, scale)) if rng is not None else 0.0

    motions = {}
    for arm in ARMS:
        sx, sy = SHOE_START_XY[arm]
        ex, ey = SHOE_END_XY[arm]
        motions[arm] = ShoeMotion((sx + jitter(0.015), sy + jitter(0.015)), 90.0 + jitter(8.0),
                                  (ex + jitter(0.005), ey + jitter(0.01)), 90.0 + jitter(3.0))
    duration = 5.0 + jitter(0.4)
    colours = {"left": (0.2, 0.25, 0.6, 1.0), "right": (0.6, 0.22, 0.2, 1.0)}
    shoes = {a: shoe(f"shoe_{a}", colours[a]) for a in ARMS}
    return ShoesTask(shoes, open_box(), motions, duration, seed)


@dataclass(frozen=True)
class ShoesCheck:
    """Per shoe: inside the walls (m of margin left, negative = outside), sole height above the box floor."""

    success: bool
    inside_margin_m: dict
    sole_above_floor_m: dict

    def to_dict(self) -> dict:
        return {"success": self.success,
                "inside_margin_m": {k: round(v, 4) for k, v in self.inside_margin_m.items()},
                "sole_above_floor_m": {k: round(v, 4) for k, v in self.sole_above_floor_m.items()}}

    def summary(self) -> str:
        parts = [f"{k} shoe {'in' if self.inside_margin_m[k] >= 0 and self.sole_above_floor_m[k] < SOLE_RESTING_M else 'NOT in'}"
                 f" the box ({self.inside_margin_m[k] * 1e3:.0f} mm inside the walls, sole "
                 f"{max(self.sole_above_floor_m[k], 0.0) * 1e3:.0f} mm above the floor)" for k in self.inside_margin_m]
        return "; ".join(parts)


#: A shoe counts as resting in the box when its sole is this close to the box floor (m).
SOLE_RESTING_M = 0.03


def check_shoes(task: ShoesTask, T_world_shoes: dict, T_world_box: np.ndarray | None = None) -> ShoesCheck:
    """Both shoes inside the box's walls (every sole corner) and resting low (given poses)."""
    T_box = task.T_world_box if T_world_box is None else T_world_box
    hx, hy = task.box.inner_half_xy
    margins, heights = {}, {}
    for arm, T in T_world_shoes.items():
        s = task.shoes[arm]
        corners = np.array([[sx * s.length_m / 2, sy * s.half_width_m, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
        in_box = (invert(T_box) @ T @ np.c_[corners, np.ones(4)].T)[:3].T
        margins[arm] = float(min(hx - np.abs(in_box[:, 0]).max(), hy - np.abs(in_box[:, 1]).max()))
        heights[arm] = float(in_box[:, 2].max() - task.box.floor_top_m)
    ok = all(margins[a] >= 0.0 and heights[a] < SOLE_RESTING_M for a in margins)
    return ShoesCheck(ok, margins, heights)


def shoes_in_box(world, task: ShoesTask) -> ShoesCheck:
    """The success check on a simulated world (``SimWorld``): the shoes and box as they are now."""
    return check_shoes(task, {a: world.object_pose(task.shoe_name(a)) for a in ARMS}, world.object_pose(BOX))
