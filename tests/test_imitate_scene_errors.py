"""Scene folders and adapter choices: bad input is refused before any stage runs, naming what is wrong and where.

A small synthetic scene (64x48: a table plane at 0.8 m with a block on it) is enough: these
tests exercise the loader and the checks, not the models.
"""
from __future__ import annotations

import contextlib
import importlib.util
import io
from pathlib import Path

import cv2
import numpy as np
import pytest

from rigvid.calibration.calib_file import EYE_TO_HAND, CalibrationFile
from rigvid.drivers.errors import RigvidError, ValidationError
from rigvid.drivers.frames import make_T
from rigvid.runtime.cli import main
from rigvid.skills.adapters import AdapterError, Choices, DepthChoice, MaskChoice, VideoChoice, choices_from_options
from rigvid.skills.pipeline import StageError, new_run, run_stages
from rigvid.skills.scene import open_scene
from rigvid.skills.scene_folder import read_scene_folder, write_scene_folder
from rigvid.skills.video import Video, write_video

W, H = 64, 48
K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
BLOCK = (slice(16, 32), slice(24, 40))


def make_scene(folder: Path, *, mask=True, mesh=True, calib=True) -> Path:
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    depth = np.full((H, W), 0.8)
    depth[BLOCK] = 0.7
    m = np.zeros((H, W), bool)
    m[BLOCK] = True
    from rigvid.skills.o3d import open3d

    box = open3d().geometry.TriangleMesh.create_box(0.05, 0.05, 0.05) if mesh else None
    cal = CalibrationFile(EYE_TO_HAND, make_T(t=(0.5, 0.0, 0.6))) if calib else None
    return write_scene_folder(folder, rgb, depth, K, mask=m if mask else None, mesh=box, calib=cal)


def make_clip(path: Path, n: int = 3, size=(W, H)) -> Path:
    frames = np.zeros((n, size[1], size[0], 3), np.uint8)
    return write_video(Video(frames=frames, fps=30.0), path)


def make_depth(path: Path, n: int = 3, size=(W, H)) -> Path:
    np.savez(path, depth=np.ones((n, size[1], size[0]), np.float32))
    return path


def options(scene_dir: Path, tmp: Path, **overrides) -> dict:
    opts = {"video": [make_clip(tmp / "clip.mp4")], "video_depth": make_depth(tmp / "d.npz")}
    opts.update(overrides)
    return opts


def create(scene_dir: Path, tmp: Path, last: str = "plan", **overrides):
    scene = open_scene(str(scene_dir), tmp / "run")
    choices = choices_from_options(options(scene_dir, tmp, **overrides), False, scene.frame0().mask is not None)
    return new_run(tmp / "run", "pick up the block", scene, 0, choices, last=last)


# --------------------------------------------------------------------------- the folder loader


def test_a_complete_folder_loads_in_si_units(tmp_path):
    folder = read_scene_folder(make_scene(tmp_path / "s"))
    assert folder.frame.rgb.shape == (H, W, 3) and folder.frame.mask.sum() == 16 * 16
    assert folder.frame.depth_m[BLOCK].mean() == pytest.approx(0.7)  # millimetres on disk, metres loaded
    assert folder.mesh_file.name == "mesh.ply" and folder.calib_file.name == "calib.yaml"


@pytest.mark.parametrize("breakage, message", [
    (lambda d: (d / "depth.raw").unlink(), "missing depth: depth.raw"),
    (lambda d: (d / "cam_K.txt").unlink(), "missing cam_K.txt"),
    (lambda d: (d / "start_img.png").unlink(), "missing start_img.png"),
    (lambda d: np.zeros(W * H - 5, "<u2").tofile(d / "depth.raw"), f"expected {W}x{H}"),
    (lambda d: np.full(W * H, 1, "<u2").tofile(d / "depth.raw"), "millimetres"),  # metres written as integers
    (lambda d: cv2.imwrite(str(d / "mask.png"), np.full((H // 2, W // 2), 255, np.uint8)), "mask is 32x24, the RGB image is 64x48"),
    (lambda d: cv2.imwrite(str(d / "mask.png"), np.zeros((H, W), np.uint8)), "the mask is empty"),
    (lambda d: np.savetxt(d / "cam_K.txt", np.array([[60, 0, 300.0], [0, 60, 200.0], [0, 0, 1]])), "principal point"),
])
def test_a_broken_folder_is_refused_naming_the_file(tmp_path, breakage, message):
    folder = make_scene(tmp_path / "s")
    breakage(folder)
    with pytest.raises(ValidationError, match=message):
        read_scene_folder(folder)


def test_an_8_bit_depth_png_is_refused(tmp_path):
    folder = make_scene(tmp_path / "s")
    (folder / "depth.raw").unlink()
    cv2.imwrite(str(folder / "depth.png"), np.full((H, W), 200, np.uint8))
    with pytest.raises(ValidationError, match="16-bit"):
        read_scene_folder(folder)
    cv2.imwrite(str(folder / "depth.png"), np.full((H, W), 800, np.uint16))
    assert read_scene_folder(folder).frame.depth_m.max() == pytest.approx(0.8)


# --------------------------------------------------------------------------- adapter choices


def test_the_command_line_error_names_the_problem(tmp_path):
    folder = make_scene(tmp_path / "s")
    (folder / "depth.raw").unlink()
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(["imitate", "pick up the block", "--scene", str(folder), "--out", str(tmp_path / "run")])
    assert code == 1 and "missing depth" in err.getvalue() and str(folder) in err.getvalue()


def test_a_real_scene_needs_a_monocular_depth_of_the_video(tmp_path):
    folder = make_scene(tmp_path / "s")
    with pytest.raises(AdapterError, match="--video-depth FILE"):
        create(folder, tmp_path, video_depth=None)
    with pytest.raises(AdapterError, match="--video FILE"):
        create(folder, tmp_path, video=None)


def test_no_mesh_for_the_icp_tracker(tmp_path):
    folder = make_scene(tmp_path / "s", mesh=False)
    with pytest.raises(AdapterError, match="needs the object's mesh.*--mesh FILE"):
        create(folder, tmp_path)
    create(folder, tmp_path, last="depth")  # the stages before the tracker need no mesh
    with pytest.raises(AdapterError, match="--mesh .*no such file"):
        create(folder, tmp_path, mesh=tmp_path / "nope.obj")


def test_no_calibration_for_the_plan(tmp_path):
    folder = make_scene(tmp_path / "s", calib=False)
    with pytest.raises(AdapterError, match="calib.yaml.*--calib FILE"):
        create(folder, tmp_path)
    create(folder, tmp_path, last="grasp")
    with pytest.raises(AdapterError, match="--calib .*no such file"):
        create(folder, tmp_path, calib=tmp_path / "calib.yaml")


def test_no_mask_in_the_folder_asks_for_one(tmp_path):
    folder = make_scene(tmp_path / "s", mask=False)
    with pytest.raises(AdapterError, match="no mask.png.*--box"):
        create(folder, tmp_path)
    ctx = create(folder, tmp_path, box=(24, 16, 40, 32), last="mask")
    run_stages(ctx, last="mask")
    assert (cv2.imread(str(ctx.path("mask.png")), cv2.IMREAD_GRAYSCALE) > 0).sum() == 16 * 16


def test_a_user_mask_of_another_size_is_refused_at_the_mask_stage(tmp_path):
    folder = make_scene(tmp_path / "s")
    bad = tmp_path / "bad_mask.png"
    cv2.imwrite(str(bad), np.full((10, 10), 255, np.uint8))
    ctx = create(folder, tmp_path, mask=bad, last="mask")
    with pytest.raises(ValidationError, match="the mask is 10×10 but the image is 64×48"):
        run_stages(ctx, last="mask")


@pytest.mark.parametrize("overrides, package", [
    ({"tracker": "foundationpose"}, "estimater"),
    ({"depth_model": "rolling-depth", "video_depth": None}, "rollingdepth"),
    ({"segmenter": "gdino-sam2"}, "torch"),
    ({"grasp": "anygrasp"}, "gsnet"),
])
def test_an_unavailable_model_adapter_says_what_to_install(tmp_path, overrides, package):
    if importlib.util.find_spec(package) is not None:
        pytest.skip(f"{package} is installed here")
    folder = make_scene(tmp_path / "s")
    with pytest.raises(AdapterError, match=f"{package}.*not installed"):
        create(folder, tmp_path, **overrides)


def test_simulator_only_choices_are_refused_on_a_folder_and_folder_ones_on_the_sim(tmp_path):
    folder = make_scene(tmp_path / "s")
    with pytest.raises(AdapterError, match="only for the simulated scene"):
        create(folder, tmp_path, video_source="simulated", video=None)
    with pytest.raises(AdapterError, match="films its own demonstration"):
        new_run(tmp_path / "sim", "pour", "pour", 0, Choices(video=VideoChoice(source="file", files=("x.mp4",))))
    with pytest.raises(ValidationError, match="--tracker 'nope'"):
        create(folder, tmp_path, tracker="nope")


def test_a_video_of_another_aspect_ratio_or_a_depth_of_another_length_is_refused(tmp_path):
    folder = make_scene(tmp_path / "s")
    ctx = create(folder, tmp_path, video=[make_clip(tmp_path / "wide.mp4", size=(96, 32))], last="video")
    with pytest.raises(StageError, match="96x32 but the scene image is 64x48"):
        run_stages(ctx, last="video")
    ctx = create(folder, tmp_path, video=[make_clip(tmp_path / "big.mp4", size=(128, 96))],
                 video_depth=make_depth(tmp_path / "d5.npz", n=5), last="depth")
    run_stages(ctx, last="mask")  # the same aspect ratio is resized to the scene's size
    with np.load(ctx.path("frames.npz")) as f:
        assert f["rgb"].shape == (3, H, W, 3)
    with pytest.raises(ValidationError, match="5 frames, the video has 3"):
        run_stages(ctx, first="depth", last="depth")


def test_a_recorded_run_reloads_with_its_choices(tmp_path):
    from rigvid.skills.pipeline import load_run

    folder = make_scene(tmp_path / "s")
    ctx = create(folder, tmp_path, depth_fit="object", grasp="sampler")
    again = load_run(ctx.run_dir)
    assert again.choices == ctx.choices and again.choices.depth == DepthChoice(
        model="file", file=str((tmp_path / "d.npz").resolve()), fit="object")
    assert again.choices.mask == MaskChoice(source="scene")
    with pytest.raises(RigvidError, match="not a run folder"):
        load_run(tmp_path)
