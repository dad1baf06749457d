"""The place-spatula task: its success check on simulated states, its demonstration and its models (no rendering)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigvid.drivers.frames import make_T, pose_error
from rigvid.sim_backends.world import SimWorld
from rigvid.skills.o3d import open3d
from rigvid.skills.objects import object_spec, part_mesh
from rigvid.drivers.descriptions.xarm7 import FINGERTIP_BEYOND_TCP_M
from rigvid.skills.place_spatula import PAN, SPATULA, check_spatula, place_spatula_task, spatula
from rigvid.skills.tasks import make_task


@pytest.fixture(scope="module")
def task():
    return place_spatula_task(0)


def _settled(task, T_world_spatula: np.ndarray, seconds: float = 1.0) -> SimWorld:
    """The task's world with the spatula let go at T_world_spatula and ``seconds`` of physics."""
    world = SimWorld(task.scene())
    world.set_object_pose(SPATULA, T_world_spatula)
    world.step_to(world.time + seconds)
    return world


def _yaw(deg: float) -> np.ndarray:
    return Rotation.from_euler("z", deg, degrees=True).as_matrix()


def test_released_at_the_demonstrations_end_the_head_lands_in_the_pan(task):
    end = task.demonstration_poses()[-1]
    world = _settled(task, end)
    check = task.check(world)
    assert check.success, check.summary()
    assert abs(check.head_above_pan_bottom_m) < 0.003  # resting on the bottom (the handle on the rim)
    assert world.object_pose(SPATULA)[2, 2] > np.cos(np.radians(3.0))  # the head lies flat
    assert check.corner_radius_max_m < task.pan.inner_radius_m - 0.01
    d = check.to_dict()
    assert d["success"] and d["head_to_pan_axis_m"] == pytest.approx(check.head_to_pan_axis_m, abs=1e-4)


def test_the_spatula_at_rest_on_the_table_fails(task):
    world = _settled(task, task.T_world_spatula_start, seconds=0.5)
    dt, dr = pose_error(task.T_world_spatula_start, world.object_pose(SPATULA))
    assert dt < 0.001 and dr < np.radians(0.5)  # the start pose is a rest pose (head on the table, handle on the rest)
    check = task.check(world)
    assert not check.success and check.head_to_pan_axis_m > task.pan.inner_radius_m


def test_dropped_beside_the_pan_fails(task):
    P = task.T_world_pan[:3, 3]
    beside = make_T(_yaw(90.0), P + np.array([0.0, -task.pan.inner_radius_m - 0.11, 0.01]))  # head 5 cm past the rim
    check = task.check(_settled(task, beside))
    assert not check.success and check.corner_radius_max_m > task.pan.inner_radius_m


def test_dropped_half_in_stays_on_the_rim_and_fails(task):
    P, pan = task.T_world_pan[:3, 3], task.pan
    # The head's centre over the near rim, the handle pointing out of the pan: it lands across the rim.
    half_in = make_T(_yaw(-90.0), P + np.array([0.0, -pan.inner_radius_m - 0.003, pan.rim_top_z_m + 0.004]))
    world = _settled(task, half_in)
    check = task.check(world)
    assert not check.success
    assert check.corner_radius_max_m > pan.inner_radius_m and check.head_above_pan_bottom_m > 0.02


def test_head_on_the_rim_or_held_above_the_pan_fails(task):
    P, pan = task.T_world_pan[:3, 3], task.pan
    on_rim = make_T(_yaw(0.0), P + np.array([0.0, -pan.inner_radius_m - 0.003, pan.rim_top_z_m]))
    check = check_spatula(task, on_rim)
    assert not check.success and check.corner_radius_max_m > pan.inner_radius_m
    end = task.demonstration_poses()[-1]
    above = make_T(end[:3, :3], end[:3, 3] + np.array([0.0, 0.0, 0.05]))  # over the pan, above the rim's top
    check = check_spatula(task, above)
    assert not check.success and check.corner_below_rim_m < 0.0 and check.corner_radius_max_m < pan.inner_radius_m
    sunk = make_T(end[:3, :3], end[:3, 3] - np.array([0.0, 0.0, 0.03]))  # through the pan bottom
    assert not check_spatula(task, sunk).success


def test_demonstration_starts_on_the_table_at_human_speeds_and_ends_in_the_pan():
    a, b = place_spatula_task(0), place_spatula_task(3)
    assert a.demo != b.demo
    assert pose_error(a.demonstration_poses()[-1], b.demonstration_poses()[-1])[0] > 1e-3  # end placement jittered
    for task in (a, b):
        poses = task.demonstration_poses()
        assert len(poses) == task.demo.n_frames
        assert abs(poses[0][2, 3]) < 1e-9 and poses[0][2, 2] == pytest.approx(1.0)  # head flat on the table
        np.testing.assert_allclose(poses[0], task.T_world_spatula_start)
        speeds = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * task.fps
        assert speeds.max() < 0.5 and speeds[-5:].max() < 1e-3  # human-like, and still at the end
        # The head's underside (a grid of points) clears the rim's top wherever it passes over the rim.
        c = task.spatula.head_corners_obj
        grid = np.array([[x, y, 0.0] for x in np.linspace(c[:, 0].min(), c[:, 0].max(), 9)
                         for y in np.linspace(c[:, 1].min(), c[:, 1].max(), 7)])
        for T in poses:
            P = grid @ T[:3, :3].T + T[:3, 3]
            r = np.linalg.norm(P[:, :2] - task.T_world_pan[:2, 3], axis=1)
            over = (r >= task.pan.inner_radius_m - 1e-3) & (r <= task.pan.inner_radius_m + 0.01)
            assert np.all(P[over, 2] > task.pan.rim_top_z_m)
        check = check_spatula(task, poses[-1])
        assert check.success and 0.0 < check.head_above_pan_bottom_m <= 0.011


def test_the_handle_is_graspable_from_above(task):
    hint = task.grasp_hint()
    lo, hi = hint.region_obj
    centre = hint.T_obj_nominal[:3, 3]
    assert np.all(lo < centre) and np.all(centre < hi)
    assert hint.T_obj_nominal[2, 2] == pytest.approx(-1.0)  # tool z down
    T_world_tcp = task.T_world_spatula_start @ hint.T_obj_nominal
    assert T_world_tcp[2, 3] - FINGERTIP_BEYOND_TCP_M > 0.015  # the fingertips stay clear of the table
    assert task.release and make_task("place_spatula").release
    assert task.grasp_hint().config.min_support == 2


def test_mesh_and_geoms_share_the_object_frame():
    s = spatula()
    mesh = part_mesh(s.model)
    V = np.asarray(mesh.vertices)
    assert abs(V[:, 2].min()) < 1e-9  # the head's underside at z = 0
    for corner in s.head_corners_obj:
        assert np.linalg.norm(V - corner, axis=1).min() < 1e-6  # the head's corners are mesh vertices
    butt = s.handle_axis_obj(s.handle_length_m)
    assert abs(V[:, 2].max() - (butt[2] + s.handle_radius_m)) < 1e-3  # the handle's end is the top
    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    grasp = s.T_obj_handle_grasp[:3, 3].astype(np.float32)[None]
    distance = float(scene.compute_distance(o3d.core.Tensor(grasp)).numpy()[0])
    assert distance == pytest.approx(s.handle_radius_m, abs=5e-4)  # the nominal grasp is on the bar's axis
    spec = object_spec(s.model, make_T(_yaw(90.0), (0.3, 0.0, 0.0)))
    assert len(spec.geoms) == len(s.model.parts) and spec.free and spec.mass == pytest.approx(0.1)


def test_the_pan_and_rest_are_fixed(task):
    names = {o.name: o for o in task.scene().objects}
    assert names[SPATULA].free and not names[PAN].free and not names["rest"].free
