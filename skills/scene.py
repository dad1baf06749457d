"""Where the imitation stages get the scene from: a simulated task's scene or an RGB-D scene folder.

A :class:`SceneSource` gives what the paper's inputs are — the first frame's RGB, its real
(sensor) depth and intrinsics — plus what later stages need: the active-object mask if the
scene has one, the object's mesh (the tracker), the camera calibration (the plan) and the
robot. :class:`SimTaskScene` answers from the simulator for a task of the library
(``skills/tasks.py``; its "sensor" depth is the rendered depth of the demonstration's first
frame, read from the run folder's ground_truth.npz, so the video stage must run first);
:class:`FolderScene` from a folder the user recorded (``rigvid.skills.scene_folder``).

Two answers exist only where they are known: :meth:`SceneSource.truth` (object poses, depth
and masks of the video's frames; the simulator's, or a folder's optional truth.npz) is used
for error reports and never as input; :meth:`SceneSource.grasp_hint` is task knowledge (e.g.
the pour can's handle region and nominal grasp), absent for a generic scene.
"""
from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

from rigvid.drivers.errors import RigvidError, ValidationError
from rigvid.skills.rgbd import RgbdFrame
from rigvid.skills.scene_folder import SceneFolder, SceneTruth, read_scene_folder, read_truth
from rigvid.skills.task import GraspHint


class SceneError(RigvidError):
    """The scene cannot give what a stage asks for (not yet rendered, not in the folder, ...)."""


class SceneSource(Protocol):
    """The scene of a run (see the module docstring); ``spec`` is what task.json records."""

    spec: str
    simulated: bool

    def image(self) -> np.ndarray:
        """Frame-0 RGB, uint8 (H, W, 3)."""

    def intrinsics(self) -> np.ndarray:
        """K (3, 3) of the scene's camera, pixels."""

    def frame0(self) -> RgbdFrame:
        """Frame-0 RGB, real depth (m), mask (or None) and K."""

    def mesh(self):
        """The object's mesh (Open3D mesh or (vertices, triangles), metres), or None."""

    def mesh_file(self, run_dir: Path) -> Path | None:
        """The mesh as a file (for adapters that load files), or None."""

    def calibration(self):
        """The camera's CalibrationFile (T_base_cam), or None."""

    def robot(self):
        """The scene's robot description, or None (the user chooses)."""

    def truth(self, with_depth: bool = False) -> SceneTruth | None:
        """Known poses (and with_depth: depth and masks) of the video's frames, or None."""

    def grasp_hint(self) -> GraspHint | None:
        """Task knowledge for the grasp, or None."""


class SimTaskScene:
    """A simulated task's scene (one seed, one robot); frame-0 data from the run folder's ground_truth.npz."""

    simulated = True

    def __init__(self, task, run_dir: Path):
        self.task = task
        self.spec = task.name
        self._gt_path = Path(run_dir) / "ground_truth.npz"
        self._frames_path = Path(run_dir) / "frames.npz"
        self._cache: dict[tuple[str, str, int], np.ndarray] = {}

    def _load(self, path: Path, *keys: str) -> list[np.ndarray]:
        """Arrays of a run-folder npz, read once per version of the file (the depth stage asks three times)."""
        if not path.is_file():
            raise SceneError(f"{path}: missing; run the video stage first (the simulated scene is rendered there)")
        version = path.stat().st_mtime_ns
        missing = [k for k in keys if (str(path), k, version) not in self._cache]
        if missing:
            self._cache = {key: a for key, a in self._cache.items() if key[2] == version or key[0] != str(path)}
            with np.load(path) as f:
                for k in missing:
                    self._cache[(str(path), k, version)] = f[k]
        return [self._cache[(str(path), k, version)] for k in keys]

    def image(self) -> np.ndarray:
        return self._load(self._frames_path, "rgb")[0][0]

    def intrinsics(self) -> np.ndarray:
        return self._load(self._gt_path, "K")[0]

    def frame0(self) -> RgbdFrame:
        depth, masks, K = self._load(self._gt_path, "depth_m", "masks", "K")
        return RgbdFrame(rgb=self.image(), depth_m=depth[0].astype(float), mask=masks[0], K=K)

    def mesh(self):
        from rigvid.skills.objects import part_mesh

        return part_mesh(self.task.active_model)

    def mesh_file(self, run_dir: Path) -> Path:
        from rigvid.skills.o3d import open3d

        path = Path(run_dir) / "object_mesh.ply"
        open3d().io.write_triangle_mesh(str(path), self.mesh())
        return path

    def calibration(self):
        from rigvid.calibration.calib_file import EYE_TO_HAND, CalibrationFile
        from rigvid.calibration.camera_file import Camera
        from rigvid.drivers.frames import invert

        scene = self.task.scene()
        cam = next(c for c in scene.cameras if c.name == self.task.camera)
        intr = cam.intrinsics
        return CalibrationFile(
            mode=EYE_TO_HAND, T=invert(self._placement().T_world_base) @ cam.T_world_cam,
            camera=Camera(K=intr.K, dist=np.zeros(5), width=intr.width, height=intr.height),
            metadata={"source": f"simulator ground truth ({self.task.name} scene, {self.task.camera} camera)"})

    def robot(self):
        return self._placement().description

    def _placement(self):
        """The scene's arm that performs the task: ``task.arm`` (one arm of a bimanual pair), else the first."""
        arms = self.task.scene().arms
        key = getattr(self.task, "arm", None)
        return next(a for a in arms if a.key == key) if key else arms[0]

    def truth(self, with_depth: bool = False) -> SceneTruth:
        if not with_depth:
            return SceneTruth(self._load(self._gt_path, "T_cam_obj")[0])
        T, depth, masks = self._load(self._gt_path, "T_cam_obj", "depth_m", "masks")
        return SceneTruth(T, depth.astype(float), masks)

    def grasp_hint(self) -> GraspHint | None:
        return self.task.grasp_hint()


class FolderScene:
    """A scene folder the user recorded (see ``rigvid.skills.scene_folder``)."""

    simulated = False

    def __init__(self, folder: SceneFolder):
        self.folder = folder
        self.spec = str(folder.path)

    def image(self) -> np.ndarray:
        return self.folder.frame.rgb

    def intrinsics(self) -> np.ndarray:
        return self.folder.frame.K

    def frame0(self) -> RgbdFrame:
        return self.folder.frame

    def mesh(self):
        return load_mesh(self.folder.mesh_file) if self.folder.mesh_file else None

    def mesh_file(self, run_dir: Path) -> Path | None:
        return self.folder.mesh_file

    def calibration(self):
        from rigvid.calibration.calib_file import read_calibration

        return read_calibration(self.folder.calib_file) if self.folder.calib_file else None

    def robot(self):
        return None

    def truth(self, with_depth: bool = False) -> SceneTruth | None:
        return read_truth(self.folder.truth_file) if self.folder.truth_file else None

    def grasp_hint(self) -> None:
        return None


def load_mesh(path: Path, scale_to_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(vertices in metres, triangles) of a mesh file; ValidationError naming the file."""
    from rigvid.skills.foundationpose import load_mesh_arrays_m

    path = Path(path)
    if not path.is_file():
        raise ValidationError(f"mesh file {path}: not found")
    return load_mesh_arrays_m(path, scale_to_m)


def open_scene(spec: str, run_dir: Path, seed: int = 0, robot: str | None = None) -> SceneSource:
    """The scene named by ``spec``: a simulated task ("pour", ...; on ``robot``) or the path of a scene folder."""
    from rigvid.skills.tasks import TASKS, make_task

    if spec in TASKS:
        return SimTaskScene(make_task(spec, seed, robot), run_dir)
    name, _, arm = spec.partition(":")
    if arm and name in TASKS and TASKS[name].bimanual:  # one arm's part of a bimanual task, e.g. "shoes:left"
        return SimTaskScene(make_task(name, seed, robot).arm_view(arm), run_dir)
    path = Path(spec)
    if not path.is_dir():
        raise ValidationError(
            f"scene {spec!r}: neither a simulated task ({', '.join(TASKS)}) nor a scene folder "
            "(start_img.png, depth.raw, cam_K.txt; docs/formats.md)")
    return FolderScene(read_scene_folder(path))
