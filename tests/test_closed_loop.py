"""The closed-loop runner on sim-xarm7 (lockstep) with a scripted tracker: backtracking, re-alignment, loss, bound.

The tracker here sees a virtual object held rigidly by the tool, T_base_obj = T_base_tcp(measured
q) T_tcp_obj, and each test scripts what goes wrong: the object displaced for a moment (as by a
push), turned in the grasp for good (a slip), or not seen at all. Everything else is the real
runtime: executive, IK servo, safety supervisor, pose filter, deviation monitor, re-planning.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigvid.drivers.frames import invert, make_T, pose_error
from rigvid.runtime.closed_loop import ClosedLoopConfig, ClosedLoopRunner, reestimate_grasp, right_multiply
from rigvid.runtime.live_tracking import LiveTracker, LockstepFrames, ToolKinematics
from rigvid.runtime.planner import check_plan
from rigvid.runtime.session import executive_session
from rigvid.runtime.trajectory.path import linear_path, resume_path, retrace_path
from rigvid.runtime.trajectory.plan import GripperStep, PathStep, Plan
from rigvid.skills.tracker import TrackResult

FPS = 30.0
#: The follow step carries the object this far (m, base frame): about 1.5 s at the automatic speed.
CARRY = np.array([0.05, 0.25, 0.10])
#: The object in the tool: 5 cm below the TCP along the tool axis, a little turned.
T_TCP_OBJ = make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), (0.0, 0.0, 0.05))
T_BASE_CAM = make_T(Rotation.from_euler("xyz", [-120, 0, 90], degrees=True).as_matrix(), (1.2, 0.0, 0.6))


class ScriptedTracker:
    """A tracker reporting the virtual object; ``script(t, T_base_obj) -> (T_base_obj, ok)`` perturbs it.

    The object rests where the plan grasps it until the grasp step, then moves with the tool.
    """

    raycaster = SimpleNamespace(center=np.zeros(3), depth_image=lambda K, T, shape: np.ones(shape))

    def __init__(self, ex, script=None):
        self.ex, self.script = ex, script
        self.T_tcp_obj = T_TCP_OBJ.copy()
        self.T_resting: np.ndarray | None = None
        self.held = False
        self.registrations = 0

    def register(self, rgb, depth, mask, K, T_init=None):
        self.registrations += 1
        return self._result()

    def track(self, rgb, depth, K, T_pred=None):
        return self._result()

    def _result(self) -> TrackResult:
        T = self.ex.tool_pose() @ self.T_tcp_obj if self.held else self.T_resting
        ok = True
        if self.script is not None:
            T, ok = self.script(self.ex.clock.now(), T)
        return TrackResult(invert(T_BASE_CAM) @ T, 0.95 if ok else 0.0, ok, reason="" if ok else "occluded")


class FakeCamera:
    def __init__(self, clock):
        self.clock = clock

    def read(self):
        return SimpleNamespace(rgb=np.zeros((4, 4, 3), np.uint8), depth=np.zeros((4, 4)), t=self.clock.now())


def _plan(ex) -> Plan:
    """Approach 5 cm down, close, then carry the object 15 cm forward and 10 cm up while turning 20 deg."""
    desc = ex.description
    T_pre = ex.tool_pose()
    T_grasp = make_T(T_pre[:3, :3], T_pre[:3, 3] + [0.0, 0.0, -0.05])
    T_end = make_T(T_grasp[:3, :3] @ Rotation.from_euler("z", 20, degrees=True).as_matrix(), T_grasp[:3, 3] + CARRY)

    def step(name, T0, T1) -> PathStep:
        path = linear_path(T0, T1, 0.02)
        T = np.tile(np.eye(4), (path.n, 1, 1))
        T[:, :3, :3], T[:, :3, 3] = path.R, path.p
        return PathStep(name, np.arange(path.n) * 0.02, T)

    steps = (step("approach", T_pre, T_grasp), GripperStep("grasp", "close", 0.0, None, 0.3), step("follow", T_grasp, T_end))
    return Plan(robot=desc.name, tcp_frame=desc.tcp_frame, q_start=ex.status.q.copy(), steps=steps,
                T_obj_ee=invert(T_TCP_OBJ), T_base_cam=T_BASE_CAM)


ex_plan: list = []  # the plan of the run in progress, for scripts that need it


def _run(script=None, config=ClosedLoopConfig(), tracker_hook=None):
    with executive_session("sim-xarm7", realtime=False) as (robot, ex):
        plan = _plan(ex)
        ex_plan[:] = [plan]
        tracker = ScriptedTracker(ex, script)
        tracker.T_resting = plan.steps[0].T[-1] @ T_TCP_OBJ
        if tracker_hook is not None:
            tracker_hook(tracker, ex)
        live = LiveTracker(tracker, np.eye(3), T_BASE_CAM, tool=ToolKinematics(ex.description))
        frames = LockstepFrames(ex, FakeCamera(ex.clock), live, FPS)
        states = []

        def on_step(name, _ex):
            tracker.held = tracker.held or name == "follow"

        runner = ClosedLoopRunner(plan, ex, robot.grippers["arm"], frames, ex.supervisor.safety,
                                  realtime=False, config=config, on_step=on_step)
        ex._tick_hook = lambda e: states.append((e.clock.now(), e.state.value, e.status.plan_time if e.status else 0.0))
        report = runner.run()
        final_tool = ex.tool_pose()
    return report, plan, tracker, final_tool, states


def _in_band(T: np.ndarray, plan: Plan) -> bool:
    """The object between 30 % and 40 % of the way along the carry (a place, so it recurs after a backtrack)."""
    start = plan.steps[0].T[-1] @ T_TCP_OBJ
    s = float(np.dot(T[:3, 3] - start[:3, 3], CARRY) / np.dot(CARRY, CARRY))
    return 0.3 <= s <= 0.4


def _follow_end_object(plan: Plan) -> np.ndarray:
    return plan.steps[-1].T[-1] @ invert(plan.T_obj_ee)


def test_no_perturbation_no_recovery():
    report, plan, _, final_tool, _ = _run()
    with executive_session("sim-xarm7", realtime=False) as (_, ex):
        check_plan(plan, ex.description, ex.supervisor.safety)  # the test plan itself is feasible
    assert report["ok"], report["message"]
    assert report["deviations_detected"] == 0 and report["backtracks"] == 0 and report["realignments"] == 0
    dpos, drot = pose_error(plan.steps[-1].T[-1], final_tool)
    assert dpos < 0.002 and drot < np.radians(0.5)


def test_a_brief_displacement_backtracks_to_the_last_matching_point_and_resumes():
    window = {}

    def hook(tracker, ex):

        def displaced(t, T):
            if "start" not in window and tracker.held and _in_band(T, ex_plan[0]):
                window["start"], window["plan_time"] = t, ex.status.plan_time
            if "start" in window and t < window["start"] + 0.25:
                return make_T(T[:3, :3], T[:3, 3] + [0.0, 0.06, 0.0]), True
            return T, True
        tracker.script = displaced

    report, plan, _, final_tool, states = _run(tracker_hook=hook)
    assert report["ok"], report["message"]
    assert report["deviations_detected"] == 1 and report["backtracks"] == 1 and report["realignments"] == 0
    rec = report["recoveries"][0]
    assert rec["action"] == "backtrack"
    # Back to the last frame that matched: the one before the displacement, one frame of plan time earlier at most.
    assert window["plan_time"] - 1.5 / FPS <= rec["backtrack_to"] <= window["plan_time"] + 1e-6
    assert rec["latency_frames"] is None  # no ground truth given
    kinds = [e["kind"] for e in report["events"]]
    assert kinds.index("deviation") < kinds.index("backtrack") < kinds.index("resume")
    assert "backtracking" in {s for _, s, _ in states}  # the executive shows the recovery as its own state
    dpos, drot = pose_error(plan.steps[-1].T[-1], final_tool)  # the plan was finished after all
    assert dpos < 0.002 and drot < np.radians(0.5)


def test_a_turn_in_the_grasp_is_realigned_so_the_object_ends_where_planned():
    turned = make_T(Rotation.from_euler("y", 30, degrees=True).as_matrix(), (0.0, 0.01, 0.0)) @ T_TCP_OBJ
    slip = {}

    def hook(tracker, ex):
        def script(t, T):
            if tracker.held and _in_band(T, ex_plan[0]) and "at" not in slip:
                slip["at"] = t
                tracker.T_tcp_obj = turned  # from now on the object sits differently in the tool
            return T, True
        tracker.script = script

    report, plan, tracker, final_tool, _ = _run(tracker_hook=hook)
    assert report["ok"], report["message"]
    assert report["realignments"] == 1 and report["backtracks"] == 0
    assert np.allclose(report["T_obj_ee"], invert(turned), atol=1e-3)
    final_object = final_tool @ turned
    dpos, drot = pose_error(_follow_end_object(plan), final_object)
    assert dpos < 0.003 and drot < np.radians(1.0), (dpos, np.degrees(drot))


def test_a_short_tracker_loss_holds_reacquires_and_continues():
    def occluded(t, T):
        return T, not (1.6 < t < 2.3)

    report, plan, tracker, final_tool, states = _run(occluded)
    assert report["ok"], report["message"]
    assert report["deviations_detected"] == 0
    assert any(s == "holding" for t, s, _ in states if 1.6 < t < 2.5)  # the executive's stale-tracker hold
    assert tracker.registrations >= 2  # the start, then at least one re-acquisition
    assert "tracker_lost" in [e["kind"] for e in report["events"]]
    dpos, _ = pose_error(plan.steps[-1].T[-1], final_tool)
    assert dpos < 0.002


def test_a_long_tracker_loss_aborts_with_a_plain_reason():
    report, *_ = _run(lambda t, T: (T, t < 1.6), ClosedLoopConfig(loss_timeout_s=1.0))
    assert not report["ok"]
    assert "lost the object for" in report["message"]
    assert report["state"] == "idle"  # aborted in a controlled way, not faulted


def test_recoveries_are_bounded():
    def hook(tracker, ex):
        def displaced_at_a_place(t, T):  # recurs each time the object passes there again
            if tracker.held and _in_band(T, ex_plan[0]):
                return make_T(T[:3, :3], T[:3, 3] + [0.0, 0.06, 0.0]), True
            return T, True
        tracker.script = displaced_at_a_place

    report, *_ = _run(tracker_hook=hook, config=ClosedLoopConfig(max_recoveries=1))
    assert not report["ok"]
    assert "after 1 recoveries" in report["message"]
    assert report["backtracks"] == 1 and report["deviations_detected"] == 2


def test_an_infeasible_realignment_is_rejected_before_anything_moves():
    def hook(tracker, ex):
        def script(t, T):
            if tracker.held and _in_band(T, ex_plan[0]):
                tracker.T_tcp_obj = make_T(t=(0.0, 0.0, -1.5)) @ T_TCP_OBJ  # "the object" 1.5 m away: unreachable
            return T, True
        tracker.script = script

    report, *_ = _run(tracker_hook=hook, config=ClosedLoopConfig(grasp_change=(0.01, np.radians(6.0))))
    assert not report["ok"]
    assert report["message"].startswith("re-alignment rejected, nothing moved")


# ----------------------------------------------------------------------------- the arithmetic


def test_reestimated_grasp_and_right_multiply_put_the_object_back_on_its_plan():
    rng = np.random.default_rng(3)
    T_obj_ee = make_T(Rotation.random(random_state=rng).as_matrix(), rng.normal(size=3) * 0.05)
    tool = linear_path(make_T(t=(0.4, 0.0, 0.3)), make_T(Rotation.from_euler("x", 40, degrees=True).as_matrix(), (0.5, 0.1, 0.4)), 0.004)
    object_plan = [tool.pose(k) @ invert(T_obj_ee) for k in range(tool.n)]
    slipped = T_obj_ee @ make_T(Rotation.from_euler("y", 25, degrees=True).as_matrix(), (0.0, 0.01, 0.0))
    k = tool.n // 2
    T_base_obj_seen = tool.pose(k) @ invert(slipped)  # the object as tracked, the tool on its plan
    new = reestimate_grasp(T_base_obj_seen, tool.pose(k))
    assert np.allclose(new, slipped, atol=1e-9)
    corrected = right_multiply(tool, invert(T_obj_ee) @ new)
    for j in (0, k, tool.n - 1):
        assert np.allclose(corrected.pose(j) @ invert(new), object_plan[j], atol=1e-9)


def test_retrace_and_resume_follow_the_path_from_rest():
    R1 = Rotation.from_euler("z", 60, degrees=True).as_matrix()
    path = linear_path(make_T(t=(0.4, 0.0, 0.3)), make_T(R1, (0.6, 0.2, 0.3)), 0.004)
    back = retrace_path(path, 0.8 * path.duration, 0.2 * path.duration, 0.004)
    assert np.allclose(back.pose(0), path.at(0.8 * path.duration).homogeneous, atol=1e-9)
    assert np.allclose(back.pose(back.n - 1), path.at(0.2 * path.duration).homogeneous, atol=1e-9)
    v, _ = back.speeds()
    assert v[0] < 1e-3 and v[-1] < 1e-3  # at rest at both ends
    v_path, _ = path.speeds()
    assert v.max() <= 0.6 * v_path.max() + 1e-3  # never faster than the plan's rate limit allows
    # every retraced pose lies on the original path
    for k in range(0, back.n, 25):
        d = np.linalg.norm(path.p - back.p[k], axis=1).min()
        assert d < 5e-4
    rest = resume_path(path, 0.5 * path.duration, 0.004, ramp_s=0.5)
    assert np.allclose(rest.pose(0), path.at(0.5 * path.duration).homogeneous, atol=1e-9)
    assert np.allclose(rest.pose(rest.n - 1), path.pose(path.n - 1), atol=1e-9)
    v_rest, _ = rest.speeds()
    assert v_rest[0] < 1e-3  # starts at rest, although the plan is moving there
    assert abs(rest.duration - (0.5 * path.duration + 0.25)) < 0.01  # half a ramp's worth of time lost


def test_closed_loop_config_rejects_nonsense():
    from rigvid.drivers.errors import ValidationError

    with pytest.raises(ValidationError, match="max_recoveries"):
        ClosedLoopConfig(max_recoveries=-1)
