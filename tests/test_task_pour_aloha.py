"""The pour on the simulated ALOHA arm (ViperX 300 6DOF): its layout, its demonstration, the grippers' grasp frames.

The fast tests need no rendering and no physics: IK and the planner on the demonstration's true
poses, the success check on its end pose, the fingertip offsets measured on the URDFs. The slow
test runs ``rigvid demo --task pour --robot sim-aloha`` end to end (~50 s on 2 cores).
"""
from __future__ import annotations

import contextlib
import io
import itertools
import json
import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

from rigvid.drivers.descriptions.aloha import vx300s
from rigvid.drivers.descriptions.xarm7 import xarm7
from rigvid.drivers.frames import invert, make_T
from rigvid.runtime.ik import solve_pose
from rigvid.runtime.planner import PlanOptions, build_plan
from rigvid.runtime.safety_config import load_safety_config
from rigvid.runtime.trajectory.grasp import Grasp
from rigvid.runtime.trajectory.rollout import PoseRollout
from rigvid.skills.pipeline import JAW_FLIP
from rigvid.skills.pour import check_pour, pour_task
from rigvid.skills.tasks import make_task

ROBOT = "sim-aloha"


def _pad_tips_in_tcp(desc) -> np.ndarray:
    """Corners of both pads' collision boxes in the TCP frame (URDF geometry, fingers closed)."""
    full = pin.buildModelFromXML(desc.urdf)
    data = full.createData()
    q = pin.neutral(full)
    for joint in desc.gripper.finger_joints:
        q[full.joints[full.getJointId(joint)].idx_q] = desc.gripper.finger_q_closed
    pin.framesForwardKinematics(full, data, q)
    T_tcp_world = invert(data.oMf[full.getFrameId(desc.tcp_frame)].homogeneous)
    links = {link.get("name"): link for link in ET.fromstring(desc.urdf).findall("link")}
    corners = []
    for pad in desc.gripper.pad_links:
        collision = links[pad].find("collision")
        xyz = np.array([float(v) for v in collision.find("origin").get("xyz").split()])
        size = np.array([float(v) for v in collision.find("geometry/box").get("size").split()])
        box = np.array([xyz + np.array(s) * size / 2 for s in itertools.product((-1, 1), repeat=3)])
        T = T_tcp_world @ data.oMf[full.getFrameId(pad)].homogeneous
        corners.append(box @ T[:3, :3].T + T[:3, 3])
    return np.vstack(corners)


@pytest.mark.parametrize("desc, expected_m", [(xarm7(), 0.013), (vx300s(), 0.0065)], ids=["xarm7", "vx300s"])
def test_fingertip_offsets_are_what_the_urdfs_say(desc, expected_m):
    gripper = desc.gripper
    corners = _pad_tips_in_tcp(desc)
    approach = np.asarray(gripper.approach_axis)
    tip = float(np.max(corners @ approach))
    assert tip == pytest.approx(gripper.fingertip_beyond_tcp_m, abs=1e-6)
    assert gripper.fingertip_beyond_tcp_m == pytest.approx(expected_m, abs=1e-6)
    # the pads extend back from the tips along the approach and sit on either side of the closing axis
    assert np.max(corners @ approach) - np.min(corners @ approach) > 0.03
    closing = corners @ np.asarray(gripper.closing_axis)
    assert closing.min() < -0.005 and closing.max() > 0.005


@pytest.mark.parametrize("desc", [xarm7(), vx300s()], ids=["xarm7", "vx300s"])
def test_the_sampler_grasp_frame_maps_onto_each_robots_tcp(desc):
    """z approach and y closing of the sampler's frame become the gripper's own axes; the jaw flip stays a turn about the approach."""
    gripper = desc.gripper
    T_tcp_grasp = gripper.T_tcp_grasp
    assert np.allclose(T_tcp_grasp[:3, 2], gripper.approach_axis) and np.allclose(T_tcp_grasp[:3, 1], gripper.closing_axis)
    assert np.allclose(T_tcp_grasp[:3, :3].T @ T_tcp_grasp[:3, :3], np.eye(3)) and np.linalg.det(T_tcp_grasp[:3, :3]) > 0
    assert np.allclose(T_tcp_grasp[:3, 3], gripper.fingertip_beyond_tcp_m * np.asarray(gripper.approach_axis))
    can = pour_task(0).can
    T_obj_tcp = can.T_obj_handle_grasp @ make_T(T_tcp_grasp[:3, :3].T)  # as the grasp stage maps the nominal grasp
    assert np.allclose(T_obj_tcp[:3, :3] @ gripper.approach_axis, [0.0, 0.0, -1.0])  # down onto the bar
    assert np.allclose(T_obj_tcp[:3, :3] @ gripper.closing_axis, [0.0, 1.0, 0.0])  # the jaws across it
    flip = T_tcp_grasp @ JAW_FLIP @ invert(T_tcp_grasp)
    assert np.allclose(flip[:3, :3] @ gripper.approach_axis, gripper.approach_axis) and np.allclose(flip[:3, 3], 0.0)
    assert np.allclose(flip[:3, :3] @ gripper.closing_axis, -np.asarray(gripper.closing_axis))


def test_the_xarm_grasp_conversion_is_the_former_13_mm_shift():
    assert np.array_equal(invert(xarm7().gripper.T_tcp_grasp), make_T(t=(0.0, 0.0, -0.013)))


def _nominal_T_obj_tcp(task, desc) -> np.ndarray:
    T_tcp_grasp = desc.gripper.T_tcp_grasp
    return task.can.T_obj_handle_grasp @ make_T(T_tcp_grasp[:3, :3].T)


@pytest.mark.parametrize("seed", [0, 4, 8])
def test_the_aloha_layout_is_reachable_at_the_grasp_and_the_pour(seed):
    task = pour_task(seed, ROBOT)
    desc = task.scene().arms[0].description
    limits = load_safety_config(desc, None).joint_limits(desc.limits)
    T_obj_tcp = _nominal_T_obj_tcp(task, desc)
    poses = task.demonstration_poses()
    flips = (np.eye(4), desc.gripper.T_tcp_grasp @ JAW_FLIP @ invert(desc.gripper.T_tcp_grasp))
    for T_world_can in (poses[0], poses[-1]):  # the base is at the world origin
        reached = [solve_pose(desc.pinocchio_model, desc.tcp_frame, limits, T_world_can @ T_obj_tcp @ T_flip, desc.home_q,
                              dt=0.02)[1:] for T_flip in flips]  # either jaw order holds the bar (the plan tries both)
        dpos, drot = min(reached)
        assert dpos < 1e-3 and drot < np.radians(0.5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_plan_follows_the_true_demonstration_within_the_aloha_limits(seed):
    """The planner (IK dry run, joint and TCP limits, table) accepts the demonstration with the nominal handle grasp."""
    task = pour_task(seed, ROBOT)
    scene = task.scene()
    desc, camera = scene.arms[0].description, scene.cameras[0]
    T_cam_obj = np.einsum("ij,njk->nik", invert(camera.T_world_cam), task.demonstration_poses())
    safety = load_safety_config(desc, None)
    T_obj_tcp = _nominal_T_obj_tcp(task, desc)
    errors = []
    for T_flip in (np.eye(4), desc.gripper.T_tcp_grasp @ JAW_FLIP @ invert(desc.gripper.T_tcp_grasp)):
        try:
            plan, _ = build_plan(PoseRollout(T_cam_obj=T_cam_obj, fps=task.fps), camera.T_world_cam,
                                 Grasp(T_obj_ee=T_obj_tcp @ T_flip), desc, safety, PlanOptions())
        except Exception as exc:  # noqa: BLE001 - collected for the message
            errors.append(str(exc))
            continue
        assert plan.robot == "aloha-vx300s" and plan.timing["time_scale"] < 2.0
        return
    pytest.fail("; ".join(errors))


@pytest.mark.parametrize("seed", range(10))
def test_the_aloha_demonstration_ends_with_a_pour_and_starts_on_the_table(seed):
    task = pour_task(seed, ROBOT)
    poses = task.demonstration_poses()
    assert abs(poses[0][2, 3]) < 1e-9
    assert not check_pour(task, poses[0]).success
    check = check_pour(task, poses[-1])
    assert check.success and check.horizontal_m < 0.01 and check.above_foliage_m > 0.03
    assert np.all(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * task.fps < 1.0)  # human-like speeds
    tilt = np.degrees(np.arccos(np.clip(poses[-1][2, 2], -1.0, 1.0)))
    assert 55.0 - 1e-6 <= tilt <= 62.0 + 1e-6


def test_the_aloha_scene_films_the_handle_along_its_bar_with_the_arm_parked_away():
    task = make_task("pour", 0, ROBOT)
    assert task.robot == ROBOT and task.scene().arms[0].description.name == "aloha-vx300s"
    parked = task.scene(parked=True)
    camera = next(c for c in parked.cameras if c.name == task.camera)
    T_world_can = task.T_world_can_start
    bar_axis = T_world_can[:3, 0]  # the handle's bar runs along the can's x axis
    to_camera = camera.T_world_cam[:3, 3] - T_world_can[:3, 3]
    horizontal = to_camera[:2] / np.linalg.norm(to_camera[:2])
    assert abs(horizontal @ bar_axis[:2]) > 0.99  # the camera looks along the bar: its sides on the silhouette
    desc = parked.arms[0].description
    data = desc.pinocchio_model.createData()
    pin.framesForwardKinematics(desc.pinocchio_model, data, parked.arms[0].q_init)
    p_tcp = data.oMf[desc.pinocchio_model.getFrameId(desc.tcp_frame)].translation
    assert p_tcp[0] < 0.0  # parked behind its base, away from the can and the plant


@pytest.mark.slow
def test_demo_pours_on_the_aloha(tmp_path):
    from rigvid.runtime.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["demo", "--task", "pour", "--robot", ROBOT, "--seed", "0", "--json", "--out", str(tmp_path / "run")])
    summary = json.loads(out.getvalue())
    assert code == 0 and summary["success"] is True, summary.get("message")
    assert summary["robot"] == ROBOT and summary["closed_loop"] is True
    assert summary["deviations_detected"] == 0  # no spurious recovery
    assert summary["rollout_trans_err_mm"] <= 5.0 and summary["rollout_rot_err_deg"] <= 3.0
    assert summary["spout_to_plant_axis_m"] < 0.06 and summary["spout_above_foliage_m"] > 0.0
    plan = json.loads((tmp_path / "run" / "plan.json").read_text())
    assert plan["robot"] == "aloha-vx300s" and plan["tcp_frame"] == "ee_gripper_link"
