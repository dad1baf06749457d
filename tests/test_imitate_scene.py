"""``rigvid imitate --scene DIR``: the real-scene path end to end on the simulated pour scene exported as a folder.

The exported folder is what a user with a real robot brings (start_img.png, depth.raw in
millimetres, cam_K.txt, mask.png, mesh.ply, calib.yaml) plus a video file and a monocular-like
depth npz of its frames; its truth.npz (the simulator's poses) is only used to check the result.
One export and one generic run (~25 s on 2 cores) are shared by the module's tests.
"""
from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rigvid.drivers.errors import RigvidError
from rigvid.drivers.frames import pose_error
from rigvid.runtime.cli import main
from rigvid.runtime.trajectory.grasp import read_grasp
from rigvid.runtime.trajectory.plan import read_plan
from rigvid.runtime.trajectory.rollout import read_rollout
from rigvid.skills.scene_export import DEPTH_FILE, VIDEO_FILE, export_pour_scene
from rigvid.skills.scene_folder import read_truth
from rigvid.skills.testing_servers import FakeChatServer
from rigvid.skills.video import Video, read_video, write_video

COMMAND = "pour water on the plant"


def run_cli(*argv: str) -> tuple[int, dict | None, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    text = out.getvalue()
    return code, json.loads(text) if text.strip() else None, err.getvalue()


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    return export_pour_scene(tmp_path_factory.mktemp("export") / "pour_scene")


@pytest.fixture(scope="module")
def generic_run(scene_dir, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("generic") / "run"
    code, result, err = run_cli("imitate", COMMAND, "--scene", str(scene_dir), "--video", str(scene_dir / VIDEO_FILE),
                                "--video-depth", str(scene_dir / DEPTH_FILE), "--out", str(run_dir), "--json")
    assert code == 0, err
    return run_dir, result


def test_the_generic_path_tracks_the_exported_scene_within_the_targets(scene_dir, generic_run):
    run_dir, result = generic_run
    truth = read_truth(scene_dir / "truth.npz")
    rollout = read_rollout(run_dir / "rollout.json")
    assert rollout.valid.all() and len(rollout.T_cam_obj) == len(truth.T_cam_obj)
    errs = np.array([pose_error(a, b) for a, b in zip(truth.T_cam_obj, rollout.T_cam_obj)])
    assert np.sqrt(np.mean(errs[:, 0] ** 2)) < 0.005  # the target: 5 mm
    assert np.degrees(np.sqrt(np.mean(errs[:, 1] ** 2))) < 3.0  # and 3 deg
    # the stage's own report (from the folder's truth.npz) says the same
    assert result["stages"]["track"]["trans_err_mm_rms"] == pytest.approx(np.sqrt(np.mean(errs[:, 0] ** 2)) * 1e3)
    with np.load(run_dir / "depth.npz") as d:
        aligned = d["aligned_mm"] * 1e-3
    for k in (0, len(aligned) // 2, len(aligned) - 1):
        m = truth.masks[k] & (truth.depth_m[k] > 0)
        assert np.median(np.abs(aligned[k][m] - truth.depth_m[k][m]) / truth.depth_m[k][m]) < 0.01, k


def test_the_generic_path_grasps_the_can_and_plans_with_the_folder_calibration(scene_dir, generic_run):
    run_dir, result = generic_run
    from rigvid.calibration.calib_file import read_calibration

    plan = read_plan(run_dir / "plan.json")
    assert plan.duration > 0
    calib = read_calibration(scene_dir / "calib.yaml")
    np.testing.assert_allclose(read_calibration(run_dir / "calib.yaml").T_base_cam, calib.T_base_cam)
    grasp = read_grasp(run_dir / "grasp.json")
    assert "within the mask" in grasp.metadata["source"]  # no task knowledge: no handle restriction
    # the grasp holds the can: the TCP is within the can's extent (object frame: body r 5 cm, handle up to 21 cm)
    x, y, z = grasp.T_obj_ee[:3, 3]
    assert np.hypot(x, y) < 0.12 and -0.02 < z < 0.25
    # at frame 0 the planned tool pose is the tracked can composed with the grasp
    rollout = read_rollout(run_dir / "rollout.json")
    T_base_ee0 = calib.T_base_cam @ rollout.T_cam_obj[0] @ grasp.T_obj_ee
    assert np.linalg.norm(T_base_ee0[:3, 3] - (calib.T_base_cam @ rollout.T_cam_obj[0])[:3, 3]) < 0.25
    assert result["stages"]["plan"]["robot"] == "xarm7"


def test_task_json_records_the_adapters_and_from_stage_reuses_them(generic_run):
    run_dir, _ = generic_run
    doc = json.loads((run_dir / "task.json").read_text())
    a = doc["adapters"]
    assert (a["video"]["source"], a["mask"]["source"], a["depth"]["model"], a["track"]["tracker"], a["grasp"]["grasp"]) \
        == ("file", "scene", "file", "icp", "sampler")
    assert Path(a["depth"]["file"]).is_absolute() and Path(doc["scene"]).is_absolute()
    grasp_before = (run_dir / "grasp.json").read_text()
    (run_dir / "plan.json").unlink()
    code, result, err = run_cli("imitate", "--from-stage", "grasp", str(run_dir), "--json")
    assert code == 0, err
    assert list(result["stages"]) == ["grasp", "plan"]
    assert (run_dir / "grasp.json").read_text() == grasp_before  # same adapters, same artifacts
    assert (run_dir / "plan.json").is_file()
    code, _, err = run_cli("imitate", "--from-stage", "plan", str(run_dir), "--grasp", "anygrasp")
    assert code == 1 and "fixed when a run is created" in err


def _short_clip(path: Path, frames: np.ndarray) -> Path:
    return write_video(Video(frames=np.ascontiguousarray(frames), fps=30.0, simulated=True), path)


def test_openai_judge_rejects_then_accepts_and_the_kept_attempt_replaces_the_video(scene_dir, tmp_path, monkeypatch):
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    demo = read_video(scene_dir / VIDEO_FILE).frames
    first = _short_clip(tmp_path / "attempt1.mp4", demo[:8])
    second = _short_clip(tmp_path / "attempt2.mp4", demo[::10])
    with FakeChatServer(answers=["No", "Yes."]) as server:
        code, result, err = run_cli(
            "imitate", COMMAND, "--scene", str(scene_dir), "--video", str(first), "--video", str(second),
            "--judge", "openai", "--vlm-model", "local-vlm", "--vlm-base-url", server.base_url,
            "--video-depth", str(scene_dir / DEPTH_FILE), "--to-stage", "filter", "--out", str(tmp_path / "run"), "--json")
        requests = server.requests_to("chat")
    assert code == 0, err
    assert list(result["stages"]) == ["video", "filter"]
    verdicts = json.loads((tmp_path / "run" / "verdicts.json").read_text())
    assert [v["label"] for v in verdicts["verdicts"]] == ["no", "yes"] and verdicts["passed"] is True
    assert [r.json()["model"] for r in requests] == ["local-vlm", "local-vlm"]
    with np.load(tmp_path / "run" / "frames.npz") as f:
        assert len(f["rgb"]) == len(demo[::10])  # attempt 2 is the run's video now
    assert json.loads((tmp_path / "run" / "task.json").read_text())["adapters"]["filter"]["judge"] == "openai"


def test_a_single_video_is_judged_once_and_kept_when_rejected(scene_dir, tmp_path, monkeypatch):
    monkeypatch.delenv("OPENAI_BASE_URL", raising=False)
    clip = _short_clip(tmp_path / "only.mp4", read_video(scene_dir / VIDEO_FILE).frames[:6])
    with FakeChatServer(answers=["No"]) as server:
        code, result, err = run_cli(
            "imitate", COMMAND, "--scene", str(scene_dir), "--video", str(clip), "--judge", "openai",
            "--vlm-base-url", server.base_url, "--video-depth", str(scene_dir / DEPTH_FILE), "--to-stage", "filter",
            "--out", str(tmp_path / "run"), "--json")
        assert len(server.requests_to("chat")) == 1  # a file cannot regenerate
    assert code == 0, err
    assert result["stages"]["filter"]["passed"] is False


def test_foundationpose_is_selected_and_wired_up_to_the_model_call(scene_dir, generic_run, tmp_path, monkeypatch):
    """--tracker foundationpose through the pipeline with a fake estimator (the model cannot run here)."""
    from rigvid.skills import adapters, foundationpose
    from rigvid.skills.pipeline import load_run, run_stages

    truth = read_truth(scene_dir / "truth.npz").T_cam_obj
    calls = []

    class FakeEstimator:
        def __init__(self, model_pts, mesh, **kwargs):
            calls.append(("init", len(model_pts)))
            self.k = 0

        def register(self, K, rgb, depth, ob_mask, iteration):
            calls.append(("register", ob_mask.sum(), float(np.median(depth[ob_mask]))))
            self.k = 0
            return truth[0]

        def track_one(self, rgb, depth, K, iteration):
            self.k += 1
            return truth[self.k]

    class Any:
        def __getattr__(self, name):
            return lambda *a, **k: None

    monkeypatch.setattr(adapters, "require_model", lambda name: None)
    monkeypatch.setattr(foundationpose, "_import_foundationpose", lambda: {
        "FoundationPose": FakeEstimator, "ScorePredictor": Any, "PoseRefinePredictor": Any, "dr": Any()})
    run_dir = tmp_path / "run"
    shutil.copytree(generic_run[0], run_dir)
    doc = json.loads((run_dir / "task.json").read_text())
    doc["adapters"]["track"]["tracker"] = "foundationpose"
    (run_dir / "task.json").write_text(json.dumps(doc))
    out = run_stages(load_run(run_dir), first="track", last="track")
    assert calls[0] == ("init", calls[0][1]) and calls[0][1] > 100  # the folder's mesh.ply, loaded in metres
    assert calls[1][1] > 1000 and 0.3 < calls[1][2] < 2.0  # the mask and metric (aligned) depth reach the model
    rollout = read_rollout(run_dir / "rollout.json")
    assert np.isnan(rollout.score).all() and rollout.valid.all()  # FoundationPose reports no confidence
    np.testing.assert_allclose(rollout.T_cam_obj, truth, atol=1e-9)
    assert out["track"]["trans_err_mm_rms"] < 1e-6
    assert len(list((run_dir / "foundationpose" / "ob_in_cam").iterdir())) == len(truth)


def test_the_truth_is_only_a_report(scene_dir, generic_run, tmp_path):
    """Without truth.npz the same run tracks the same poses and reports no error; a folder has no sim task."""
    from rigvid.skills.pipeline import load_run, run_stages

    bare = tmp_path / "scene"
    shutil.copytree(scene_dir, bare, ignore=shutil.ignore_patterns("truth.npz", "demo*"))
    run_dir = tmp_path / "run"
    shutil.copytree(generic_run[0], run_dir)
    doc = json.loads((run_dir / "task.json").read_text())
    doc["scene"] = str(bare)
    (run_dir / "task.json").write_text(json.dumps(doc))
    ctx = load_run(run_dir)
    out = run_stages(ctx, first="track", last="track")["track"]
    assert out["valid_frames"] == out["frames"] and "trans_err_mm_rms" not in out
    a = read_rollout(run_dir / "rollout.json").T_cam_obj
    b = read_rollout(generic_run[0] / "rollout.json").T_cam_obj
    assert np.max([pose_error(x, y)[0] for x, y in zip(a, b)]) < 1e-6
    assert read_rollout(run_dir / "rollout.json").provenance["video"].startswith("SIMULATED video")
    with pytest.raises(RigvidError, match="not a simulated task"):
        ctx.task


def test_kling_regenerates_when_the_judge_says_no(scene_dir, tmp_path, monkeypatch):
    """--video-source kling with --judge openai: the paper's loop, against the local fake servers."""
    import base64

    from rigvid.skills.testing_servers import FakeKlingServer

    demo = read_video(scene_dir / VIDEO_FILE).frames
    clips = [_short_clip(tmp_path / f"gen{k}.mp4", demo[: 4 + 2 * k]).read_bytes() for k in (1, 2)]
    with FakeKlingServer(access_key="ak-test", secret_key="sk-test", videos=clips, pending_polls=0) as kling, \
            FakeChatServer(answers=["No", "Yes"]) as vlm:
        monkeypatch.setenv("KLING_ACCESS_KEY", "ak-test")
        monkeypatch.setenv("KLING_SECRET_KEY", "sk-test")
        monkeypatch.setenv("KLING_API_BASE", kling.base_url)
        code, result, err = run_cli(
            "imitate", COMMAND, "--scene", str(scene_dir), "--video-source", "kling", "--judge", "openai",
            "--vlm-base-url", vlm.base_url, "--video-depth", str(scene_dir / DEPTH_FILE), "--to-stage", "filter",
            "--out", str(tmp_path / "run"), "--json")
        submits = kling.requests_to("submit")
    assert code == 0, err
    assert len(submits) == 2 and submits[0].json()["prompt"] == COMMAND
    sent = cv2_decode(base64.b64decode(submits[0].json()["image"]))
    assert sent.shape == demo[0].shape  # the scene image is the generator's first frame
    with np.load(tmp_path / "run" / "frames.npz") as f:
        assert len(f["rgb"]) == 8  # the second generation was kept
    provenance = json.loads((tmp_path / "run" / "provenance.json").read_text())
    assert provenance["source"]["generator"] == "kling" and provenance["source"]["attempt"] == 2
    assert len(list((tmp_path / "run" / "generations").glob("kling_*.mp4"))) == 2


def cv2_decode(data: bytes) -> np.ndarray:
    import cv2

    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
