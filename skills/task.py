"""What a simulated task is: data (command, scene, active object, demonstration) plus a success check.

A task module (``skills/pour.py``, ``skills/lift_lid.py``, ...) defines one class that
satisfies :class:`SimTask` and a factory ``(seed, robot) -> task``; the registry
(``skills/tasks.py``) names it. The runtime never imports a task module: the pipeline, the
demo execution and ``rigvid eval`` only use this interface, so adding a task touches
``skills/`` alone.

Conventions (world frame: z up, table top at z = 0):

* :meth:`SimTask.scene` is the MuJoCo scene in which the robot performs the task; with
  ``parked=True`` the arm is turned out of the camera's view, for filming the demonstration.
* :meth:`SimTask.demonstration` is a plausible human demonstration: T_world_obj per video
  frame for every object that moves in it (the active object among them), rendered
  kinematically (no hand) into the task's video.
* A bimanual task (its registry entry says so) is one scene with an object per arm; its
  ``arm_view(key)`` is the single-arm ``SimTask`` of one arm (its object, and ``arm = key``:
  the scene's arm that performs it; single-arm tasks need no ``arm``), which the front end
  runs once per arm (skills/bimanual_demo.py).
* :meth:`SimTask.check` reads the simulated world after execution (and
  ``SETTLE_S`` of the arm holding still, so a released object has landed) and says whether
  the task succeeded, with the measurements that decided it (:class:`TaskCheck`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from rigvid.skills.grasp_sampler import GraspConfig

#: Simulated seconds between the end of the plan and the success check.
SETTLE_S = 0.5
#: Sampler settings for a round handle about 2.4 cm across, ~170 pixels in view (the can's bail, the spatula's
#: and the brush's handles): normals over 6 mm (the default 12 mm blends a bar's sides into its top) on a
#: 1.5 mm voxel grid, and two supporting points between the fingers suffice.
HANDLE_GRASP_CONFIG = GraspConfig(normal_radius_m=0.006, voxel_m=0.0015, min_support=2)


@dataclass(frozen=True)
class GraspHint:
    """Task knowledge for the grasp: keep grasps whose centre lies in a box of the object frame."""

    name: str
    region_obj: tuple[np.ndarray, np.ndarray]  # (lo, hi) corners, metres, object frame
    T_obj_nominal: np.ndarray  # the fallback grasp: TCP in the object frame, tool axes z approach, y closing
    config: GraspConfig


class TaskCheck(Protocol):
    """A success check's verdict with its measurements (SI units)."""

    success: bool

    def to_dict(self) -> dict:
        """{"success": ..., measurement: value, ...} for JSON."""

    def summary(self) -> str:
        """One line for people, e.g. "spout 4 mm from the plant's axis, 52 mm above the foliage"."""


class SimTask(Protocol):
    """One seeded instance of a simulated task (see the module docstring)."""

    name: str  # the registry's name, e.g. "pour"
    seed: int
    robot: str  # the simulated robot it runs on, e.g. "sim-xarm7"
    release: bool  # the plan opens the gripper and retreats at the end (placing tasks); else it holds
    # optional ``retreat_m``: how far a releasing plan backs off along the approach (default the planner's 0.10 m)

    @property
    def command(self) -> str:
        """The task command given to the video model, e.g. "pour water on the plant"."""

    @property
    def active(self) -> str:
        """The scene's name of the manipulated object."""

    @property
    def active_model(self):
        """The active object's PartModel (its geoms in the sim, its mesh for the tracker)."""

    @property
    def camera(self) -> str:
        """The scene camera that films the demonstration and tracks during execution."""

    @property
    def fps(self) -> float:
        """Frame rate of the demonstration video."""

    def scene(self, parked: bool = False):
        """The SceneSpec (robot, objects, camera); parked: the arm out of the camera's view."""

    def demonstration(self) -> dict[str, np.ndarray]:
        """{object name: T_world_obj (N, 4, 4)} for every object that moves in the demonstration."""

    def grasp_hint(self) -> GraspHint | None:
        """Where on the active object to grasp (task knowledge), or None for the sampler's best."""

    def check(self, world) -> TaskCheck:
        """The success check on a simulated world (``SimWorld``) as it is now."""


def task_scene(base, camera, q_init=None):
    """``base`` (a SceneSpec) with ``camera`` as its only camera and, given ``q_init``, every arm starting there."""
    import dataclasses

    arms = base.arms if q_init is None else [dataclasses.replace(a, q_init=np.array(q_init, float)) for a in base.arms]
    return dataclasses.replace(base, cameras=[camera], arms=arms)
