"""Robot descriptions: one URDF per robot, the single source of truth for kinematics and simulation.

A :class:`RobotDescription` holds the URDF text (mesh paths resolved to absolute
files), the arm's joints, frames and limits. pinocchio reads it for kinematics
(:meth:`RobotDescription.pinocchio_model`, gripper fingers locked); the MuJoCo
stand-in compiles the very same text for simulation, so the two cannot drift.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from rigvid.drivers.hal import JointLimits


@dataclass(frozen=True)
class GripperDescription:
    """A parallel-jaw gripper: two prismatic fingers, each moving half the jaw opening."""

    finger_joints: tuple[str, str]
    #: Joint value of each finger at zero jaw opening (m); opening = 2 * (q - finger_q_closed).
    finger_q_closed: float
    width_min: float
    width_max: float
    #: Maximum grip force per finger (N).
    max_force: float
    #: Links whose geometry touches the object (high friction in the sim).
    pad_links: tuple[str, str]
    #: How far the pads' tips lie beyond the TCP along the approach axis (m): grasp samplers put
    #: their grasp origin between the fingertips, a plan holds the TCP.
    fingertip_beyond_tcp_m: float = 0.0
    #: In the TCP frame: the approach (palm towards the fingertips) and the jaws' closing axis.
    approach_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    closing_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)

    @property
    def T_tcp_grasp(self) -> np.ndarray:
        """The grasp frame of grasp samplers (z approach, y closing, origin between the fingertips) in the TCP frame."""
        z, y = np.asarray(self.approach_axis, float), np.asarray(self.closing_axis, float)
        T = np.eye(4)
        T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
        T[:3, 3] = self.fingertip_beyond_tcp_m * z
        return T

    def finger_q(self, width: float) -> float:
        return self.finger_q_closed + 0.5 * float(np.clip(width, self.width_min, self.width_max))

    def width(self, finger_q: float) -> float:
        return 2.0 * (finger_q - self.finger_q_closed)


@dataclass(frozen=True)
class SimTuning:
    """How the MuJoCo stand-in emulates the arm's servo drives (see sim_backends/world.py)."""

    kp: float  # N*m/rad, position gain of each joint drive
    damping_ratio: float  # of the drive, relative to the joint's reflected inertia
    armature: float  # kg*m^2, reflected rotor inertia added to each joint


@dataclass(frozen=True)
class RobotDescription:
    name: str
    urdf: str
    #: Where the model comes from, for `rigvid robots` and the docs.
    source: str
    arm_joints: tuple[str, ...]
    base_link: str
    flange_frame: str
    tcp_frame: str
    limits: JointLimits
    control_rate_hz: float
    home_q: np.ndarray
    gripper: GripperDescription | None
    sim: SimTuning
    #: Extra frames worth knowing by name (e.g. camera mounts); name -> parent link.
    notes: dict = field(default_factory=dict)

    @property
    def dof(self) -> int:
        return len(self.arm_joints)

    @cached_property
    def pinocchio_model(self):
        """The arm's kinematic model in pinocchio: arm joints only, gripper fingers locked closed."""
        import pinocchio as pin

        full = pin.buildModelFromXML(self.urdf)
        lock = [full.getJointId(j) for j in (self.gripper.finger_joints if self.gripper else ())]
        q_ref = pin.neutral(full)
        for j in lock:
            q_ref[full.joints[j].idx_q] = self.gripper.finger_q_closed
        model = pin.buildReducedModel(full, lock, q_ref) if lock else full
        names = tuple(model.names[1:])
        if names != self.arm_joints:
            raise ValueError(f"{self.name}: pinocchio joints {names} differ from the description's {self.arm_joints}")
        return model


def limits_from_urdf(urdf: str, joints: tuple[str, ...], a_max, j_max) -> JointLimits:
    """Position and velocity limits as the URDF states them; acceleration and jerk (absent in URDF) given."""
    import xml.etree.ElementTree as ET

    root = ET.fromstring(urdf)
    by_name = {j.get("name"): j for j in root.findall("joint")}  # top level only (not ros2_control)
    q_min, q_max, v_max = [], [], []
    for name in joints:
        lim = by_name[name].find("limit")
        q_min.append(float(lim.get("lower")))
        q_max.append(float(lim.get("upper")))
        v_max.append(float(lim.get("velocity")))
    n = len(joints)
    return JointLimits(
        names=joints,
        q_min=np.array(q_min),
        q_max=np.array(q_max),
        v_max=np.array(v_max),
        a_max=np.broadcast_to(np.asarray(a_max, float), (n,)).copy(),
        j_max=np.broadcast_to(np.asarray(j_max, float), (n,)).copy(),
    )
