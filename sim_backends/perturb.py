"""Perturbations of a running simulation, for testing closed-loop recovery.

Each perturbation is armed with a start time and then updated every control tick with
the simulation time (the executive's tick hook); it acts on the world under its lock.

* :class:`Push`: an external force on an arm link (MuJoCo ``xfrc_applied``), as a hand
  shoving the arm: it ramps up until the tool has been displaced ``displacement_m`` from
  its command (or ``max_duration_s`` passes), then lets go. A stiff position servo barely
  yields until its joint torques saturate, so the force is shaped by the displacement it
  causes rather than fixed.
* :class:`Twist`: the held object turned in the grasp about the line through its contacts
  with the two finger pads (where a real object pivots when it slips), by ``angle_deg``
  over ``duration_s``, moved kinematically (a torque large enough to break the grip's
  static friction flings a light object out of it instead).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from rigvid.drivers.frames import make_T
from rigvid.runtime.trajectory.path import quintic



@dataclass
class Push:
    world: object
    body: str  # MuJoCo body name, e.g. "arm/link7"
    direction: np.ndarray  # world frame, normalised on arming
    displacement: Callable[[], float]  # how far the tool is off its command now (m)
    displacement_m: float = 0.06
    ramp_n_per_s: float = 600.0
    max_force_n: float = 250.0
    max_duration_s: float = 1.5
    start_t: float | None = None
    log: list = field(default_factory=list)
    _released: bool = False
    _peak: float = 0.0

    def arm(self, t: float) -> None:
        self.start_t = float(t)
        self.direction = np.asarray(self.direction, float) / np.linalg.norm(self.direction)

    def update(self, t: float) -> None:
        if self.start_t is None or self._released or t < self.start_t:
            return
        bid = self.world.model.body(self.body).id
        off = self.displacement()
        self._peak = max(self._peak, off)
        if off >= self.displacement_m or t - self.start_t >= self.max_duration_s:
            with self.world.lock:
                self.world.data.xfrc_applied[bid, :] = 0.0
            self._released = True
            self.log.append({"kind": "push", "start_t": round(self.start_t, 3), "release_t": round(t, 3),
                             "peak_displacement_mm": round(self._peak * 1e3, 1), "body": self.body,
                             "direction": np.round(self.direction, 3).tolist()})
            return
        force = min(self.max_force_n, self.ramp_n_per_s * (t - self.start_t))
        with self.world.lock:
            self.world.data.xfrc_applied[bid, :3] = force * self.direction

    @property
    def done(self) -> bool:
        return self._released


@dataclass
class Twist:
    """The held object turned about the line through its pad contacts by ``angle_deg`` over ``duration_s``."""

    world: object
    arm_key: str
    object_name: str
    angle_deg: float = 35.0
    duration_s: float = 0.3
    start_t: float | None = None
    log: list = field(default_factory=list)
    _applied: float = 0.0
    _done: bool = False

    def arm(self, t: float) -> None:
        self.start_t = float(t)

    def update(self, t: float) -> None:
        if self.start_t is None or self._done or t < self.start_t:
            return
        s = quintic((t - self.start_t) / self.duration_s)
        target = np.radians(self.angle_deg) * s
        self._rotate(target - self._applied)
        self._applied = target
        if s >= 1.0:
            self._done = True
            self.log.append({"kind": "twist", "start_t": round(self.start_t, 3), "end_t": round(t, 3),
                             "angle_deg": round(self.angle_deg, 1), "object": self.object_name})

    @property
    def done(self) -> bool:
        return self._done

    def _rotate(self, angle: float) -> None:
        """Turn the object by ``angle`` about the line through its pad contacts (the contacts stay put)."""
        w = self.world
        left, right = self._pad_contacts()
        axis = (right - left) / np.linalg.norm(right - left)
        centre = 0.5 * (left + right)
        R = Rotation.from_rotvec(angle * axis).as_matrix()
        with w.lock:
            w.set_object_pose(self.object_name, make_T(R, centre - R @ centre) @ w.object_pose(self.object_name))

    def _pad_contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """Mean contact point of the object with each pad (world); the pads' centres when a side has none."""
        w = self.world
        pads = w.index.arms[self.arm_key].pad_geoms
        body = w.index.objects[self.object_name]
        points: tuple[list, list] = ([], [])
        with w.lock:
            for c in w.data.contact[: w.data.ncon]:
                for side in (0, 1):
                    for mine, other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                        if mine in pads[side] and w.model.geom_bodyid[other] == body:
                            points[side].append(c.pos.copy())
            fallback = [w.data.geom_xpos[pads[side]].mean(axis=0) for side in (0, 1)]
        return tuple(np.mean(points[side], axis=0) if points[side] else fallback[side] for side in (0, 1))
