"""The place-spatula task as data: scene, command, a human-like demonstration of the spatula, and the success check.

Spatula (object frame: origin at the centre of the head's underside, z normal to the head,
+x towards the handle): a thin flat head (4 mm), a thin shank rising at ``angle_deg`` from
the head's back edge and a round handle bar (a capsule, 2.2 cm across) continuing the
shank, as on a kitchen turner. Lying on the table the head is flat and the handle rises;
its end rests on a small fixed block (a spoon rest), which keeps the bar high enough for
the jaws to close around it from above (the fingertips reach 13 mm below the TCP). In the
pan the same geometry rests on the head (flat on the bottom) and on the rim, which the
handle leans over.

World frame (z up, table top at z = 0, the xArm7 base at the origin, x forward): the
spatula lies 0.28 m in front of the robot with its handle pointing +y, the frying pan
(fixed: a 24-gon bottom and rim of boxes, a handle pointing +x) stands 0.22 m further
forward. The side camera (a Femto Bolt at 640x360) looks across the table from -y, low
enough that the pan's near rim hides the front of the head when it is inside; the handle
bar runs along the viewing direction, so its two sides, where the jaws close, are on the
silhouette (what a single-view antipodal grasp sampler needs).

Demonstration (T_world_spatula(t), quintic blends): lift, carry over the pan (yaw and
height blended), lower the head into the pan, hold. The end pose is solved so the head
hangs ``release_clearance_m`` above the pan bottom and the handle's underside clears the
rim's inner edge by about as much: released there, the spatula drops onto the bottom and
the rim. Seeds jitter the start (position, yaw), the timing, the lift and the end
placement (sideways offset, yaw, clearance).

Success (:func:`head_in_pan`): after the spatula has settled, every corner of the head is
within the pan's inner radius of its axis horizontally, below the rim's top and not below
the pan bottom (by more than a contact tolerance).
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

COMMAND = "place the spatula in the pan"
SCENE_NAME = "place_spatula"
SPATULA, PAN, REST, CAMERA = "spatula", "pan", "rest", "side"

#: The head's centre at the start, and the pan's axis (world, m).
SPATULA_START_XY = (0.28, -0.14)
PAN_XY = (0.50, 0.02)
#: Side camera: eye and look-at target (world, m).
CAMERA_EYE = (0.42, -0.50, 0.22)
CAMERA_TARGET = (0.42, 0.05, 0.02)
#: The head may sink this far into the pan bottom (contact penetration) and still count as on it.
BOTTOM_TOLERANCE_M = 0.005


@dataclass(frozen=True)
class Spatula:
    """The spatula's model and the points and regions that the task and the grasp need (object frame)."""

    model: PartModel
    head_corners_obj: np.ndarray  # (4, 3) corners of the head's underside
    handle_start_obj: np.ndarray  # the handle bar's axis starts here ...
    handle_direction_obj: np.ndarray  # ... and runs this way (unit)
    handle_length_m: float  # length of the bar's axis (capsule's cylinder part)
    handle_radius_m: float
    handle_region_obj: tuple[np.ndarray, np.ndarray]  # (lo, hi) corners of a box around the grasped part of the bar
    T_obj_handle_grasp: np.ndarray  # tool z down onto the bar's axis, jaws closing along y

    def handle_axis_obj(self, s: float) -> np.ndarray:
        """The point ``s`` metres along the handle bar's axis (object frame)."""
        return self.handle_start_obj + s * self.handle_direction_obj


@dataclass(frozen=True)
class Pan:
    """A frying pan fixed to the table (pan frame: origin on the axis at table level)."""

    model: PartModel
    inner_radius_m: float
    bottom_z_m: float  # top of the bottom disc (the inside floor) above the table
    rim_top_z_m: float  # top of the rim wall above the table


def spatula(
    head_half_m: tuple[float, float] = (0.0425, 0.0325),
    head_thickness_m: float = 0.004,
    angle_deg: float = 22.0,
    shank_length_m: float = 0.035,
    handle_length_m: float = 0.13,
    handle_radius_m: float = 0.011,
    grasp_s_m: float = 0.045,
    mass_kg: float = 0.1,
) -> Spatula:
    """A kitchen turner (see the module docstring); the grasp is ``grasp_s_m`` along the bar from its start."""
    steel, wood = (0.72, 0.74, 0.78, 1.0), (0.45, 0.27, 0.12, 1.0)
    hx, hy = head_half_m
    t = head_thickness_m
    a = np.deg2rad(angle_deg)
    d = np.array([np.cos(a), 0.0, np.sin(a)])
    tilt = tuple(float(c) for c in Rotation.from_euler("y", -angle_deg, degrees=True).as_quat())  # x_obj -> d
    head = Part("box", (hx, hy, t / 2), (0.0, 0.0, t / 2), rgba=steel)
    back = np.array([hx, 0.0, t / 2])
    # The shank starts at the head's back edge (any overlap would poke out below the head) and runs 4 mm
    # into the bar so the parts join.
    shank_centre = back + (0.5 * shank_length_m + 0.002) * d
    shank = Part("box", (shank_length_m / 2 + 0.002, 0.009, t / 2), tuple(shank_centre), tilt, rgba=steel)
    start = back + shank_length_m * d
    bar_centre = start + 0.5 * handle_length_m * d
    quat_bar = tuple(float(c) for c in Rotation.from_euler("y", 90.0 - angle_deg, degrees=True).as_quat())  # z -> d
    bar = Part("capsule", (handle_radius_m, handle_length_m / 2), tuple(bar_centre), quat_bar, rgba=wood)
    model = PartModel("spatula", (head, shank, bar), mass_kg=mass_kg, friction=1.0)
    corners = np.array([[sx * hx, sy * hy, 0.0] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0)])
    centre = start + grasp_s_m * d
    span = 0.02 * d[0]  # the region reaches 2 cm along the bar either way of the nominal grasp
    region = (
        np.array([centre[0] - span, -2.5 * handle_radius_m, centre[2] - 2.5 * handle_radius_m]),
        np.array([centre[0] + span, 2.5 * handle_radius_m, centre[2] + 2.5 * handle_radius_m]),
    )
    # Tool z down (-z_obj), jaws closing along y_obj (tool y), tool x = y x z = -x_obj.
    R = np.column_stack([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]])
    return Spatula(model, corners, start, d, handle_length_m, handle_radius_m, region, make_T(R, centre))


def frying_pan(
    inner_radius_m: float = 0.12,
    wall_m: float = 0.006,
    bottom_m: float = 0.006,
    rim_height_m: float = 0.038,
    segments: int = 24,
) -> Pan:
    """A shallow pan: a polygonal bottom, a rim of ``segments`` boxes (inner faces at the inner radius), a handle along +x.

    The bottom is ``segments / 2`` thin boxes crossing the axis, each ``2 pi / segments`` wide: their
    union is the regular polygon circumscribing the rim's outside. Boxes, not a cylinder: MuJoCo
    gives a box on a box several contact points, but a box on a cylinder one, on which a thin
    spatula head dropped into the pan rocks and is thrown out.
    """
    iron, dark = (0.22, 0.22, 0.24, 1.0), (0.1, 0.1, 0.1, 1.0)
    outer = inner_radius_m + wall_m
    half_angle = np.pi / segments
    bottom = tuple(
        Part("box", (outer * np.cos(half_angle), outer * np.sin(half_angle), bottom_m / 2), (0.0, 0.0, bottom_m / 2),
             tuple(float(c) for c in Rotation.from_euler("z", 2 * half_angle * k).as_quat()), rgba=iron)
        for k in range(segments // 2)
    )
    half_chord = outer * np.tan(np.pi / segments)  # the boxes' outer corners meet: no gaps in the wall
    z = bottom_m + rim_height_m / 2
    wall = []
    for k in range(segments):
        phi = 2 * np.pi * k / segments
        r = inner_radius_m + wall_m / 2
        quat = tuple(float(c) for c in Rotation.from_euler("z", phi).as_quat())
        wall.append(Part("box", (wall_m / 2, half_chord, rim_height_m / 2), (r * np.cos(phi), r * np.sin(phi), z), quat,
                         rgba=iron))
    handle = Part("box", (0.06, 0.012, 0.006), (outer + 0.055, 0.0, bottom_m + rim_height_m - 0.008), rgba=dark)
    model = PartModel("pan", (*bottom, *wall, handle), mass_kg=1.0)
    return Pan(model, inner_radius_m, bottom_m, bottom_m + rim_height_m)


@dataclass(frozen=True)
class Demonstration:
    """Parameters of one demonstration (seconds, metres, degrees)."""

    duration_s: float = 5.0
    fps: float = 30.0
    start_xy: tuple[float, float] = SPATULA_START_XY
    start_yaw_deg: float = 90.0  # handle towards +y
    lift_m: float = 0.10
    hover_m: float = 0.07  # the head this far above its end height before it is lowered
    end_yaw_deg: float = 90.0
    end_side_m: float = 0.0  # sideways offset of the head from the pan's axis (world x)
    release_clearance_m: float = 0.008  # the head's underside above the pan bottom at the end

    @property
    def n_frames(self) -> int:
        return int(round(self.duration_s * self.fps)) + 1


@dataclass(frozen=True)
class PlaceSpatulaTask:
    """Everything that defines one placement: models, placement, demonstration, scene (a ``SimTask``)."""

    spatula: Spatula
    pan: Pan
    demo: Demonstration
    pan_xy: tuple[float, float]
    seed: int
    name: str = SCENE_NAME
    robot: str = "sim-xarm7"
    release: bool = True
    command: str = COMMAND
    active: str = SPATULA
    camera: str = CAMERA

    @property
    def active_model(self):
        return self.spatula.model

    @property
    def fps(self) -> float:
        return self.demo.fps

    @property
    def T_world_spatula_start(self) -> np.ndarray:
        return spatula_pose_at(self, 0.0)

    @property
    def T_world_pan(self) -> np.ndarray:
        return make_T(t=(self.pan_xy[0], self.pan_xy[1], 0.0))

    def rest_spec(self):
        """The spoon rest: a block fixed to the table under the handle's end, its top touching the bar."""
        s = self.spatula
        T = self.T_world_spatula_start
        axis = T[:3, :3] @ s.handle_axis_obj(s.handle_length_m - 0.015) + T[:3, 3]
        half_along = 0.008
        v = s.handle_direction_obj
        # The bar's underside above the block's centre, lowered to where it crosses the block's near edge
        # (the bar rises along the block): the bar rests on that edge.
        top = axis[2] - s.handle_radius_m / v[0] - half_along * v[2] / v[0]
        half = (0.015, half_along, top / 2)
        model = PartModel(REST, (Part("box", half, (0.0, 0.0, top / 2), rgba=(0.6, 0.45, 0.3, 1.0)),), mass_kg=0.2)
        yaw = Rotation.from_euler("z", self.demo.start_yaw_deg - 90.0, degrees=True).as_matrix()
        return object_spec(model, make_T(yaw, (axis[0], axis[1], 0.0)), free=False)

    def scene(self, parked: bool = False) -> SceneSpec:
        """The xArm7 scene with the spatula (free), the pan and the rest (fixed), the side camera; ``parked``: arm turned away."""
        base = xarm7_scene(objects=[
            object_spec(self.spatula.model, self.T_world_spatula_start, free=True),
            object_spec(self.pan.model, self.T_world_pan, free=False),
            self.rest_spec(),
        ])
        camera = femto_bolt(CAMERA, look_at(eye=CAMERA_EYE, target=CAMERA_TARGET))
        return task_scene(base, camera, XARM7_PARKED_Q if parked else None)

    def demonstration_poses(self) -> np.ndarray:
        """T_world_spatula at every video frame, (N, 4, 4)."""
        return np.array([spatula_pose_at(self, k / self.demo.fps) for k in range(self.demo.n_frames)])

    def demonstration(self) -> dict[str, np.ndarray]:
        return {SPATULA: self.demonstration_poses()}

    def grasp_hint(self) -> GraspHint:
        return GraspHint("handle", self.spatula.handle_region_obj, self.spatula.T_obj_handle_grasp, HANDLE_GRASP_CONFIG)

    def check(self, world) -> "SpatulaCheck":
        return head_in_pan(world, self)


def place_spatula_task(seed: int = 0, robot: str = "sim-xarm7") -> PlaceSpatulaTask:
    """The placement; seed 0 is the nominal demonstration, others jitter start, timing and end placement."""
    if robot != "sim-xarm7":
        raise ValueError(f"place_spatula: no scene for {robot!r} (known: sim-xarm7)")
    demo = Demonstration()
    if seed != 0:
        rng = np.random.default_rng(seed)
        x0, y0 = SPATULA_START_XY
        demo = dataclasses.replace(
            demo,
            duration_s=float(rng.uniform(4.5, 5.5)),
            start_xy=(x0 + float(rng.uniform(-0.01, 0.01)), y0 + float(rng.uniform(-0.01, 0.01))),
            start_yaw_deg=90.0 + float(rng.uniform(-4.0, 4.0)),
            lift_m=float(rng.uniform(0.09, 0.11)),
            end_yaw_deg=90.0 + float(rng.uniform(-4.0, 4.0)),
            end_side_m=float(rng.uniform(-0.01, 0.01)),
            release_clearance_m=float(rng.uniform(0.006, 0.010)),
        )
    return PlaceSpatulaTask(spatula(), frying_pan(), demo, PAN_XY, seed)


def _end_pose(task: PlaceSpatulaTask) -> np.ndarray:
    """T_world_spatula at the end: head flat over the pan bottom, the handle just clear of the rim's inner edge.

    In the handle's vertical plane the rim's inner top edge E must lie one bar radius plus
    the clearance below the bar's axis: (x_E - a_x) sin(angle) - (h_E - a_z) cos(angle) =
    r + c, with a the axis start and h_E the rim height over the head's underside. The
    edge lies sqrt(R^2 - u^2) along the handle from the pan's axis (u the sideways offset),
    so the head's centre sits at sqrt(R^2 - u^2) - x_E along the handle from the axis.
    """
    d, s, pan = task.demo, task.spatula, task.pan
    c = d.release_clearance_m
    a, v = s.handle_start_obj, s.handle_direction_obj
    rim_above_head = pan.rim_top_z_m - (pan.bottom_z_m + c)
    x_edge = a[0] + (s.handle_radius_m + c + (rim_above_head - a[2]) * v[0]) / v[2]
    along = np.sqrt(pan.inner_radius_m ** 2 - d.end_side_m ** 2) - x_edge
    yaw = np.deg2rad(d.end_yaw_deg)
    e_handle, e_side = np.array([np.cos(yaw), np.sin(yaw)]), np.array([np.sin(yaw), -np.cos(yaw)])
    xy = np.asarray(task.pan_xy) + along * e_handle + d.end_side_m * e_side
    R = Rotation.from_euler("z", d.end_yaw_deg, degrees=True).as_matrix()
    return make_T(R, (xy[0], xy[1], pan.bottom_z_m + c))


def spatula_pose_at(task: PlaceSpatulaTask, t: float) -> np.ndarray:
    """T_world_spatula at time t: lift, carry over the pan (to the hover height), lower, hold."""
    d = task.demo
    T = d.duration_s
    lift = quintic(t / (0.25 * T))
    carry = quintic((t - 0.2 * T) / (0.4 * T))
    lower = quintic((t - 0.58 * T) / (0.27 * T))
    end = _end_pose(task)[:3, 3]
    start = np.array([d.start_xy[0], d.start_xy[1], 0.0])
    p = start + np.array([0.0, 0.0, d.lift_m * lift])
    p[:2] = p[:2] + carry * (end[:2] - p[:2])
    p[2] = (1.0 - carry) * p[2] + carry * (end[2] + d.hover_m)
    p[2] = (1.0 - lower) * p[2] + lower * end[2]
    yaw = d.start_yaw_deg + carry * (d.end_yaw_deg - d.start_yaw_deg)
    return make_T(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), p)


@dataclass(frozen=True)
class SpatulaCheck:
    """The success check's measurements (m): the head's centre, its distance to the pan's axis and height over the bottom."""

    success: bool
    head_centre_world: np.ndarray
    head_to_pan_axis_m: float
    head_above_pan_bottom_m: float  # the head's underside at its centre, over the pan's inside floor
    corner_radius_max_m: float  # the farthest head corner from the pan's axis (horizontal)
    corner_below_rim_m: float  # the highest head corner's depth below the rim's top (> 0: below)
    inner_radius_m: float

    def to_dict(self) -> dict:
        return {
            "success": self.success,
            "head_centre_world_m": np.round(self.head_centre_world, 4).tolist(),
            "head_to_pan_axis_m": round(self.head_to_pan_axis_m, 4),
            "head_above_pan_bottom_m": round(self.head_above_pan_bottom_m, 4),
            "head_corner_radius_max_m": round(self.corner_radius_max_m, 4),
            "head_corner_below_rim_m": round(self.corner_below_rim_m, 4),
            "pan_inner_radius_m": round(self.inner_radius_m, 4),
        }

    def summary(self) -> str:
        return (f"head {self.head_to_pan_axis_m * 1e3:.0f} mm from the pan's axis (corners within "
                f"{self.corner_radius_max_m * 1e3:.0f} of {self.inner_radius_m * 1e3:.0f} mm), "
                f"{self.head_above_pan_bottom_m * 1e3:.0f} mm above the pan bottom")


def check_spatula(task: PlaceSpatulaTask, T_world_spatula: np.ndarray, T_world_pan: np.ndarray | None = None) -> SpatulaCheck:
    """Every head corner inside the pan's inner radius, below the rim's top, not below the bottom (given poses)."""
    T_pan = task.T_world_pan if T_world_pan is None else T_world_pan
    axis, pan = T_pan[:3, 3], task.pan
    corners = task.spatula.head_corners_obj @ T_world_spatula[:3, :3].T + T_world_spatula[:3, 3]
    centre = T_world_spatula[:3, 3].copy()
    radius = np.linalg.norm(corners[:, :2] - axis[:2], axis=1)
    bottom, rim = axis[2] + pan.bottom_z_m, axis[2] + pan.rim_top_z_m
    below_rim = float(rim - corners[:, 2].max())
    lowest = float(corners[:, 2].min() - bottom)
    ok = bool(radius.max() <= pan.inner_radius_m and below_rim > 0.0 and lowest >= -BOTTOM_TOLERANCE_M)
    return SpatulaCheck(ok, centre, float(np.linalg.norm(centre[:2] - axis[:2])), float(centre[2] - bottom),
                        float(radius.max()), below_rim, pan.inner_radius_m)


def head_in_pan(world, task: PlaceSpatulaTask) -> SpatulaCheck:
    """The task's success check on a simulated world (``SimWorld``): the spatula and pan as they are now."""
    return check_spatula(task, world.object_pose(SPATULA), world.object_pose(PAN))
