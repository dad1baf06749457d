"""The task library: every simulated task by name, the robots it runs on and its success target.

``rigvid tasks`` lists this table, ``rigvid demo --task NAME --robot ROBOT`` and ``rigvid eval``
build tasks from it. A task is added here with the dotted path of its factory
``(seed, robot) -> SimTask`` (skills/task.py); nothing else in the runtime changes.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass

from rigvid.drivers.errors import ValidationError


@dataclass(frozen=True)
class TaskEntry:
    """One task: what it is, its factory, and per robot the success target over 10 seeds."""

    name: str
    summary: str
    factory: str  # "module:function", called as function(seed=..., robot=...)
    targets: dict[str, int]  # robot -> successes required out of 10 (the first robot is the default)
    paper: dict[str, str]  # robot -> the paper's result on real hardware (filtered Kling v1.6 videos)
    bimanual: bool = False

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(self.targets)

    @property
    def default_robot(self) -> str:
        return self.robots[0]

    def robot_or_default(self, robot: str | None) -> str:
        """``robot`` (or the default one) if the task runs on it; ValidationError naming the choices otherwise."""
        robot = robot or self.default_robot
        if robot not in self.targets:
            raise ValidationError(f"task {self.name!r} runs on {', '.join(self.robots)}, not on {robot!r}")
        return robot


TASKS: dict[str, TaskEntry] = {e.name: e for e in (
    TaskEntry("pour", "pour water on the plant: the can's spout above the plant at the end",
              "rigvid.skills.pour:pour_task", {"sim-xarm7": 9, "sim-aloha": 8},
              {"sim-xarm7": "10/10", "sim-aloha": "8/10"}),
    TaskEntry("lift_lid", "lift lid: the lid no longer touching the pot, its lowest point above the rim",
              "rigvid.skills.lift_lid:lift_lid_task", {"sim-xarm7": 8}, {"sim-xarm7": "8/10"}),
    TaskEntry("place_spatula", "place spatula: the spatula head in the pan (thin, partly occluded) at the end",
              "rigvid.skills.place_spatula:place_spatula_task", {"sim-xarm7": 9}, {"sim-xarm7": "9/10"}),
    TaskEntry("sweep_trash", "sweep trash: the trash touching the dustpan base at the end (precise brush alignment)",
              "rigvid.skills.sweep_trash:sweep_trash_task", {"sim-xarm7": 7}, {"sim-xarm7": "7/10"}),
    TaskEntry("shoes", "put the shoes into the box: both arms, one shoe each, both shoes inside the box at the end",
              "rigvid.skills.shoes:shoes_task", {"sim-aloha-bimanual": 7},
              {"sim-aloha-bimanual": "shown (no success rate given)"}, bimanual=True),
)}


def task_entry(name: str) -> TaskEntry:
    if name not in TASKS:
        raise ValidationError(f"unknown task {name!r}; tasks: {', '.join(TASKS)} (rigvid tasks)")
    return TASKS[name]


def make_task(name: str, seed: int = 0, robot: str | None = None):
    """The task ``name`` for ``seed`` on ``robot`` (default: the task's first robot)."""
    entry = task_entry(name)
    robot = entry.robot_or_default(robot)
    module, function = entry.factory.split(":")
    return getattr(importlib.import_module(module), function)(seed=seed, robot=robot)
