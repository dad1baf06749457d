"""Scene description and the MuJoCo model built from it.

A :class:`SceneSpec` lists a table, the arms (each a :class:`RobotDescription`
placed in the world), objects made of primitive or mesh geoms, cameras with
pinhole intrinsics (fixed in the world, or :class:`MountedCameraSpec` on a body
such as the wrist) and decals (:class:`DecalSpec`: flat textured prints such as
a calibration board, on a body or in the world). :func:`build_model` turns it
into an ``MjModel`` through ``MjSpec`` and returns a :class:`SceneIndex` of the
ids the simulation needs.

World frame: z up, the table top at z = 0.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import mujoco
import numpy as np

from rigvid.drivers.description import RobotDescription
from rigvid.drivers.frames import T_GLCAM_CVCAM, make_T, to_pos_quat
from rigvid.drivers.hal import CameraIntrinsics

# Collision filtering (MuJoCo collides a, b when a.contype & b.conaffinity or b.contype & a.conaffinity).
# Robot geoms collide with the world and objects but not with each other (the arm's own limits keep
# it clear of itself); objects and the table collide with everything.
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
WORLD_CONTYPE, WORLD_CONAFFINITY = 1, 3
#: Geom groups: MuJoCo's renderer shows 0-2 by default, so collision geoms go to 3 (hidden).
VISUAL_GROUP, COLLISION_GROUP = 1, 3

_SHAPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
    "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
    "mesh": mujoco.mjtGeom.mjGEOM_MESH,
}


def _wxyz(quat_xyzw) -> list[float]:
    x, y, z, w = quat_xyzw
    return [w, x, y, z]


@dataclass
class GeomSpec:
    """One geom of an object. Sizes follow MuJoCo: box half-extents; cylinder (radius, half-height); sphere (radius,)."""

    shape: str
    size: tuple = (0.02, 0.02, 0.02)
    pos: tuple = (0.0, 0.0, 0.0)
    quat: tuple = (0.0, 0.0, 0.0, 1.0)  # xyzw, in the object frame
    rgba: tuple = (0.8, 0.3, 0.2, 1.0)
    mesh_file: str | None = None
    mesh_scale: float = 1.0  # mesh units to metres


@dataclass
class ObjectSpec:
    """A rigid object: a free body (moved by physics) or fixed to the world."""

    name: str
    geoms: list[GeomSpec]
    pos: tuple = (0.0, 0.0, 0.0)
    quat: tuple = (0.0, 0.0, 0.0, 1.0)  # xyzw
    mass: float = 0.2  # kg, spread over the geoms by volume
    friction: float = 1.0
    free: bool = True

    @classmethod
    def box(cls, name: str, half_extents, pos, rgba=(0.8, 0.3, 0.2, 1.0), **kw) -> "ObjectSpec":
        return cls(name, [GeomSpec("box", tuple(half_extents), rgba=rgba)], pos=tuple(pos), **kw)


@dataclass
class CameraSpec:
    """A pinhole camera with square pixels and the principal point at the image centre.

    MuJoCo renders with OpenGL, whose pixel (i, j) covers [i, i+1); OpenCV puts pixel
    centres at integers, so the optical axis lands on (W/2 - 0.5, H/2 - 0.5).
    """

    name: str
    T_world_cam: np.ndarray  # OpenCV optical frame
    width: int = 640
    height: int = 360
    fy: float = 374.0  # pixels

    @property
    def intrinsics(self) -> CameraIntrinsics:
        K = np.array([[self.fy, 0.0, self.width / 2 - 0.5], [0.0, self.fy, self.height / 2 - 0.5], [0.0, 0.0, 1.0]])
        return CameraIntrinsics(K=K, width=self.width, height=self.height)

    @property
    def fovy_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan(self.height / 2.0 / self.fy)))


#: The pose of a camera that has no fixed world pose (a mounted camera): all NaN, so misuse shows.
NO_WORLD_POSE = np.full((4, 4), np.nan)


@dataclass
class MountedCameraSpec(CameraSpec):
    """A camera fixed to a body of the scene (e.g. ``"arm/tcp"`` for a wrist camera).

    Its pose is ``T_body_cam`` (OpenCV optical frame in the body frame); ``T_world_cam`` has
    no meaning and is :data:`NO_WORLD_POSE`. The live pose is :func:`camera_pose`.
    """

    body: str = ""
    T_body_cam: np.ndarray = field(default_factory=lambda: np.eye(4))

    @classmethod
    def on(cls, name: str, body: str, T_body_cam: np.ndarray, width: int = 640, height: int = 480,
           fy: float = 450.0) -> "MountedCameraSpec":
        return cls(name, NO_WORLD_POSE.copy(), width=width, height=height, fy=fy, body=body,
                   T_body_cam=np.asarray(T_body_cam, float))


#: Decal textures are padded to multiples of this many texels. OpenGL builds each mipmap
#: level by 2x2 averaging and drops the last row/column of an odd-sized level, which shifts
#: the pattern in that level (measured: a 0.08 % scale error of a 1100 x 1500 texel board
#: seen at ~1 m); with sides that are multiples of 64 the first six levels are exact.
DECAL_TEXEL_ALIGN = 64


@dataclass
class DecalSpec:
    """A flat print: an image on a thin rectangle, fixed to a body or to the world (visual only).

    Decal frame: origin at the image's top-left corner (the outer edge of pixel (0, 0)),
    x along the image columns, y along the rows (down), z into the surface, so the printed
    face is seen from -z. The image (H x W grey or H x W x 3 RGB, uint8) covers exactly
    ``size_m`` = (width, height) metres: pixel (i, j) spans x in [j, j+1) * width / W and
    y in [i, i+1) * height / H. ``T_parent_decal`` places it in ``parent`` (a body name such
    as ``"arm/tcp"``; None = the world). ``backing_m`` > 0 adds a plain plate of that
    thickness behind the print (at z > 0), ``mass_kg`` its mass when on a body.
    ``meta`` is free for whoever builds the decal (e.g. the board it shows).
    Nothing collides with a decal.
    """

    name: str
    image: np.ndarray
    size_m: tuple[float, float]
    T_parent_decal: np.ndarray
    parent: str | None = None
    backing_m: float = 0.0
    backing_rgba: tuple = (0.25, 0.25, 0.25, 1.0)
    mass_kg: float = 0.05
    meta: dict = field(default_factory=dict)

    @property
    def face_geom(self) -> str:
        """Name of the textured geom (MuJoCo re-centres meshes, so its frame is not the decal frame)."""
        return f"{self.name}/face"

    @property
    def frame_site(self) -> str:
        """Name of the site at the decal frame (read its pose with :func:`site_pose`)."""
        return f"{self.name}/frame"


@dataclass
class ArmPlacement:
    key: str  # "arm" for single-arm robots; "left"/"right" for a bimanual pair
    description: RobotDescription
    T_world_base: np.ndarray
    q_init: np.ndarray | None = None


@dataclass
class TableSpec:
    half_extents: tuple = (0.6, 0.8, 0.02)
    center_xy: tuple = (0.3, 0.0)
    rgba: tuple = (0.55, 0.45, 0.35, 1.0)


@dataclass
class SceneSpec:
    arms: list[ArmPlacement]
    objects: list[ObjectSpec] = field(default_factory=list)
    cameras: list[CameraSpec] = field(default_factory=list)
    table: TableSpec | None = field(default_factory=TableSpec)
    timestep: float = 0.001  # s; 1 kHz physics under a 250 Hz command stream
    decals: list[DecalSpec] = field(default_factory=list)


@dataclass
class ArmIndex:
    """Where one arm lives in the compiled model."""

    key: str
    description: RobotDescription
    T_world_base: np.ndarray
    qpos_adr: np.ndarray
    dof_adr: np.ndarray
    actuators: np.ndarray
    finger_qpos_adr: np.ndarray
    finger_actuators: np.ndarray
    pad_geoms: tuple[np.ndarray, np.ndarray]
    tcp_body: int
    body_ids: np.ndarray
    #: Velocity feed-forward gain kv/kp per joint (s): ctrl = q_ref + ff * dq_ref.
    ff_gain: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class SceneIndex:
    arms: dict[str, ArmIndex]
    objects: dict[str, int]  # name -> body id
    object_qpos_adr: dict[str, int]  # name -> qpos address of its free joint (free objects only)
    cameras: dict[str, CameraSpec]


def _urdf_for_mujoco(description: RobotDescription) -> str:
    """The description's URDF with MuJoCo compiler options: keep fixed links as bodies, keep visuals, keep mesh paths."""
    options = '<mujoco><compiler strippath="false" fusestatic="false" discardvisual="false"/></mujoco>'
    return re.sub(r"(<robot\b[^>]*>)", r"\1" + options, description.urdf, count=1)


def _robot_spec(description: RobotDescription) -> mujoco.MjSpec:
    spec = mujoco.MjSpec.from_string(_urdf_for_mujoco(description))
    tuning = description.sim
    for geom in spec.geoms:
        if geom.contype:  # URDF collision geom
            geom.group, geom.contype, geom.conaffinity = COLLISION_GROUP, ROBOT_CONTYPE, ROBOT_CONAFFINITY
            geom.condim, geom.friction = 4, [1.0, 0.01, 0.0001]
        else:
            geom.group = VISUAL_GROUP
    pads = set(description.gripper.pad_links) if description.gripper else set()
    for geom in spec.geoms:
        if geom.parent.name in pads and geom.contype:
            geom.friction = [1.5, 0.02, 0.0002]
            geom.priority = 1  # the pads' friction wins over the object's
    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0  # servo drives compensate gravity
    for joint in spec.joints:
        damping = np.zeros(np.size(joint.damping))  # MuJoCo >= 4 stores damping as a polynomial
        if joint.name in description.arm_joints:
            # The drive compensates joint friction; its emulated inertia is the armature.
            joint.frictionloss = 0.0
            joint.armature = tuning.armature
        else:
            damping[0] = 5.0  # N*s/m on the fingers: no ringing when they close
        joint.damping = damping
    return spec


def _add_arm(spec: mujoco.MjSpec, placement: ArmPlacement) -> None:
    desc = placement.description
    child = _robot_spec(desc)
    pos, quat = to_pos_quat(placement.T_world_base)
    frame = spec.worldbody.add_frame(pos=pos, quat=_wxyz(quat))
    spec.attach(child, prefix=f"{placement.key}/", frame=frame)
    efforts = _urdf_efforts(desc)
    for joint in desc.arm_joints:
        act = spec.add_actuator(name=f"{placement.key}/{joint}", target=f"{placement.key}/{joint}")
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=desc.sim.kp, kv=1.0)  # kv is set per joint from the inertia after compiling
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-efforts[joint], efforts[joint]]
    if desc.gripper:
        for joint in desc.gripper.finger_joints:
            act = spec.add_actuator(name=f"{placement.key}/{joint}", target=f"{placement.key}/{joint}")
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            act.set_to_position(kp=2000.0, kv=40.0)
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-desc.gripper.max_force, desc.gripper.max_force]


def _urdf_efforts(description: RobotDescription) -> dict[str, float]:
    import xml.etree.ElementTree as ET

    root = ET.fromstring(description.urdf)
    return {j.get("name"): float(j.find("limit").get("effort")) for j in root.findall("joint") if j.find("limit") is not None}


def _add_object(spec: mujoco.MjSpec, obj: ObjectSpec) -> None:
    body = spec.worldbody.add_body(name=obj.name, pos=list(obj.pos), quat=_wxyz(obj.quat))
    if obj.free:
        body.add_freejoint(name=f"{obj.name}/free")
    volumes = [_geom_volume(g) for g in obj.geoms]
    total = sum(volumes)
    for i, g in enumerate(obj.geoms):
        geom = body.add_geom(
            name=f"{obj.name}/g{i}", type=_SHAPES[g.shape], pos=list(g.pos), quat=_wxyz(g.quat), rgba=list(g.rgba)
        )
        if g.shape == "mesh":
            mesh = spec.add_mesh(name=f"{obj.name}/mesh{i}", file=g.mesh_file)
            mesh.scale = [g.mesh_scale] * 3
            geom.meshname = mesh.name
        else:
            geom.size = list(g.size) + [0.0] * (3 - len(g.size))
        geom.mass = obj.mass * volumes[i] / total if total > 0 else obj.mass / len(obj.geoms)
        geom.friction = [obj.friction, 0.01, 0.0001]
        geom.condim = 4
        geom.contype, geom.conaffinity = WORLD_CONTYPE, WORLD_CONAFFINITY


def _geom_volume(g: GeomSpec) -> float:
    s = g.size
    if g.shape == "box":
        return 8.0 * s[0] * s[1] * s[2]
    if g.shape == "cylinder":
        return np.pi * s[0] ** 2 * 2.0 * s[1]
    if g.shape == "sphere":
        return 4.0 / 3.0 * np.pi * s[0] ** 3
    if g.shape == "capsule":
        return np.pi * s[0] ** 2 * (2.0 * s[1] + 4.0 / 3.0 * s[0])
    return 0.0  # meshes: split mass equally


def _add_camera(spec: mujoco.MjSpec, cam: CameraSpec) -> None:
    if isinstance(cam, MountedCameraSpec):
        parent = _body(spec, cam.body, f"camera {cam.name!r}")
        pos, quat = to_pos_quat(cam.T_body_cam @ T_GLCAM_CVCAM)
        parent.add_camera(name=cam.name, pos=pos, quat=_wxyz(quat), fovy=cam.fovy_deg)
        return
    pos, quat = to_pos_quat(cam.T_world_cam @ T_GLCAM_CVCAM)  # MuJoCo cameras look along -z, y up
    spec.worldbody.add_camera(name=cam.name, pos=pos, quat=_wxyz(quat), fovy=cam.fovy_deg)


def _body(spec: mujoco.MjSpec, name: str | None, what: str):
    """The worldbody (name None) or the named body; ValueError naming ``what`` if it does not exist."""
    if name is None:
        return spec.worldbody
    body = spec.body(name)
    if body is None:
        raise ValueError(f"{what}: no body {name!r} in the scene (arm bodies are prefixed, e.g. 'arm/tcp')")
    return body


def _padded_rgb(image: np.ndarray, align: int = DECAL_TEXEL_ALIGN) -> np.ndarray:
    """The image as H' x W' x 3 uint8, H' and W' multiples of ``align``, padded by repeating its last row/column."""
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"decal image must be H x W or H x W x 3 uint8, got {img.shape} {img.dtype}")
    rgb = np.repeat(img[:, :, None], 3, axis=2) if img.ndim == 2 else img
    h, w = rgb.shape[:2]
    pad_h, pad_w = -h % align, -w % align
    return np.pad(rgb, ((0, pad_h), (0, pad_w), (0, 0)), mode="edge")


def _add_decal(spec: mujoco.MjSpec, decal: DecalSpec) -> None:
    """Texture, material and a textured quad (+ optional backing plate) for one decal.

    The quad's texture coordinates (u, v) run over [0, W/W'] x [0, H/H'] of the padded
    texture (row 0 of the data is v = 0), so the unpadded image spans the quad exactly.
    Its triangles wind counter-clockwise seen from -z (the printed face).
    """
    parent = _body(spec, decal.parent, f"decal {decal.name!r}")
    w, h = (float(v) for v in decal.size_m)
    if not (w > 0 and h > 0):
        raise ValueError(f"decal {decal.name!r}: size must be positive metres, got {decal.size_m}")
    rgb = _padded_rgb(decal.image)
    img_h, img_w = np.asarray(decal.image).shape[:2]
    tex = spec.add_texture(name=f"{decal.name}/texture", type=mujoco.mjtTexture.mjTEXTURE_2D,
                           width=rgb.shape[1], height=rgb.shape[0], nchannel=3)
    tex.data = rgb.tobytes()
    mat = spec.add_material(name=f"{decal.name}/material", rgba=[1.0, 1.0, 1.0, 1.0], specular=0.0, shininess=0.0,
                            reflectance=0.0)
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
    u, v = img_w / rgb.shape[1], img_h / rgb.shape[0]
    mesh = spec.add_mesh(name=f"{decal.name}/mesh")
    mesh.uservert = [0.0, 0.0, 0.0, w, 0.0, 0.0, w, h, 0.0, 0.0, h, 0.0]
    mesh.usertexcoord = [0.0, 0.0, u, 0.0, u, v, 0.0, v]
    mesh.userface = [0, 2, 1, 0, 3, 2]
    mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
    on_body = decal.parent is not None
    pos, quat = to_pos_quat(decal.T_parent_decal)
    parent.add_geom(name=decal.face_geom, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=mesh.name, material=mat.name,
                    pos=pos, quat=_wxyz(quat), contype=0, conaffinity=0, group=VISUAL_GROUP,
                    mass=1e-6 if on_body else 0.0)
    parent.add_site(name=decal.frame_site, pos=pos, quat=_wxyz(quat), group=COLLISION_GROUP)  # hidden
    if decal.backing_m > 0:
        gap = 5e-4  # the plate's front face sits this far behind the print (no depth fighting)
        centre = make_T(t=(w / 2, h / 2, gap + decal.backing_m / 2))
        pos, quat = to_pos_quat(decal.T_parent_decal @ centre)
        parent.add_geom(name=f"{decal.name}/backing", type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=[w / 2, h / 2, decal.backing_m / 2], pos=pos, quat=_wxyz(quat),
                        rgba=list(decal.backing_rgba), contype=0, conaffinity=0, group=VISUAL_GROUP,
                        mass=decal.mass_kg if on_body else 0.0)


def camera_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    """T_world_cam (OpenCV optical frame) of camera ``name`` in ``data`` (after kinematics/camlight)."""
    cam = model.camera(name).id
    T_world_glcam = make_T(data.cam_xmat[cam].reshape(3, 3).copy(), data.cam_xpos[cam].copy())
    return T_world_glcam @ T_GLCAM_CVCAM


def site_pose(model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
    """T_world_site of site ``name`` in ``data`` (e.g. a decal's frame site)."""
    s = model.site(name).id
    return make_T(data.site_xmat[s].reshape(3, 3).copy(), data.site_xpos[s].copy())


def _add_environment(spec: mujoco.MjSpec, scene: SceneSpec) -> None:
    spec.option.timestep = scene.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = 10.0  # stiffer friction constraints: what grasping needs
    # Soft contacts let a held object creep under a sustained load (a tilted can turned ~14 deg in
    # the grasp over a pour); the noslip post-solver removes that creep at little cost.
    spec.option.noslip_iterations = 5
    spec.visual.global_.offwidth = max([c.width for c in scene.cameras] + [1280])
    spec.visual.global_.offheight = max([c.height for c in scene.cameras] + [720])
    spec.visual.map.znear = 0.01  # as a fraction of the model extent; keeps near objects in view
    spec.worldbody.add_light(name="key", pos=[0.5, -0.5, 2.0], dir=[0.0, 0.3, -1.0], castshadow=False)
    spec.worldbody.add_light(name="fill", pos=[-0.5, 0.8, 1.5], dir=[0.3, -0.5, -1.0], castshadow=False)
    if scene.table is not None:
        t = scene.table
        hz = t.half_extents[2]
        spec.worldbody.add_geom(
            name="table",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=list(t.half_extents),
            pos=[t.center_xy[0], t.center_xy[1], -hz],
            rgba=list(t.rgba),
            contype=WORLD_CONTYPE,
            conaffinity=WORLD_CONAFFINITY,
            condim=4,
        )


def build_model(scene: SceneSpec) -> tuple[mujoco.MjModel, SceneIndex]:
    spec = mujoco.MjSpec()
    _add_environment(spec, scene)
    for placement in scene.arms:
        _add_arm(spec, placement)
    for obj in scene.objects:
        _add_object(spec, obj)
    for decal in scene.decals:
        _add_decal(spec, decal)
    for cam in scene.cameras:
        _add_camera(spec, cam)
    model = spec.compile()
    index = _index(model, scene)
    _tune_drives(model, index)
    return model, index


def _index(model: mujoco.MjModel, scene: SceneSpec) -> SceneIndex:
    arms = {}
    for p in scene.arms:
        d, k = p.description, p.key
        joint_ids = [model.joint(f"{k}/{j}").id for j in d.arm_joints]
        fingers = [model.joint(f"{k}/{j}").id for j in d.gripper.finger_joints] if d.gripper else []
        pads = tuple(
            np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] == model.body(f"{k}/{link}").id and model.geom_contype[g]])
            for link in d.gripper.pad_links
        ) if d.gripper else (np.zeros(0, int), np.zeros(0, int))
        root = model.body(f"{k}/{d.base_link}").id
        arms[k] = ArmIndex(
            key=k,
            description=d,
            T_world_base=np.asarray(p.T_world_base, float),
            qpos_adr=model.jnt_qposadr[joint_ids].copy(),
            dof_adr=model.jnt_dofadr[joint_ids].copy(),
            actuators=np.array([model.actuator(f"{k}/{j}").id for j in d.arm_joints]),
            finger_qpos_adr=model.jnt_qposadr[fingers].copy() if fingers else np.zeros(0, int),
            finger_actuators=np.array([model.actuator(f"{k}/{j}").id for j in d.gripper.finger_joints]) if d.gripper else np.zeros(0, int),
            pad_geoms=pads,
            tcp_body=model.body(f"{k}/{d.tcp_frame}").id,
            body_ids=np.array([b for b in range(model.nbody) if _is_descendant(model, b, root)]),
        )
    objects = {o.name: model.body(o.name).id for o in scene.objects}
    qadr = {o.name: int(model.jnt_qposadr[model.joint(f"{o.name}/free").id]) for o in scene.objects if o.free}
    return SceneIndex(arms=arms, objects=objects, object_qpos_adr=qadr, cameras={c.name: c for c in scene.cameras})


def _is_descendant(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = model.body_parentid[body]
    return False


def _tune_drives(model: mujoco.MjModel, index: SceneIndex) -> None:
    """Critically damp each joint drive for the inertia it sees at the arm's home configuration.

    kv_i = 2 * zeta * sqrt(kp * M_ii(q_home)). The same ratio kv/kp is the velocity
    feed-forward gain, so a drive tracking q_ref(t) with dq_ref has no velocity lag.
    """
    data = mujoco.MjData(model)
    for arm in index.arms.values():
        data.qpos[arm.qpos_adr] = arm.description.home_q
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    for arm in index.arms.values():
        kp, zeta = arm.description.sim.kp, arm.description.sim.damping_ratio
        inertia = M[arm.dof_adr, arm.dof_adr]
        kv = 2.0 * zeta * np.sqrt(kp * inertia)
        model.actuator_biasprm[arm.actuators, 2] = -kv
        arm.ff_gain = kv / kp
