"""The bimanual shoes task: its success check on hand-made states, its demonstration, its per-arm views."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest

from rigvid.drivers.frames import make_T
from rigvid.sim_backends.world import SimWorld
from rigvid.skills.shoes import ARMS, check_shoes, shoes_in_box, shoes_task


def _end_poses(task):
    d = task.demonstration()
    return {a: d[task.shoe_name(a)][-1] for a in ARMS}


def test_both_shoes_lowered_into_the_box_succeed_and_the_start_fails():
    task = shoes_task(0)
    assert check_shoes(task, _end_poses(task)).success
    start = {a: task.shoe_pose(a, 0.0) for a in ARMS}
    check = check_shoes(task, start)
    assert not check.success and all(m < 0 for m in check.inside_margin_m.values())


def test_one_shoe_outside_or_on_the_rim_fails():
    task = shoes_task(0)
    end = _end_poses(task)
    outside = dict(end, right=make_T(end["right"][:3, :3], end["right"][:3, 3] + np.array([0.15, 0.0, 0.0])))
    assert not check_shoes(task, outside).success
    on_rim = dict(end, left=make_T(end["left"][:3, :3], end["left"][:3, 3] + np.array([0.0, 0.0, task.box.rim_top_m])))
    check = check_shoes(task, on_rim)
    assert not check.success and check.sole_above_floor_m["left"] > 0.03
    # across the wall: the toe inside, the heel over the wall
    across = dict(end, left=make_T(end["left"][:3, :3], end["left"][:3, 3] + np.array([0.0, 0.09, 0.0])))
    assert not check_shoes(task, across).success


def test_shoes_dropped_into_the_box_settle_inside_under_physics():
    task = shoes_task(0)
    world = SimWorld(task.scene())
    for a, T in _end_poses(task).items():
        world.set_object_pose(task.shoe_name(a), T)
    world.step_to(world.time + 1.0)
    check = shoes_in_box(world, task)
    assert check.success, check.summary()
    assert all(h < 0.005 for h in check.sole_above_floor_m.values())  # landed on the floor


def test_a_shoe_dropped_onto_the_wall_is_not_in_the_box():
    task = shoes_task(0)
    world = SimWorld(task.scene())
    end = _end_poses(task)
    wall_x = -(task.box.inner_half_xy[0] + 0.004)  # on the left wall's top
    world.set_object_pose(task.shoe_name("left"), make_T(end["left"][:3, :3], (wall_x, 0.11, task.box.rim_top_m + 0.003)))
    world.set_object_pose(task.shoe_name("right"), end["right"])
    world.step_to(world.time + 1.0)
    assert not shoes_in_box(world, task).success


def test_the_demonstration_starts_on_the_table_at_human_speeds_and_seeds_differ():
    a, b = shoes_task(0), shoes_task(4)
    assert a.motions != b.motions
    for task in (a, b):
        for name, poses in task.demonstration().items():
            assert abs(poses[0][2, 3]) < 1e-9
            assert np.all(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * task.fps < 1.0)
        assert check_shoes(task, _end_poses(task)).success


def test_each_arm_view_is_a_single_arm_task_of_its_own_shoe():
    from rigvid.skills.scene import open_scene

    task = shoes_task(0)
    for arm in ARMS:
        view = task.arm_view(arm)
        assert view.active == f"shoe_{arm}" and view.arm == arm and view.release
        assert view.grasp_hint().name == "pull tab"
    scene = open_scene("shoes:right", "/nonexistent-run", 0)
    assert scene.spec == "shoes:right"
    T_base_cam = scene.calibration().T_base_cam
    T_world_cam = next(c for c in task.scene().cameras if c.name == task.camera).T_world_cam
    T_world_base = next(p for p in task.scene().arms if p.key == "right").T_world_base
    assert np.allclose(T_world_base @ T_base_cam, T_world_cam)  # the right arm's own base frame
    with pytest.raises(Exception, match="no arm"):
        task.arm_view("middle")


def test_the_mesh_and_geoms_share_the_shoe_frame():
    from rigvid.skills.objects import part_mesh

    task = shoes_task(0)
    V = np.asarray(part_mesh(task.shoes["left"].model).vertices)
    assert abs(V[:, 2].min()) < 1e-9
    lo, hi = task.shoes["left"].tab_region_obj
    assert np.all(lo <= task.shoes["left"].T_obj_tab_grasp[:3, 3]) and np.all(task.shoes["left"].T_obj_tab_grasp[:3, 3] <= hi)
    world = SimWorld(task.scene())
    body = world.model.body("shoe_left").id
    assert sum(world.model.geom_bodyid == body) == len(task.shoes["left"].model.parts)
    assert mujoco.mj_getTotalmass(world.model) > 0


@pytest.mark.parametrize("seed", range(10))
def test_every_seed_starts_at_rest(seed):
    """Nothing overlaps at the start: under physics the shoes stay where the demonstration starts them."""
    task = shoes_task(seed)
    world = SimWorld(task.scene())
    world.step_to(0.5)
    for arm in ARMS:
        moved = np.linalg.norm(world.object_pose(task.shoe_name(arm))[:3, 3] - task.shoe_pose(arm, 0.0)[:3, 3])
        assert moved < 1e-3, f"seed {seed}: the {arm} shoe moved {moved * 1e3:.1f} mm at rest"
