"""The real-scene path on the real RGB-D frame of ``../shared/data/rigvid_sample_scene`` (skipped without it).

The folder has no mesh and no calibration, so the stages that can run there are run: the
folder loader, the mask (its mask.png, or a user box), the CPU grasp sampler on frame 0
within the mask, and the depth alignment of a monocular-like prediction (a known synthetic
distortion of the real depth, or a fake RollingDepth) to the real first frame.
"""
from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy import ndimage

from rigvid.runtime.cli import main
from rigvid.skills.active_object import mask_box
from rigvid.skills.depth_align import distort_depth
from rigvid.skills.rgbd import project
from rigvid.skills.scene_folder import read_scene_folder
from rigvid.skills.video import Video, write_video

COMMAND = "pour water on the plant"


@pytest.fixture
def sample(shared_dir) -> Path:
    folder = shared_dir / "data" / "rigvid_sample_scene"
    if not folder.is_dir():
        pytest.skip(f"{folder} is absent")
    return folder


@pytest.fixture
def still_clip(sample, tmp_path) -> Path:
    """Three copies of the start image: a static "video" of the scene (the stages need one)."""
    rgb = read_scene_folder(sample).frame.rgb
    return write_video(Video(frames=np.stack([rgb] * 3), fps=30.0), tmp_path / "still.mp4")


def imitate(*argv: str) -> dict:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["imitate", COMMAND, *argv, "--json"])
    assert code == 0, err.getvalue()
    return json.loads(out.getvalue())


def test_the_sample_scene_loads_as_a_scene_folder(sample):
    folder = read_scene_folder(sample)
    f = folder.frame
    assert f.rgb.shape == (720, 1280, 3) and f.depth_m.shape == (720, 1280) and f.mask.any()
    assert 0.3 < np.median(f.depth_m[f.mask & (f.depth_m > 0)]) < 0.6  # the can, about 40 cm away
    assert folder.mesh_file is None and folder.calib_file is None and folder.truth_file is None


@pytest.mark.parametrize("mask_option", ["scene", "box"])
def test_mask_then_the_cpu_grasp_sampler_on_the_real_can(sample, still_clip, tmp_path, mask_option):
    from rigvid.skills.frame0_grasp import frame0_grasps
    from rigvid.skills.pipeline import _mask, load_run

    true_mask = read_scene_folder(sample).frame.mask
    extra = ["--box", ",".join(str(v) for v in mask_box(true_mask))] if mask_option == "box" else []
    np.savez(tmp_path / "d.npz", depth=np.ones((3, 720, 1280), np.float32))
    result = imitate("--scene", str(sample), "--video", str(still_clip), "--video-depth", str(tmp_path / "d.npz"),
                     *extra, "--to-stage", "mask", "--out", str(tmp_path / "run"))
    assert list(result["stages"]) == ["video", "filter", "mask"]
    ctx = load_run(tmp_path / "run")
    mask = _mask(ctx)
    assert (mask >= true_mask).all()  # the scene's mask itself, or the filled box around it
    assert (mask == true_mask).all() if mask_option == "scene" else mask.sum() > 1.5 * true_mask.sum()
    frame = ctx.scene.frame0()
    grasps, info = frame0_grasps(ctx.choices.grasp, frame.rgb, frame.depth_m, mask, frame.K, ctx.seed)
    assert grasps and info["sampler"] == "CPU antipodal sampler"
    boundary = ndimage.binary_dilation(true_mask, iterations=10)  # even from a filled box: on the can
    for g in grasps:
        uv, _ = project(g.contacts.mean(axis=0)[None], frame.K)
        u, v = np.rint(uv[0]).astype(int)
        assert boundary[v, u]
    assert [g.score for g in grasps] == sorted((g.score for g in grasps), reverse=True)


@pytest.mark.parametrize("fit", ["object", "static"])
def test_depth_alignment_recovers_a_known_distortion_of_the_real_depth(sample, still_clip, tmp_path, fit):
    real = read_scene_folder(sample).frame
    pred, params = distort_depth(np.stack([real.depth_m] * 3), np.random.default_rng(7), scale=1.7, shift=-0.2)
    np.savez(tmp_path / "pred.npz", depth=pred.astype(np.float32))
    result = imitate("--scene", str(sample), "--video", str(still_clip), "--video-depth", str(tmp_path / "pred.npz"),
                     "--depth-fit", fit, "--to-stage", "depth", "--out", str(tmp_path / "run"))
    assert result["stages"]["depth"]["object_rel_err_frame0"] < 0.01
    diag = json.loads((tmp_path / "run" / "depth.json").read_text())
    s0, b0 = params.frame_affine(0)
    assert diag["fits"][0]["scale"] == pytest.approx(s0, rel=0.02)
    assert diag["fits"][0]["shift"] == pytest.approx(b0, abs=0.02)
    with np.load(tmp_path / "run" / "depth.npz") as d:
        aligned = d["aligned_mm"] * 1e-3
    obj = ndimage.binary_erosion(real.mask, iterations=3) & (real.depth_m > 0)
    for k in range(3):
        assert np.median(np.abs(aligned[k][obj] - real.depth_m[obj]) / real.depth_m[obj]) < 0.01, k


def test_rolling_depth_is_selected_and_fitted_in_inverse_depth(sample, still_clip, tmp_path, monkeypatch):
    """--depth-model rolling-depth through the pipeline, with a fake pipeline in place of the model."""
    from rigvid.skills import adapters
    from rigvid.skills.rolling_depth import RollingDepthConfig, RollingDepthEstimator

    depth = read_scene_folder(sample).frame.depth_m
    inverse = np.where(depth > 0, 1.0 / np.where(depth > 0, depth, 1.0), np.nan)
    inverse = np.where(np.isfinite(inverse), inverse, np.nanmedian(inverse)).astype(np.float32)
    seen = []

    def fake_pipeline(frames, **settings):
        seen.append(frames.shape)
        return np.stack([inverse] * frames.shape[0])  # larger = nearer, as RollingDepth

    monkeypatch.setattr(adapters, "require_model", lambda name: None)
    monkeypatch.setattr(adapters, "depth_estimator",
                        lambda choice: RollingDepthEstimator(fake_pipeline, RollingDepthConfig(processing_res=0)))
    (tmp_path / "weights").mkdir()
    result = imitate("--scene", str(sample), "--video", str(still_clip), "--depth-model", "rolling-depth",
                     "--rolling-depth-checkpoint", str(tmp_path / "weights"), "--depth-fit", "object",
                     "--to-stage", "depth", "--out", str(tmp_path / "run"))
    assert seen == [(3, 3, 720, 1280)]  # the video's frames reached the model call
    diag = json.loads((tmp_path / "run" / "depth.json").read_text())
    assert "inverse space" in diag["alignment"] and diag["fits"][0]["scale"] > 0
    assert result["stages"]["depth"]["object_rel_err_frame0"] < 0.01
    assert cv2.imread(str(tmp_path / "run" / "mask.png"), cv2.IMREAD_GRAYSCALE).any()
