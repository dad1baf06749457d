"""UFACTORY xArm7 with the xArm Gripper.

The arm is the URDF that the PyPI package ``example-robot-data`` ships (from
xarm_ros2); the gripper is appended here as simple geometry: a body on the
flange (``link_eef``), two prismatic fingers and a ``tcp`` frame at the
configured offset along the flange z axis (about 172 mm on the real gripper).
"""
from __future__ import annotations

import importlib.metadata
from pathlib import Path

import numpy as np

from rigvid.drivers.description import GripperDescription, RobotDescription, SimTuning, limits_from_urdf
from rigvid.drivers.errors import RigvidError

URDF_IN_PACKAGE = "cmeel.prefix/share/example-robot-data/robots/xarm_description/urdf/xarm7.urdf"
JOINTS = tuple(f"joint{i}" for i in range(1, 8))
#: Flange to tool centre point along the flange z axis (m), the xArm Gripper's nominal value.
DEFAULT_TCP_OFFSET_M = 0.172
#: Hardware facts (shared/reference/hardware.md): acceleration up to ~20 rad/s^2, jerk ~500 rad/s^3.
A_MAX = 20.0
J_MAX = 500.0
HOME_Q = np.array([0.0, -0.3, 0.0, 0.8, 0.0, 1.1, 0.0])
GRIPPER_STROKE_M = 0.085
#: The pads' tips beyond the TCP along the flange z axis (pad centre 12 mm behind the TCP, pads 50 mm tall).
FINGERTIP_BEYOND_TCP_M = 0.013


def example_robot_data_urdf() -> Path:
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError:
        raise RigvidError("the xArm7 model needs the PyPI package example-robot-data (pip install example-robot-data)") from None
    path = Path(dist.locate_file(URDF_IN_PACKAGE))
    if not path.is_file():
        raise RigvidError(f"example-robot-data is installed but has no {URDF_IN_PACKAGE}")
    return path


def _gripper_urdf(tcp_offset: float) -> str:
    """The xArm Gripper as URDF links: a housing, two finger pads moving along the flange y axis, a TCP."""
    half = GRIPPER_STROKE_M / 2
    pad_z = tcp_offset - 0.012  # pad centre slightly behind the TCP so the TCP sits between the pads' tips
    return f"""
  <link name="gripper_base">
    <inertial><origin xyz="0 0 0.05"/><mass value="0.8"/>
      <inertia ixx="0.0015" iyy="0.0012" izz="0.0009" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.05"/><geometry><box size="0.07 0.13 0.10"/></geometry></visual>
    <collision><origin xyz="0 0 0.05"/><geometry><box size="0.07 0.13 0.10"/></geometry></collision>
  </link>
  <joint name="gripper_fix" type="fixed">
    <parent link="link_eef"/><child link="gripper_base"/><origin xyz="0 0 0"/>
  </joint>
  <link name="left_finger">
    <inertial><origin xyz="0 0.006 {pad_z - 0.02:.4f}"/><mass value="0.05"/>
      <inertia ixx="2e-5" iyy="2e-5" izz="1e-5" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0.006 {pad_z:.4f}"/><geometry><box size="0.022 0.012 0.05"/></geometry></visual>
    <collision><origin xyz="0 0.006 {pad_z:.4f}"/><geometry><box size="0.022 0.012 0.05"/></geometry></collision>
  </link>
  <joint name="left_finger_joint" type="prismatic">
    <parent link="gripper_base"/><child link="left_finger"/><origin xyz="0 0 0"/>
    <axis xyz="0 1 0"/><limit lower="0" upper="{half}" effort="30" velocity="0.1"/>
  </joint>
  <link name="right_finger">
    <inertial><origin xyz="0 -0.006 {pad_z - 0.02:.4f}"/><mass value="0.05"/>
      <inertia ixx="2e-5" iyy="2e-5" izz="1e-5" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 -0.006 {pad_z:.4f}"/><geometry><box size="0.022 0.012 0.05"/></geometry></visual>
    <collision><origin xyz="0 -0.006 {pad_z:.4f}"/><geometry><box size="0.022 0.012 0.05"/></geometry></collision>
  </link>
  <joint name="right_finger_joint" type="prismatic">
    <parent link="gripper_base"/><child link="right_finger"/><origin xyz="0 0 0"/>
    <axis xyz="0 -1 0"/><limit lower="0" upper="{half}" effort="30" velocity="0.1"/>
  </joint>
  <link name="tcp"/>
  <joint name="tcp_fix" type="fixed">
    <parent link="link_eef"/><child link="tcp"/><origin xyz="0 0 {tcp_offset}"/>
  </joint>
"""


def xarm7(tcp_offset: float = DEFAULT_TCP_OFFSET_M) -> RobotDescription:
    path = example_robot_data_urdf()
    share = path.parents[4]  # .../share/example-robot-data/robots/xarm_description/urdf/xarm7.urdf -> .../share
    text = path.read_text().replace("package://example-robot-data/", f"{share.as_posix()}/example-robot-data/")
    text = text.replace("</robot>", _gripper_urdf(tcp_offset) + "</robot>")
    return RobotDescription(
        name="xarm7",
        urdf=text,
        source=f"example-robot-data {importlib.metadata.version('example-robot-data')} xarm7.urdf + xArm Gripper (rigvid)",
        arm_joints=JOINTS,
        base_link="link_base",
        flange_frame="link_eef",
        tcp_frame="tcp",
        limits=limits_from_urdf(text, JOINTS, A_MAX, J_MAX),
        control_rate_hz=250.0,
        home_q=HOME_Q.copy(),
        gripper=GripperDescription(
            finger_joints=("left_finger_joint", "right_finger_joint"),
            finger_q_closed=0.0,
            width_min=0.0,
            width_max=GRIPPER_STROKE_M,
            max_force=25.0,
            pad_links=("left_finger", "right_finger"),
            fingertip_beyond_tcp_m=FINGERTIP_BEYOND_TCP_M,
        ),
        sim=SimTuning(kp=3000.0, damping_ratio=1.0, armature=0.1),
    )
