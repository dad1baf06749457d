"""The simulated pour scene exported as an RGB-D scene folder: the generic path's input, with known truth.

:func:`export_pour_scene` renders the task's demonstration once and writes what a user with a
real robot would bring (``rigvid.skills.scene_folder``): frame 0 as start_img.png, its rendered
depth as the sensor's uint16 millimetres (depth.raw), cam_K.txt, the can's mask.png, the can's
mesh (mesh.ply), the true camera pose (calib.yaml); and beside them what the user's tools would
produce: the demonstration as demo.mp4 (SIMULATED in its sidecar) and a monocular-like depth
of its frames (demo_depth.npz, ``distort_depth``: unknown scale and shift, flicker, noise).
truth.npz holds the simulator's poses, depth and masks, which ``rigvid imitate`` uses only to
report errors. Then ``rigvid imitate "..." --scene DIR --video DIR/demo.mp4 --video-depth
DIR/demo_depth.npz`` runs the real-scene path end to end.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rigvid.skills.scene_folder import SceneTruth, write_scene_folder

VIDEO_FILE = "demo.mp4"
DEPTH_FILE = "demo_depth.npz"


def export_pour_scene(folder: str | Path, seed: int = 0, depth_seed: int | None = None) -> Path:
    """Write the pour scene of ``seed`` as a scene folder plus demo.mp4 and demo_depth.npz; returns the folder."""
    from rigvid.skills.depth_align import distort_depth
    from rigvid.skills.objects import part_mesh
    from rigvid.skills.pour import pour_task
    from rigvid.skills.scene import SimTaskScene
    from rigvid.skills.sim_demo import render_demonstration
    from rigvid.skills.video import Video, write_video

    folder = Path(folder)
    task = pour_task(seed)
    rec = render_demonstration(task)
    write_scene_folder(
        folder, rec.rgb[0], rec.depth_m[0], rec.K, mask=rec.masks[0], mesh=part_mesh(task.active_model),
        calib=SimTaskScene(task, folder).calibration(),
        truth=SceneTruth(rec.T_cam_obj, rec.depth_m, rec.masks))
    video = Video(frames=rec.rgb, fps=rec.fps, simulated=True,
                  source={"generator": "rigvid simulated demonstration (exported pour scene)", "seed": seed})
    write_video(video, folder / VIDEO_FILE)
    rng = np.random.default_rng(1000 + seed if depth_seed is None else depth_seed)
    pred, params = distort_depth(rec.depth_m, rng)
    np.savez_compressed(folder / DEPTH_FILE, depth=pred.astype(np.float32), space="depth",
                        true_scale=params.scale, true_shift=params.shift)
    return folder
