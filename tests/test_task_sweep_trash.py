"""The sweep-trash task: its success check on real MuJoCo contacts, its demonstration, its models (no rendering)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigvid.drivers.descriptions.xarm7 import FINGERTIP_BEYOND_TCP_M
from rigvid.drivers.frames import make_T
from rigvid.runtime.planner import PlanOptions
from rigvid.sim_backends.world import SimWorld
from rigvid.skills.objects import part_mesh
from rigvid.skills.sweep_trash import BRUSH, DUSTPAN, TRASH, sweep_trash_task
from rigvid.skills.tasks import make_task


@pytest.fixture(scope="module")
def task():
    return sweep_trash_task(0)


@pytest.fixture()
def world(task):
    return SimWorld(task.scene())


def _place_trash(world: SimWorld, T_world_trash: np.ndarray, settle_s: float) -> None:
    """Put the trash there and let physics make (or break) its contacts."""
    world.set_object_pose(TRASH, T_world_trash)
    world.step_to(world.time + settle_s)


def _trash_at(task, x_pan: float, y_pan: float, z: float) -> np.ndarray:
    """T_world_trash with its bottom centre at (x, y) of the dustpan frame and height z above the table."""
    p = task.T_world_dustpan[:3, 3] + np.array([x_pan, y_pan, z])
    return make_T(Rotation.from_euler("z", 20, degrees=True).as_matrix(), p)


def test_trash_resting_on_the_base_succeeds(task, world):
    _, trashes = task.demonstration_poses()
    _place_trash(world, trashes[-1], 0.1)
    check = task.check(world)
    assert check.success and check.base_contact
    assert "base" in check.dustpan_geoms_touched
    assert 0.02 < check.to_base_front_m < task.dustpan.base_half_m[0] * 2
    assert check.moved_m > 0.1
    assert check.to_dict()["trash_touches_base"] is True
    assert "touches the dustpan base" in check.summary()


def test_trash_on_the_table_before_the_pan_fails(task, world):
    world.step_to(0.1)
    check = task.check(world)  # where it starts
    assert not check.success and check.moved_m < 1e-3
    lip_start = task.dustpan.base_front_x_m - task.dustpan.lip_length_m
    _place_trash(world, _trash_at(task, lip_start - 0.025, 0.0, 0.0), 0.1)  # just short of the lip
    check = task.check(world)
    assert not check.success and not check.dustpan_geoms_touched and check.to_base_front_m < 0


def test_trash_beside_the_pan_fails(task, world):
    _place_trash(world, _trash_at(task, 0.0, -(task.dustpan.base_half_m[1] + 0.04), 0.0), 0.1)
    check = task.check(world)
    assert not check.success and not check.dustpan_geoms_touched
    assert 0.0 < check.to_base_front_m < 0.1  # level with the base, only beside it


def test_trash_on_top_of_a_wall_fails(task, world):
    d = task.dustpan
    top = d.wall_height_m
    _place_trash(world, _trash_at(task, d.base_half_m[0] + 0.0015, 0.0, top), 0.01)  # balanced on the back wall
    check = task.check(world)
    assert not check.success and check.dustpan_geoms_touched == ("back wall",)
    _place_trash(world, _trash_at(task, 0.0, d.base_half_m[1] + 0.0015, top), 0.01)  # on a side wall
    check = task.check(world)
    assert not check.success and check.dustpan_geoms_touched == ("side wall",)


def test_demonstration_starts_on_the_table_and_moves_like_a_person():
    a, b = sweep_trash_task(0), sweep_trash_task(3)
    assert a.demo != b.demo
    assert not np.allclose(a.demonstration()[TRASH][0], b.demonstration()[TRASH][0])
    for task in (a, b):
        motion = task.demonstration()
        brushes, trashes = motion[BRUSH], motion[TRASH]
        assert set(motion) == {BRUSH, TRASH} and len(brushes) == len(trashes) == task.demo.n_frames
        assert abs(brushes[0][2, 3]) < 1e-9 and abs(trashes[0][2, 3]) < 1e-9  # both lie on the table
        np.testing.assert_allclose(brushes[0], task.T_world_brush_start)
        np.testing.assert_allclose(trashes[0], task.T_world_trash_start)
        for poses in (brushes, trashes):
            v = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * task.fps
            assert v.max() < 0.4  # human-like speeds (m/s)
        rise = brushes[:, 2, 3] - brushes[0, 2, 3]
        assert rise.max() >= PlanOptions().lift_m + 0.01  # the plan's lift step joins the rollout
        # While pushing, the bristles stay above the surface and the front face never enters the trash.
        front = brushes[:, 0, 3] + task.brush.front_x_m
        floor = np.array([task.dustpan.surface_z(x - task.dustpan_xy[0]) for x in front])
        moving = np.linalg.norm(trashes[:, :3, 3] - trashes[0, :3, 3], axis=1) > 1e-6
        assert moving.any() and np.all(brushes[moving, 2, 3] - floor[moving] > 0.004)
        assert np.all(trashes[moving, 0, 3] - front[moving] > 0.0)
        # The end: the trash rests on the base plate, its centre past the plate's front edge.
        end_pan = trashes[-1, :3, 3] - task.T_world_dustpan[:3, 3]
        assert abs(end_pan[2] - task.dustpan.base_top_m) < 1e-9
        assert task.dustpan.base_front_x_m + 0.02 < end_pan[0] < task.dustpan.base_half_m[0]
        assert np.allclose(brushes[-1], brushes[-10])  # the brush holds at the end


def test_seeded_final_trash_pose_touches_the_base():
    task = sweep_trash_task(3)
    world = SimWorld(task.scene())
    _place_trash(world, task.demonstration()[TRASH][-1], 0.1)
    assert task.check(world).success


def test_mesh_and_geoms_share_the_object_frame(task):
    """The tracker's mesh, the MuJoCo geoms and the grasp all live in one brush frame."""
    b = task.brush
    V = np.asarray(part_mesh(b.model).vertices)
    assert abs(V[:, 2].min()) < 1e-9  # the bristles' bottom at z = 0
    assert abs(V[:, 0].max() - b.front_x_m) < 1e-9  # the bristles' front face
    handle = b.model.parts[-1]
    T_part_obj = np.linalg.inv(handle.T_obj_part)
    end = handle.T_obj_part[:3, :3] @ [0.0, 0.0, handle.size[1]] + handle.T_obj_part[:3, 3]
    assert abs(V[:, 2].max() - (end[2] + b.handle_radius_m)) < 1e-3  # the handle's end cap is the top
    grasp = b.T_obj_handle_grasp[:3, 3]
    in_handle = T_part_obj[:3, :3] @ grasp + T_part_obj[:3, 3]
    assert np.linalg.norm(in_handle[:2]) < 1e-9 and abs(in_handle[2]) < handle.size[1]  # the TCP on the handle's axis
    lo, hi = b.handle_region_obj
    assert np.all(grasp > lo) and np.all(grasp < hi)
    assert b.T_obj_handle_grasp[2, 2] < -0.99  # top-down
    assert grasp[2] - FINGERTIP_BEYOND_TCP_M > 0.03  # the fingertips stay well above the table
    world = SimWorld(task.scene())
    T = make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), (0.3, 0.1, 0.05))
    world.set_object_pose(BRUSH, T)
    for i, part in enumerate(b.model.parts):
        g = world.model.geom(f"{BRUSH}/g{i}").id
        expected = T @ part.T_obj_part
        np.testing.assert_allclose(world.data.geom_xpos[g], expected[:3, 3], atol=1e-9)
        np.testing.assert_allclose(world.data.geom_xmat[g].reshape(3, 3), expected[:3, :3], atol=1e-9)
    assert DUSTPAN not in world.index.object_qpos_adr  # the dustpan is fixed


def test_registered_task():
    task = make_task("sweep_trash", seed=2)
    assert task.name == "sweep_trash" and task.robot == "sim-xarm7" and task.seed == 2
    assert task.active == BRUSH and not task.release and task.active_model is task.brush.model
    assert task.camera in [c.name for c in task.scene().cameras]
    with pytest.raises(ValueError):
        sweep_trash_task(0, robot="sim-aloha")
