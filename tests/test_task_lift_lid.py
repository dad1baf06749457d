"""The lift-lid task: its success check on hand-made simulated states, the demonstration, the lid model."""
from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigvid.drivers.frames import make_T
from rigvid.sim_backends.world import SimWorld
from rigvid.skills.lift_lid import LID, POT, lid_lifted, lift_lid_task, lowest_point_z, pot_lid
from rigvid.skills.objects import object_spec, part_mesh
from rigvid.skills.tasks import make_task


@pytest.fixture(scope="module")
def task():
    return lift_lid_task(0)


@pytest.fixture
def world(task):
    return SimWorld(task.scene())


def _settle(world: SimWorld, seconds: float) -> None:
    world.step_to(world.time + seconds)


def test_lid_resting_on_the_pot_fails(task, world):
    _settle(world, 0.3)  # gravity presses the lid onto the rim
    check = lid_lifted(world, task)
    assert not check.success
    assert check.contacts >= 8  # supported around the ring of wall segments
    assert abs(check.above_rim_m) < 1e-3
    assert np.linalg.norm(check.lid_world[:2] - task.T_world_pot[:2, 3]) < 1e-3  # it stayed centred, did not fall in


def test_lid_held_above_the_pot_succeeds(task, world):
    lifted = task.T_world_lid_start @ make_T(t=(-0.03, 0.02, 0.15))
    world.set_object_pose(LID, lifted)
    check = lid_lifted(world, task)
    assert check.success
    assert check.contacts == 0 and abs(check.above_rim_m - 0.15) < 1e-6
    d = check.to_dict()
    assert d["success"] and d["lid_pot_contacts"] == 0 and "above the rim" in check.summary()


def test_lid_on_the_table_beside_the_pot_fails(task, world):
    beside = make_T(t=(task.T_world_pot[0, 3], task.T_world_pot[1, 3] - 0.26, 0.002))
    world.set_object_pose(LID, beside)
    _settle(world, 0.3)
    check = lid_lifted(world, task)
    assert check.contacts == 0  # not touching the pot ...
    assert not check.success and check.above_rim_m < -0.09  # ... but not lifted either


def test_lid_tilted_onto_the_rim_fails(task, world):
    """Tilted 20 deg about y, its underside 1 mm into the rim's outer edge at -x (the +x side up in the air)."""
    tilt = np.deg2rad(20.0)
    R = Rotation.from_euler("y", -tilt).as_matrix()  # lid +x up
    r_out, rim = task.pot.outer_radius_m, task.pot.rim_z_m
    p = task.T_world_pot[:3, 3] + np.array([-r_out + r_out * np.cos(tilt), 0.0, rim - 0.001 + r_out * np.sin(tilt)])
    world.set_object_pose(LID, make_T(R, p))
    mujoco.mj_forward(world.model, world.data)
    check = lid_lifted(world, task)
    assert check.contacts > 0
    assert not check.success and check.above_rim_m < 0.0
    assert "touching the pot" in check.summary()


def test_contacts_are_between_lid_and_pot_geoms(task, world):
    _settle(world, 0.1)
    names = set()
    for c in world.data.contact[: world.data.ncon]:
        pair = {world.model.geom(c.geom1).name, world.model.geom(c.geom2).name}
        if any(n.startswith(f"{LID}/") for n in pair) and any(n.startswith(f"{POT}/") for n in pair):
            names |= pair
    assert names and lid_lifted(world, task).contacts > 0
    assert all(n.split("/")[0] in (LID, POT) for n in names)


def test_demonstration_starts_on_the_pot_and_ends_lifted(task, world):
    for t in (task, lift_lid_task(4)):
        poses = t.demonstration_poses()
        start = poses[0]
        assert abs(lowest_point_z(t.lid.model, start) - t.pot.rim_z_m) < 1e-9  # resting on the rim
        assert np.linalg.norm(start[:2, 3] - t.T_world_pot[:2, 3]) < 1e-9  # centred on the pot
        speeds = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * t.demo.fps
        assert speeds.max() < 0.5  # human-like
        assert poses[-1][2, 3] - start[2, 3] >= 0.12  # a large move up, towards the camera
        cam = next(c for c in t.scene().cameras if c.name == t.camera)
        depth = [np.linalg.norm(P[:3, 3] - cam.T_world_cam[:3, 3]) for P in (start, poses[-1])]
        assert depth[0] - depth[1] > 0.08
    w = SimWorld(lift_lid_task(4).scene())
    w.set_object_pose(LID, lift_lid_task(4).demonstration_poses()[-1])
    assert lid_lifted(w, lift_lid_task(4)).success
    world.set_object_pose(LID, task.demonstration_poses()[-1])
    assert lid_lifted(world, task).success


def test_seeds_differ_and_the_registry_builds_the_task():
    a, b = lift_lid_task(0), lift_lid_task(3)
    assert a.demo != b.demo
    assert not np.allclose(a.demonstration_poses()[-1], b.demonstration_poses()[-1])
    t = make_task("lift_lid", seed=3)
    assert t.demo == b.demo and t.robot == "sim-xarm7" and not t.release
    with pytest.raises(ValueError):
        lift_lid_task(0, robot="sim-aloha")


def test_mesh_and_geoms_share_the_object_frame(task, world):
    lid = pot_lid()
    V = np.asarray(part_mesh(lid.model).vertices)
    assert abs(V[:, 2].min()) < 1e-9  # the bottom at z = 0
    assert abs(V[:, 2].max() - lid.top_z_m) < 1e-3  # the knob's top
    grasp = lid.T_obj_knob_grasp
    assert np.allclose(grasp[:3, 2], [0.0, 0.0, -1.0]) and np.linalg.det(grasp[:3, :3]) > 0.99
    lo, hi = lid.knob_region_obj
    assert np.all(grasp[:3, 3] >= lo) and np.all(grasp[:3, 3] <= hi)
    spec = object_spec(lid.model, np.eye(4))
    assert len(spec.geoms) == len(lid.model.parts) and spec.free
    # The simulated geoms sit where the parts say, in the lid's pose.
    T = task.T_world_lid_start
    for i, part in enumerate(lid.model.parts):
        g = world.model.geom(f"{LID}/g{i}").id
        assert np.allclose(world.data.geom_xpos[g], (T @ part.T_obj_part)[:3, 3], atol=1e-9)
    assert abs(lowest_point_z(lid.model, T) - float(V[:, 2].min() + T[2, 3])) < 1e-9


def test_the_knob_hint_finds_a_top_down_grasp_on_the_rendered_first_frame(task):
    from rigvid.drivers.frames import invert
    from rigvid.skills.frame0_grasp import hinted_grasps
    from rigvid.skills.sim_demo import SceneRenderer

    world = SimWorld(task.scene(parked=True))
    renderer = SceneRenderer(world, task.camera)
    try:
        _, depth, body = renderer.render()
    finally:
        renderer.close()
    cam = world.index.cameras[task.camera]
    T_cam_lid = invert(cam.T_world_cam) @ world.object_pose(LID)
    hint = task.grasp_hint()
    grasps, info = hinted_grasps(hint, T_cam_lid, depth.astype(float), body == world.index.objects[LID],
                                 cam.intrinsics.K, task.seed)
    assert grasps, info
    T_lid_tip = invert(T_cam_lid) @ grasps[0]  # between the fingertips
    assert T_lid_tip[2, 2] < -0.95  # from above
    assert abs(abs(T_lid_tip[0, 1]) - 1.0) < 0.05  # the jaws closing along the lid's x
    assert np.linalg.norm(T_lid_tip[:2, 3]) < 0.01  # centred on the knob
    top = task.lid.model.parts[1].pos[2] + task.lid.model.parts[1].size[2]  # the panel's top
    assert T_lid_tip[2, 3] - top > 0.005  # the fingertips clear of the lid
