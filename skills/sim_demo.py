"""A SIMULATED demonstration as a video source: a task's scene rendered while its objects move along the demonstration.

:class:`SimulatedDemonstration` implements :class:`~rigvid.skills.video.VideoSource`. Every
object that moves in the task's demonstration (``SimTask.demonstration``) is placed
kinematically at its T_world_obj(t) in every frame (no physics, no hand, the arm parked out
of the way) and the task's camera renders RGB, z-depth and a segmentation of the active
object. The returned :class:`Video` has ``simulated=True``; the ground truth (T_cam_obj of
the active object per frame, the rendered depth, its masks) stays on the source as
:class:`DemoRecording`, for evaluation and for the "monocular-like" depth stage.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from rigvid.drivers.frames import invert
from rigvid.sim_backends.world import SimWorld
from rigvid.skills.video import Video


@dataclass(frozen=True)
class DemoRecording:
    """Ground truth of one rendered demonstration (camera frame, metres)."""

    rgb: np.ndarray  # (N, H, W, 3) uint8
    depth_m: np.ndarray  # (N, H, W) float32 z-depth, 0 = nothing
    masks: np.ndarray  # (N, H, W) bool: pixels of the active object
    T_cam_obj: np.ndarray  # (N, 4, 4)
    T_world_cam: np.ndarray  # (4, 4)
    K: np.ndarray  # (3, 3)
    fps: float


class SceneRenderer:
    """Offscreen RGB, depth and per-body segmentation of one scene camera (its own MjData)."""

    def __init__(self, world: SimWorld, camera: str):
        self.world, self.camera = world, camera
        spec = world.index.cameras[camera]
        self._data = mujoco.MjData(world.model)
        self._renderer = mujoco.Renderer(world.model, height=spec.height, width=spec.width)

    def render(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb uint8, z-depth float32 m with 0 = background, body id per pixel, -1 = none)."""
        model, r = self.world.model, self._renderer
        self.world.snapshot(self._data)
        r.update_scene(self._data, camera=self.camera)
        rgb = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(self._data, camera=self.camera)
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        far = model.vis.map.zfar * model.stat.extent
        depth[depth >= 0.999 * far] = 0.0
        r.enable_segmentation_rendering()
        r.update_scene(self._data, camera=self.camera)
        seg = r.render()
        r.disable_segmentation_rendering()
        ids, types = seg[..., 0], seg[..., 1]
        geom = types == int(mujoco.mjtObj.mjOBJ_GEOM)
        body = np.full(ids.shape, -1, dtype=int)
        body[geom] = model.geom_bodyid[ids[geom]]
        return rgb, depth, body

    def close(self) -> None:
        self._renderer.close()


def render_demonstration(task) -> DemoRecording:
    """Render every frame of the task's demonstration with the arm parked (see the module docstring)."""
    world = SimWorld(task.scene(parked=True))
    renderer = SceneRenderer(world, task.camera)
    spec = world.index.cameras[task.camera]
    T_cam_world = invert(spec.T_world_cam)
    active_body = world.index.objects[task.active]
    motion = task.demonstration()
    n = len(motion[task.active])
    rgb, depth, masks, poses = [], [], [], []
    try:
        for k in range(n):
            for name, T_world_obj in motion.items():
                world.set_object_pose(name, T_world_obj[k])
            c, d, b = renderer.render()
            rgb.append(c)
            depth.append(d)
            masks.append(b == active_body)
            poses.append(T_cam_world @ world.object_pose(task.active))
    finally:
        renderer.close()
    return DemoRecording(np.stack(rgb), np.stack(depth), np.stack(masks), np.stack(poses), spec.T_world_cam.copy(),
                         spec.intrinsics.K.copy(), task.fps)


class SimulatedDemonstration:
    """A VideoSource that films the task's demonstration in MuJoCo (SIMULATED, not a generated video)."""

    def __init__(self, task):
        self.task = task
        self.recording: DemoRecording | None = None

    def generate(self, image_rgb: np.ndarray, command: str, attempt: int) -> Video:
        """Render the demonstration (once; later attempts return the same frames). The image is not used."""
        if self.recording is None:
            self.recording = render_demonstration(self.task)
        source = {
            "generator": f"rigvid simulated demonstration (MuJoCo, {self.task.active} moved kinematically, no hand)",
            "command": command,
            "attempt": attempt,
            "scene": self.task.name,
            "robot": self.task.robot,
            "seed": self.task.seed,
        }
        return Video(frames=self.recording.rgb, fps=self.recording.fps, source=source, simulated=True)
