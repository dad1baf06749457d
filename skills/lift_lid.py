"""The lift-lid task as data: a cooking pot with a free lid, a top camera, a human-like lift of the lid, the check.

World frame (z up, table top at z = 0, the xArm7 base at the origin, x forward): a cooking
pot is fixed to the table about 0.45 m in front of the robot. Its wall is a ring of
``WALL_SEGMENTS`` boxes on a bottom disk, so the lid rests on a real rim (contacts on every
segment) and falls into or off the pot when let go. The free lid (object frame: bottom
centre, z up) is a thin disk that overhangs the rim by 1 cm, with a raised rectangular
panel along x, a steam vent at +x and two lugs on its edge at +-y, and an upright round knob
(a vertical capsule) in the middle. The panel's edges and the vent give the nearly round lid
a yaw that depth shows (a point-to-plane tracker slides freely about the axis of a round lid
and flips a two-fold one); the knob's sides are what the gripper closes on, from above along
world x, the wrist the pour task uses.

The top camera (a Femto Bolt at 640x360) looks down at the pot from above and in front of
it (from -y, 0.65 m away, 45 deg below the horizontal): the knob's sides at +-x, where
the jaws close, are on its silhouette, and lifting the lid is mostly a move towards the
camera (a large depth change, the cue the paper names for this task). Not steeper: the
gripper waiting above the knob before the grasp must stay clear of the lid in the image,
where the closed loop registers the lid (from 60 deg it hid half the lid and registration
slid 30 deg in yaw).

Demonstration (T_world_lid(t), quintic blends): rest on the rim, lift straight up by
``lift_m``, then move a little aside while rising the last bit, hold (the robot ends
holding the lid, ``release=False``). Seeds jitter the pot's position, the lid's yaw on it,
the timing, the lift height and the move aside.

Success (:func:`lid_lifted`): no MuJoCo contact between any lid geom and any pot geom,
and the lid's lowest point at least ``LIFT_MARGIN_M`` above the pot's rim (a lid that fell
onto the table beside the pot, or that hangs askew into it, does not count).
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
from rigvid.skills.grasp_sampler import GraspConfig
from rigvid.skills.objects import Part, PartModel, object_spec
from rigvid.skills.task import GraspHint, task_scene

COMMAND = "lift the lid off the pot"
SCENE_NAME = "lift_lid"
LID, POT, CAMERA = "lid", "pot", "top"

POT_XY = (0.45, 0.0)
#: Top camera: eye and look-at target (world, m), from -y and above the pot.
CAMERA_EYE = (0.45, -0.46, 0.58)
CAMERA_TARGET = (0.45, 0.0, 0.12)
#: Boxes approximating the pot's cylindrical wall (a closed ring: each box spans its arc).
WALL_SEGMENTS = 16
#: The lid counts as lifted when its lowest point is this far above the rim (m): clear of it, so a lid
#: resting on the rim (level with it, or pressed a little into it by the soft contact) never counts.
LIFT_MARGIN_M = 0.005
#: Sampler settings for the knob crop. The jaws close on the knob's sides, seen edge-on from the camera:
#: only a sub-pixel strip of each side faces within the default 26.6 deg friction cone of the closing
#: axis, so whether a pair is found depends on where the pixel grid falls. A 40 deg cone (friction 0.84;
#: the simulated pads have 1.5) finds one on every seed. Normals over 6 mm on a 1.5 mm voxel grid (the
#: knob is ~17 pixels across), and two supporting points between the fingers suffice.
KNOB_GRASP_CONFIG = GraspConfig(normal_radius_m=0.006, voxel_m=0.0015, min_support=2, friction_deg=40.0)


@dataclass(frozen=True)
class Pot:
    """The pot's model and the dimensions the task needs (metres, pot frame: bottom centre, z up)."""

    model: PartModel
    outer_radius_m: float
    rim_z_m: float  # height of the rim's top above the table


@dataclass(frozen=True)
class Lid:
    """The lid's model, its dimensions, the knob region and the nominal knob grasp (lid frame)."""

    model: PartModel
    radius_m: float
    knob_region_obj: tuple[np.ndarray, np.ndarray]  # (lo, hi) corners of a box around the knob
    T_obj_knob_grasp: np.ndarray  # tool z down onto the knob, jaws closing along x_obj
    knob_radius_m: float
    top_z_m: float  # the knob's top above the lid's bottom


def cooking_pot(outer_radius_m: float = 0.095, height_m: float = 0.11, wall_m: float = 0.008,
                bottom_m: float = 0.01) -> Pot:
    """A steel pot: a bottom disk and a ring of wall boxes whose top faces form the rim (a fixed object)."""
    steel, dark = (0.62, 0.64, 0.68, 1.0), (0.35, 0.36, 0.4, 1.0)
    bottom = Part("cylinder", (outer_radius_m, bottom_m / 2), (0.0, 0.0, bottom_m / 2), rgba=dark)
    r_mid = outer_radius_m - wall_m / 2
    half_arc = r_mid * np.tan(np.pi / WALL_SEGMENTS) + wall_m / 4  # overlap at the corners: no gaps
    wall_half = (wall_m / 2, half_arc, (height_m - bottom_m) / 2)
    walls = tuple(
        Part("box", wall_half, (r_mid * np.cos(a), r_mid * np.sin(a), bottom_m + wall_half[2]),
             tuple(float(c) for c in Rotation.from_euler("z", a).as_quat()), rgba=steel)
        for a in 2 * np.pi * np.arange(WALL_SEGMENTS) / WALL_SEGMENTS
    )
    side_handles = tuple(
        Part("box", (0.02, 0.03, 0.006), (s * (outer_radius_m + 0.018), 0.0, height_m - 0.02), rgba=dark)
        for s in (-1.0, 1.0)
    )
    return Pot(PartModel(POT, (bottom, *walls, *side_handles), mass_kg=1.5), outer_radius_m, height_m)


def pot_lid(radius_m: float = 0.105, thickness_m: float = 0.006, panel_half_m: tuple[float, float] = (0.07, 0.045),
            panel_m: float = 0.01, knob_radius_m: float = 0.015, knob_side_m: float = 0.03,
            mass_kg: float = 0.3) -> Lid:
    """A lid with a raised panel, an upright round knob, a steam vent and two lugs (see the module docstring)."""
    glass, dark = (0.55, 0.6, 0.62, 1.0), (0.12, 0.12, 0.14, 1.0)
    disk = Part("cylinder", (radius_m, thickness_m / 2), (0.0, 0.0, thickness_m / 2), rgba=glass)
    top = thickness_m + panel_m
    panel = Part("box", (*panel_half_m, panel_m / 2), (0.0, 0.0, thickness_m + panel_m / 2), rgba=glass)
    # The knob: a vertical capsule whose straight side starts 7 mm above the panel (its lower cap sunk into the lid).
    # The pads sink ~1 cm into what they squeeze (soft contacts, 25 N on 50 g fingers); on a capsule the contact
    # normal stays radial however deep they go, so the grip holds.
    side_lo = top + 0.007
    knob_z = side_lo + knob_side_m / 2
    knob = Part("capsule", (knob_radius_m, knob_side_m / 2), (0.0, 0.0, knob_z), rgba=dark)
    vent_x = 0.5 * (panel_half_m[0] + radius_m)
    vent = Part("cylinder", (0.007, 0.007), (vent_x, 0.0, thickness_m + 0.007), rgba=dark)
    lugs = tuple(
        Part("box", (0.015, 0.012, thickness_m / 2), (0.0, s * (radius_m + 0.008), thickness_m / 2), rgba=glass)
        for s in (-1.0, 1.0)
    )
    model = PartModel(LID, (disk, panel, knob, vent, *lugs), mass_kg=mass_kg, friction=1.0)
    knob_top = knob_z + knob_side_m / 2 + knob_radius_m
    reach = knob_radius_m + 0.005
    # Grasp centres (the contacts' midpoint) are kept within 10 mm of this box (frame0_grasp): its floor 26 mm
    # above the panel keeps the fingertips, 10 mm below the contacts, at least 6 mm off the lid; its top at the
    # end of the straight side keeps the cap out of the sampler's cloud, so the pads reach down the side.
    region = (np.array([-reach, -reach, top + 0.026]), np.array([reach, reach, side_lo + knob_side_m]))
    # Tool z down (-z_obj), jaws closing along -x_obj (tool y), tool x = y x z = -y_obj: the pour's wrist.
    # The TCP 28 mm above the panel: the fingertips (13 mm below it) 15 mm above the lid, the pads on the knob's side.
    R = np.column_stack([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    return Lid(model, radius_m, region, make_T(R, (0.0, 0.0, top + 0.028)), knob_radius_m, knob_top)


@dataclass(frozen=True)
class Demonstration:
    """Parameters of one demonstration (seconds, metres, degrees)."""

    duration_s: float = 4.0
    fps: float = 30.0
    pot_xy: tuple[float, float] = POT_XY
    lid_yaw_deg: float = 0.0  # the vent towards +x
    lift_m: float = 0.14  # straight up off the rim
    aside_xy: tuple[float, float] = (-0.04, -0.02)  # then this far aside (towards the robot and the camera)
    rise_m: float = 0.02  # rising this much more while moving aside

    @property
    def n_frames(self) -> int:
        return int(round(self.duration_s * self.fps)) + 1


@dataclass(frozen=True)
class LiftLidTask:
    """Everything that defines one lift-lid trial: models, placement, demonstration, scene (a ``SimTask``)."""

    lid: Lid
    pot: Pot
    demo: Demonstration
    seed: int
    name: str = SCENE_NAME
    robot: str = "sim-xarm7"
    release: bool = False
    command: str = COMMAND
    active: str = LID
    camera: str = CAMERA

    @property
    def active_model(self):
        return self.lid.model

    @property
    def fps(self) -> float:
        return self.demo.fps

    @property
    def T_world_pot(self) -> np.ndarray:
        return make_T(t=(self.demo.pot_xy[0], self.demo.pot_xy[1], 0.0))

    @property
    def T_world_lid_start(self) -> np.ndarray:
        return lid_pose_at(self, 0.0)

    def scene(self, parked: bool = False) -> SceneSpec:
        """The xArm7 scene: the pot (fixed), the lid (free, on the rim), the top camera; ``parked``: arm turned away."""
        base = xarm7_scene(objects=[
            object_spec(self.pot.model, self.T_world_pot, free=False),
            object_spec(self.lid.model, self.T_world_lid_start, free=True),
        ])
        camera = femto_bolt(CAMERA, look_at(eye=CAMERA_EYE, target=CAMERA_TARGET))
        return task_scene(base, camera, XARM7_PARKED_Q if parked else None)

    def demonstration_poses(self) -> np.ndarray:
        """T_world_lid at every video frame, (N, 4, 4)."""
        return np.array([lid_pose_at(self, k / self.demo.fps) for k in range(self.demo.n_frames)])

    def demonstration(self) -> dict[str, np.ndarray]:
        return {LID: self.demonstration_poses()}

    def grasp_hint(self) -> GraspHint:
        return GraspHint("knob", self.lid.knob_region_obj, self.lid.T_obj_knob_grasp, KNOB_GRASP_CONFIG)

    def check(self, world) -> "LidCheck":
        return lid_lifted(world, self)


def lift_lid_task(seed: int = 0, robot: str = "sim-xarm7") -> LiftLidTask:
    """The lift; seed 0 is the nominal demonstration, others jitter pot, yaw, timing, height and the move aside."""
    if robot != "sim-xarm7":
        raise ValueError(f"lift_lid: no scene for {robot!r} (known: sim-xarm7)")
    demo = Demonstration()
    if seed != 0:
        rng = np.random.default_rng(seed)
        aside = float(rng.uniform(0.03, 0.06))
        heading = np.deg2rad(float(rng.uniform(180.0, 240.0)))  # towards the robot and the camera
        demo = dataclasses.replace(
            demo,
            duration_s=float(rng.uniform(3.5, 4.5)),
            pot_xy=(POT_XY[0] + float(rng.uniform(-0.015, 0.015)), POT_XY[1] + float(rng.uniform(-0.015, 0.015))),
            lid_yaw_deg=float(rng.uniform(-15.0, 15.0)),
            lift_m=float(rng.uniform(0.12, 0.16)),
            aside_xy=(aside * float(np.cos(heading)), aside * float(np.sin(heading))),
            rise_m=float(rng.uniform(0.0, 0.03)),
        )
    return LiftLidTask(pot_lid(), cooking_pot(), demo, seed)


def lid_pose_at(task: LiftLidTask, t: float) -> np.ndarray:
    """T_world_lid at time t: rest, lift straight up, move aside while rising a little, hold."""
    d = task.demo
    T = d.duration_s
    lift = quintic((t - 0.08 * T) / (0.4 * T))
    aside = quintic((t - 0.4 * T) / (0.4 * T))
    p = np.array([d.pot_xy[0], d.pot_xy[1], task.pot.rim_z_m])
    p = p + np.array([d.aside_xy[0] * aside, d.aside_xy[1] * aside, d.lift_m * lift + d.rise_m * aside])
    return make_T(Rotation.from_euler("z", d.lid_yaw_deg, degrees=True).as_matrix(), p)


def lowest_point_z(model: PartModel, T_world_obj: np.ndarray) -> float:
    """The lowest world z of any part of the model at T_world_obj (exact for boxes, cylinders, capsules, spheres)."""
    lowest = np.inf
    for part in model.parts:
        T = T_world_obj @ part.T_obj_part
        R, c = T[:3, :3], T[:3, 3]
        if part.shape == "box":
            z = c[2] - float(np.abs(R[2, :]) @ np.asarray(part.size))
        elif part.shape == "cylinder":
            r, half = part.size[:2]
            a_z = R[2, 2]  # the axis' vertical component
            z = c[2] - half * abs(a_z) - r * np.sqrt(max(0.0, 1.0 - a_z * a_z))
        elif part.shape == "capsule":
            r, half = part.size[:2]
            z = c[2] - half * abs(R[2, 2]) - r
        else:  # sphere
            z = c[2] - part.size[0]
        lowest = min(lowest, float(z))
    return lowest


@dataclass(frozen=True)
class LidCheck:
    """The success check's measurements: lid-pot contacts, the lid's lowest point above the rim (m)."""

    success: bool
    contacts: int
    above_rim_m: float
    lid_world: np.ndarray  # the lid's origin (bottom centre), world

    def to_dict(self) -> dict:
        return {
            "success": self.success,
            "lid_pot_contacts": self.contacts,
            "lid_above_rim_m": round(self.above_rim_m, 4),
            "lid_world_m": np.round(self.lid_world, 4).tolist(),
        }

    def summary(self) -> str:
        touching = "touching the pot" if self.contacts else "not touching the pot"
        return f"lid {touching} ({self.contacts} contacts), lowest point {self.above_rim_m * 1e3:.0f} mm above the rim"


def check_lid(task: LiftLidTask, T_world_lid: np.ndarray, contacts: int,
              T_world_pot: np.ndarray | None = None) -> LidCheck:
    """Lifted: no lid-pot contact and the lid's lowest point at least LIFT_MARGIN_M above the rim."""
    T_pot = task.T_world_pot if T_world_pot is None else T_world_pot
    above = lowest_point_z(task.lid.model, T_world_lid) - (T_pot[2, 3] + task.pot.rim_z_m)
    return LidCheck(bool(contacts == 0 and above >= LIFT_MARGIN_M), contacts, float(above), T_world_lid[:3, 3].copy())


def lid_lifted(world, task: LiftLidTask) -> LidCheck:
    """The task's success check on a simulated world (``SimWorld``): the lid and its contacts as they are now."""
    return check_lid(task, world.object_pose(LID), len(world.contacts_between(LID, POT)), world.object_pose(POT))
