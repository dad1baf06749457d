"""From a pose rollout to a plan and its execution; bad input is refused with its own message and writes nothing."""
from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pinocchio as pin
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rigvid.calibration.calib_file import read_calibration
from rigvid.drivers.descriptions.xarm7 import xarm7
from rigvid.drivers.errors import ValidationError
from rigvid.drivers.frames import from_rotvec, make_T
from rigvid.runtime.cli import main
from rigvid.runtime.ik import dry_run
from rigvid.runtime.planner import build_plan, check_paths, check_plan
from rigvid.runtime.live_tracking import ToolKinematics
from rigvid.runtime.safety_config import Box, load_safety_config
from rigvid.runtime.trajectory.grasp import read_grasp, retarget
from rigvid.runtime.trajectory.path import CartesianLimits, linear_path, spline_path
from rigvid.runtime.trajectory.plan import read_plan
from rigvid.runtime.trajectory.rollout import read_rollout, write_rollout
from rigvid.sim_backends.demo_rollout import record


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    d = tmp_path_factory.mktemp("demo")
    record(d)
    return d


@pytest.fixture
def inputs(demo, tmp_path):
    for name in ("rollout.json", "calib.yaml", "grasp.json"):
        shutil.copy(demo / name, tmp_path / name)
    return tmp_path


def _plan(d, *extra, out="plan.json"):
    return main(["plan", str(d / "rollout.json"), "--calib", str(d / "calib.yaml"), "--grasp", str(d / "grasp.json"),
                 "--robot", "xarm7", "--out", str(d / out), *extra])


def test_sim_rollout_plans_and_runs_within_tracking_targets(inputs, capsys):
    assert _plan(inputs, "--json") == 0
    summary = json.loads(capsys.readouterr().out)
    plan = read_plan(inputs / "plan.json")
    assert [s.name for s in plan.steps] == ["approach", "grasp", "lift", "join", "follow"]
    assert summary["time_scale"] >= 1.0 and summary["dry_run_max_pos_err_mm"] < 1.0
    assert main(["run", str(inputs / "plan.json"), "--robot", "sim-xarm7", "--lockstep", "--json", "--log", str(inputs / "run.mcap")]) == 0
    report = json.loads(capsys.readouterr().out)
    tr = report["tracking"]
    assert report["ok"] and report["state"] == "idle"
    assert tr["rms_pos_err_mm"] <= 2.0 and tr["rms_rot_err_deg"] <= 1.0
    assert tr["max_pos_err_mm"] <= 5.0 and tr["max_rot_err_deg"] <= 3.0
    assert report["duration_s"] == pytest.approx(plan.duration, rel=0.15)


def test_plan_is_never_faster_than_the_video_and_speed_factor_slows_it(inputs, capsys):
    assert _plan(inputs, "--json", "--speed-factor", "0.5") == 0
    slow = json.loads(capsys.readouterr().out)
    assert _plan(inputs, "--json", out="fast.json") == 0
    fast = json.loads(capsys.readouterr().out)
    assert fast["time_scale"] >= 1.0
    assert slow["time_scale"] == pytest.approx(2 * fast["time_scale"], rel=1e-3)


def test_plot_writes_a_picture(inputs, capsys):
    assert _plan(inputs) == 0
    assert main(["plot", str(inputs / "plan.json"), "--out", str(inputs / "plan.png")]) == 0
    assert (inputs / "plan.png").stat().st_size > 10_000


def test_an_obstacle_by_the_elbow_is_avoided_by_a_swivelled_start_configuration(demo):
    """A keep-out box where the elbow ends up from the first start configuration: the 7-joint arm starts with its
    elbow turned instead (the same pre-grasp tool pose), and the plan validates against the box."""
    desc = xarm7()
    safety = load_safety_config(desc, None)
    rollout, grasp, calib = read_rollout(demo / "rollout.json"), read_grasp(demo / "grasp.json"), read_calibration(demo / "calib.yaml")
    free, report = build_plan(rollout, calib.T_base_cam, grasp, desc, safety)
    assert not any("swivelled" in w for w in report.warnings)
    elbow = _link_positions(desc, safety, free, free.q_start, "link4")[-1]
    blocked = dataclasses.replace(safety, keep_out=(Box("obstacle", elbow - 0.03, elbow + 0.03),))
    plan, report = build_plan(rollout, calib.T_base_cam, grasp, desc, blocked)
    used = [w for w in report.warnings if "swivelled" in w]
    assert len(used) == 1 and "; from the first: step 'follow': link link4 would reach" in used[0]
    assert np.linalg.norm(plan.q_start - free.q_start) > 0.3
    tool_pose = ToolKinematics(desc)
    np.testing.assert_allclose(tool_pose(plan.q_start), tool_pose(free.q_start), atol=1e-4)
    check_plan(plan, desc, blocked)
    with pytest.raises(ValidationError, match="link link4 would reach"):
        check_plan(dataclasses.replace(plan, q_start=free.q_start), desc, blocked)


def test_a_path_out_to_full_stretch_is_refused_as_singular_not_as_a_joint_limit():
    desc = xarm7()
    safety = load_safety_config(desc, None)
    q = np.zeros(7)
    q[1], q[3] = -0.7, 0.2  # reaching forward, the elbow almost straight
    T0 = ToolKinematics(desc)(q)
    out = T0[:3, 3] - (0.0, 0.0, 0.267)  # away from the shoulder: straightens the elbow
    path = linear_path(T0, make_T(t=0.15 * out / np.linalg.norm(out)) @ T0, 0.004, CartesianLimits(v=0.1, a=0.5, w=0.5, alpha=1.0))
    with pytest.raises(ValidationError, match=r"cannot be followed near a singular configuration \(the Jacobian's "
                                              r"condition number is \d+ there; the servo slows down from 17 and holds from 30\)"):
        check_paths([("out", path)], desc, safety, q)
    back = linear_path(T0, make_T(t=-0.1 * out / np.linalg.norm(out)) @ T0, 0.004, CartesianLimits(v=0.1, a=0.5, w=0.5, alpha=1.0))
    assert check_paths([("back", back)], desc, safety, q)["max_pos_err"] < 1e-3  # bending the elbow is fine


def _link_positions(desc, safety, plan, q, link) -> np.ndarray:
    """Where ``link`` goes while the IK dry run follows the plan's paths from q."""
    model, limits, dt = desc.pinocchio_model, safety.joint_limits(desc.limits), 1.0 / desc.control_rate_hz
    data, frame, out = model.createData(), model.getFrameId(link), []
    for step in plan.path_steps():
        run = dry_run(model, desc.tcp_frame, limits, spline_path(step.t, step.T, dt), q)
        for qk in run.q:
            pin.framesForwardKinematics(model, data, qk)
            out.append(data.oMf[frame].translation.copy())
        q = run.q_final
    return np.array(out)


def _edit_rollout(d, fn):
    r = read_rollout(d / "rollout.json")
    T = r.T_cam_obj.copy()
    fn(T)
    from dataclasses import replace

    write_rollout(replace(r, T_cam_obj=T), d / "rollout.json")


def _edit_json(path, key, value):
    doc = json.loads(path.read_text())
    doc[key] = value
    path.write_text(json.dumps(doc))


def _edit_calib(d, T):
    doc = yaml.safe_load((d / "calib.yaml").read_text())
    doc["T_base_cam"] = T
    (d / "calib.yaml").write_text(yaml.safe_dump(doc))


CASES = {
    "truncated rollout": (lambda d: (d / "rollout.json").write_text((d / "rollout.json").read_text()[:200]), "rollout.json"),
    "non-finite pose": (lambda d: (d / "rollout.json").write_text((d / "rollout.json").read_text().replace("0.", "NaN, 0.", 1)), "rollout.json"),
    "too few frames": (lambda d: _keep_frames(d, 1), "frame"),
    "millimetres": (lambda d: _edit_rollout(d, lambda T: T[:, :3, 3].__imul__(1000.0)), "millimetres"),
    "jump between frames": (lambda d: _edit_rollout(d, lambda T: T[60:, :3, 3].__iadd__([0.0, 0.3, 0.0])), "frames 59->60"),
    "calibration not rigid": (lambda d: _edit_calib(d, (np.eye(4) * 2).tolist()), "T_base_cam"),
    "calibration in millimetres": (lambda d: _edit_calib(d, make_T(t=(500.0, -800.0, 500.0)).tolist()), "millimetres"),
    "grasp not rigid": (lambda d: _edit_json(d / "grasp.json", "T_obj_ee", [[1, 2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]), "T_obj_ee"),
    "grasp wrong shape": (lambda d: _edit_json(d / "grasp.json", "T_obj_ee", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "4x4"),
    "tool below the table": (lambda d: _edit_json(d / "grasp.json", "T_obj_ee", make_T(np.diag([1.0, -1.0, -1.0]), (0, 0, -0.09)).tolist()), "below the table"),
    "outside the workspace": (lambda d: _edit_json(d / "grasp.json", "T_obj_ee", make_T(np.diag([1.0, -1.0, -1.0]), (0.0, 0.0, 0.9)).tolist()), "outside the workspace"),
    "unreachable within joint limits": (lambda d: _edit_json(d / "grasp.json", "T_obj_ee", make_T(np.diag([1.0, -1.0, -1.0]), (0.3, 0.0, 0.3)).tolist()), "reachable"),
    "missing grasp file": (lambda d: (d / "grasp.json").unlink(), "no such file"),
    "eye-in-hand calibration": (lambda d: _to_eye_in_hand(d), "eye-in-hand"),
}


def _keep_frames(d, n):
    doc = json.loads((d / "rollout.json").read_text())
    doc["frames"] = doc["frames"][:n]
    (d / "rollout.json").write_text(json.dumps(doc))


def _to_eye_in_hand(d):
    doc = yaml.safe_load((d / "calib.yaml").read_text())
    doc["T_ee_cam"] = doc.pop("T_base_cam")
    (d / "calib.yaml").write_text(yaml.safe_dump(doc))


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_refused_with_its_own_message_and_no_plan(case, inputs, capsys):
    corrupt, expected = CASES[case]
    (inputs / "plan.json").write_text("stale plan")  # must not survive a failed planning
    corrupt(inputs)
    assert _plan(inputs) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("rigvid: error:") and "\n" not in err
    assert expected in err, err
    assert not (inputs / "plan.json").exists()


def test_messages_differ_between_cases(demo, tmp_path, capsys):
    seen = set()
    for i, case in enumerate(sorted(CASES)):
        d = tmp_path / str(i)
        d.mkdir()
        for name in ("rollout.json", "calib.yaml", "grasp.json"):
            shutil.copy(demo / name, d / name)
        CASES[case][0](d)
        _plan(d)
        seen.add(capsys.readouterr().err.split(" (removed")[0])
    assert len(seen) == len(CASES)


def test_foundationpose_directory_needs_fps_and_plans_with_it(demo, tmp_path, capsys):
    r = read_rollout(demo / "rollout.json")
    (tmp_path / "ob_in_cam").mkdir()
    for i, T in enumerate(r.T_cam_obj):
        np.savetxt(tmp_path / "ob_in_cam" / f"{i:06d}.txt", T)
    np.savetxt(tmp_path / "cam_K.txt", r.camera.K)
    args = ["plan", str(tmp_path), "--calib", str(demo / "calib.yaml"), "--grasp", str(demo / "grasp.json"), "--out", str(tmp_path / "p.json")]
    assert main(args) == 1
    assert "fps" in capsys.readouterr().err
    assert main(args + ["--fps", "30"]) == 0


def test_run_refuses_a_tampered_plan_before_moving(inputs, capsys):
    assert _plan(inputs) == 0
    doc = json.loads((inputs / "plan.json").read_text())
    doc["steps"][-1]["pose"][10][2] = -0.2  # below the table
    (inputs / "plan.json").write_text(json.dumps(doc))
    assert main(["run", str(inputs / "plan.json"), "--robot", "sim-xarm7", "--lockstep", "--log", str(inputs / "run.mcap")]) == 1
    assert "below the table" in capsys.readouterr().err


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_garbage_files_give_one_line_errors(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("garbage")
    for name in ("rollout.json", "calib.yaml", "grasp.json"):
        (d / name).write_bytes(data)
    import contextlib
    import io

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert _plan(d) == 1
    assert err.getvalue().startswith("rigvid: error:") and err.getvalue().count("\n") == 1
    assert not (d / "plan.json").exists()


@settings(max_examples=20, deadline=None)
@given(st.lists(st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(0.2, 2)), min_size=2, max_size=10),
       st.tuples(st.floats(-2, 2), st.floats(-2, 2), st.floats(-2, 2)))
def test_identity_grasp_reproduces_the_object_path(frames, calib_rotvec):
    T_cam_obj = np.array([from_rotvec(f[:3], f[3:]) for f in frames])
    T_base_cam = from_rotvec(calib_rotvec, (0.3, -0.5, 0.6))
    T_base_obj, T_base_ee = retarget(T_base_cam, T_cam_obj, np.eye(4))
    np.testing.assert_allclose(T_base_ee, T_base_obj, atol=1e-12)
    np.testing.assert_allclose(T_base_obj, np.einsum("ij,njk->nik", T_base_cam, T_cam_obj), atol=1e-12)
