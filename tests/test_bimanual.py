"""Two arms in one run (runtime/bimanual.py): capsule distances, collision-free timing, the coordinated run on the sim."""
from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from rigvid.drivers.descriptions.aloha import bimanual_base_poses, vx300s
from rigvid.drivers.errors import ValidationError
from rigvid.runtime.bimanual import (CLEARANCE_M, ArmCapsules, BimanualRun, Timeline, Timing, TimingError, clearance,
                                     collision_free_timing, plan_timeline, segment_distances)
from rigvid.runtime.safety_config import load_safety_config
from rigvid.runtime.trajectory.path import linear_path
from rigvid.runtime.trajectory.plan import GripperStep, PathStep, Plan

#: Tools 0.29 m in front of their bases: the two arms 0.2 m apart.
READY = np.array([0.0, -0.6, 0.6, 0.0, 0.9, 0.0])


def test_segment_distances_match_brute_force():
    rng = np.random.default_rng(1)
    a0, a1, b0, b1 = (rng.normal(size=(5, 3)) for _ in range(4))
    d = segment_distances(a0, a1, b0, b1)
    s = np.linspace(0.0, 1.0, 801)
    for i in range(5):
        A = a0[i] + np.outer(s, a1[i] - a0[i])
        for j in range(5):
            B = b0[j] + np.outer(s, b1[j] - b0[j])
            brute = np.min(np.linalg.norm(A[:, None] - B[None], axis=-1))
            assert d[i, j] <= brute + 1e-9 and brute - d[i, j] < 3e-3
    # parallel and zero-length segments
    z = np.zeros((1, 3))
    assert segment_distances(z, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]), np.array([[1.0, 1.0, 0]]))[0, 0] == pytest.approx(1.0)
    assert segment_distances(z, z, np.array([[0, 0, 2.0]]), np.array([[0, 0, 2.0]]))[0, 0] == pytest.approx(2.0)


def _arms():
    desc = vx300s()
    return desc, {k: ArmCapsules(desc, T) for k, T in bimanual_base_poses().items()}


def test_clearance_sees_the_arms_meet_in_the_middle():
    desc, arms = _arms()
    assert clearance(arms["left"], READY, arms["right"], READY) > 0.15
    assert clearance(arms["left"], desc.home_q, arms["right"], desc.home_q) < 0.0  # both tools at the table's centre


def test_timing_delays_one_arm_until_the_other_has_left(reach_plans):
    desc, safety, plans = reach_plans
    _, arms = _arms()
    timing = collision_free_timing({k: plan_timeline(p, desc, safety) for k, p in plans.items()}, arms)
    assert timing.simultaneous_clearance_m < 0.0  # both tools at the centre together
    assert timing.min_clearance_m >= CLEARANCE_M
    delayed = [k for k, d in timing.delays.items() if d > 0]
    assert len(delayed) == 1
    first = plan_timeline(plans["left" if delayed[0] == "right" else "right"], desc, safety)
    assert 0.3 * first.duration < timing.delays[delayed[0]] < first.duration + 0.5


def test_timing_starts_both_together_when_they_never_meet():
    _, arms = _arms()
    tl = {k: Timeline(np.array([0.0, 1.0]), np.array([READY, READY])) for k in ("left", "right")}
    timing = collision_free_timing(tl, arms)
    assert timing.delays == {"left": 0.0, "right": 0.0}


def test_timing_refuses_plans_that_end_in_each_others_way():
    desc, arms = _arms()
    stay = {k: Timeline(np.array([0.0, 1.0]), np.array([READY, desc.home_q])) for k in ("left", "right")}
    with pytest.raises(TimingError, match="even run one after the other"):
        collision_free_timing(stay, arms)


def _reach_plan(desc, safety, q_start: np.ndarray, target_world: np.ndarray, T_world_base: np.ndarray) -> Plan:
    """A plan from q_start to a tool position (orientation kept), close the gripper, and back."""
    model, data = desc.pinocchio_model, desc.pinocchio_model.createData()
    pin.framesForwardKinematics(model, data, q_start)
    T0 = data.oMf[model.getFrameId(desc.tcp_frame)].homogeneous
    T1 = T0.copy()
    T1[:3, 3] = (np.linalg.inv(T_world_base) @ np.r_[target_world, 1.0])[:3]
    dt = 1.0 / desc.control_rate_hz
    there, back = linear_path(T0, T1, dt), linear_path(T1, T0, dt)

    def step(name, path):
        T = np.tile(np.eye(4), (path.n, 1, 1))
        T[:, :3, :3], T[:, :3, 3] = path.R, path.p
        return PathStep(name, np.arange(path.n) * dt, T)

    steps = (step("reach", there), GripperStep("grasp", "close", 0.02, None, 0.3), step("back", back))
    return Plan(desc.name, desc.tcp_frame, q_start, steps, np.eye(4), np.eye(4))


@pytest.fixture(scope="module")
def reach_plans():
    desc = vx300s()
    safety = load_safety_config(desc)
    bases = bimanual_base_poses()
    targets = {"left": np.array([-0.04, 0.0, 0.25]), "right": np.array([0.04, 0.0, 0.25])}
    plans = {k: _reach_plan(desc, safety, READY, targets[k], bases[k]) for k in bases}
    return desc, safety, plans


def _run(reach_plans, timing=None):
    from rigvid.runtime.executive import Executive, ExecutiveConfig
    from rigvid.sim_backends.robots import aloha_bimanual_scene, sim_aloha_bimanual

    desc, safety, plans = reach_plans
    scene = aloha_bimanual_scene()
    for a in scene.arms:
        a.q_init = READY.copy()
    robot = sim_aloha_bimanual(realtime=False, scene=scene)
    _, arms = _arms()
    if timing is None:
        timing = collision_free_timing({k: plan_timeline(p, desc, safety) for k, p in plans.items()}, arms)
    try:
        exs = {}
        for k in plans:
            robot.arms[k].connect()
            robot.arms[k].enable()
            exs[k] = Executive(robot.arms[k], robot.clock, desc, ExecutiveConfig())
        return timing, BimanualRun(plans, exs, robot.grippers, arms, timing).run()
    finally:
        robot.close()


@pytest.mark.slow
def test_the_coordinated_run_keeps_the_arms_apart_and_finishes_both_plans(reach_plans):
    timing, report = _run(reach_plans)
    assert report["ok"], report["message"]
    assert max(timing.delays.values()) > 0.5  # the tools would meet at the centre: one arm waits
    assert report["measured_min_clearance_m"] > 0.0  # the arms as they actually moved never overlapped
    for arm in report["arms"].values():
        assert arm["state"] == "idle" and set(arm["steps"]) == {"reach", "grasp", "back", "return"}
        assert arm["steps"]["reach"]["max_pos_err_mm"] < 10.0


@pytest.mark.slow
def test_without_the_delay_the_same_plans_collide(reach_plans):
    _, report = _run(reach_plans, Timing({"left": 0.0, "right": 0.0}, 0.0, 0.0))
    assert report["ok"]  # in simulation the arms pass through each other ...
    assert report["measured_min_clearance_m"] < 0.0  # ... which the clearance shows: timing is what keeps them apart


def test_arms_at_different_rates_are_refused(reach_plans):
    class Fake:
        def __init__(self, period):
            self.period = period

    with pytest.raises(ValidationError, match="different rates"):
        BimanualRun({}, {"left": Fake(0.02), "right": Fake(0.004)}, {}, {}, Timing({}, 0.0, 0.0))
