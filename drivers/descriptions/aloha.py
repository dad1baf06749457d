"""ALOHA follower arm: Interbotix ViperX 300 6DOF (vx300s) with its gripper.

The URDF beside this file is authored from the kinematic facts in
shared/reference/hardware.md (simple geometry, approximate inertias).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rigvid.drivers.description import GripperDescription, RobotDescription, SimTuning, limits_from_urdf
from rigvid.drivers.frames import make_T

URDF_PATH = Path(__file__).with_name("vx300s.urdf")
JOINTS = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
#: MoveIt's vx300s acceleration; jerk is not published, 100 rad/s^3 is a conservative choice.
A_MAX = 5.0
J_MAX = 100.0
#: A ready pose above the table, gripper pointing forward and slightly down.
HOME_Q = np.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.0])
#: The pads' tips beyond ee_gripper_link along its x axis (vx300s.urdf: the pad boxes end 45 mm past
#: fingers_link, ee_gripper_link sits 38.5 mm past it).
FINGERTIP_BEYOND_TCP_M = 0.0065


def vx300s() -> RobotDescription:
    text = URDF_PATH.read_text()
    return RobotDescription(
        name="aloha-vx300s",
        urdf=text,
        source="rigvid vx300s.urdf (authored from Interbotix kinematics, simple geometry)",
        arm_joints=JOINTS,
        base_link="base_link",
        flange_frame="ee_arm_link",
        tcp_frame="ee_gripper_link",
        limits=limits_from_urdf(text, JOINTS, A_MAX, J_MAX),
        control_rate_hz=50.0,
        home_q=HOME_Q.copy(),
        gripper=GripperDescription(
            finger_joints=("left_finger", "right_finger"),
            finger_q_closed=0.021,
            width_min=0.0,
            width_max=0.072,
            max_force=15.0,
            pad_links=("left_finger_link", "right_finger_link"),
            fingertip_beyond_tcp_m=FINGERTIP_BEYOND_TCP_M,
            approach_axis=(1.0, 0.0, 0.0),  # the gripper points along ee_gripper_link's x axis
            closing_axis=(0.0, 1.0, 0.0),
        ),
        sim=SimTuning(kp=300.0, damping_ratio=1.0, armature=0.02),
    )


#: ALOHA's two follower arms sit at the ends of the table, about 0.94 m apart, facing each other.
BIMANUAL_BASE_SEPARATION_M = 0.94


def bimanual_base_poses() -> dict[str, np.ndarray]:
    """T_world_base of the left and right arms: world origin between them, the right arm turned 180 deg about z."""
    half = BIMANUAL_BASE_SEPARATION_M / 2
    return {"left": make_T(t=(-half, 0.0, 0.0)), "right": make_T(np.diag([-1.0, -1.0, 1.0]), (half, 0.0, 0.0))}
