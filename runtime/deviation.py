"""The deviation monitor: is the tracked object where the plan expects it, now?

Each tracker frame gives the observed object pose and the plan's expected pose at the
plan time of that frame. The monitor raises a deviation when the difference exceeds the
trigger thresholds (3 cm or 20 deg, as in the paper) on ``min_frames`` consecutive valid
frames, so one noisy frame cannot trigger it; once deviating, it clears only after
``min_frames`` consecutive frames below the (lower) clear thresholds: hysteresis, so a
deviation hovering at the threshold does not flap. Frames within the clear thresholds are
"matched": the last matched plan time is where a backtrack returns to.

Position is compared at a reference point of the object (default: the model's centre),
not at its frame origin: where a mesh's author put the origin (a can's bottom, say) is
arbitrary, and a point far from the grasp would turn a few degrees of rotation into
centimetres. (FoundationPose reports poses of the mesh centre for the same reason.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rigvid.drivers.errors import ValidationError
from rigvid.drivers.frames import make_T, pose_error


@dataclass(frozen=True)
class DeviationThresholds:
    trigger_m: float = 0.03
    trigger_rad: float = np.radians(20.0)
    #: Below both of these a frame matches the plan (and a deviation clears).
    clear_m: float = 0.015
    clear_rad: float = np.radians(10.0)
    #: Consecutive frames over the trigger (or under the clear) thresholds before the state changes.
    min_frames: int = 2

    def __post_init__(self):
        for name in ("trigger_m", "trigger_rad", "clear_m", "clear_rad"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValidationError(f"deviation thresholds: {name} = {value} must be a positive number")
        if self.clear_m > self.trigger_m or self.clear_rad > self.trigger_rad:
            raise ValidationError(
                f"deviation thresholds: clear ({self.clear_m * 1e3:.0f} mm, {np.degrees(self.clear_rad):.0f} deg) must not "
                f"exceed trigger ({self.trigger_m * 1e3:.0f} mm, {np.degrees(self.trigger_rad):.0f} deg)")
        if self.min_frames < 1:
            raise ValidationError(f"deviation thresholds: min_frames = {self.min_frames} must be at least 1")


@dataclass(frozen=True)
class Deviation:
    """One frame's comparison."""

    t: float
    plan_time: float
    position_m: float
    rotation_rad: float
    over: bool  # beyond a trigger threshold
    matched: bool  # within both clear thresholds


class DeviationMonitor:
    def __init__(self, thresholds: DeviationThresholds = DeviationThresholds(), reference_obj=(0.0, 0.0, 0.0)):
        self.thresholds = thresholds
        self._T_obj_ref = make_T(t=np.asarray(reference_obj, dtype=float))
        self.deviating = False
        self.detections = 0
        self.last: Deviation | None = None
        self.last_matched_plan_time: float | None = None
        self._run = 0  # consecutive frames supporting a change of state

    def restart(self, plan_time: float = 0.0) -> None:
        """A new path begins at plan_time, from a matched state (where the previous path ended well)."""
        self.deviating, self._run, self.last = False, 0, None
        self.last_matched_plan_time = plan_time

    def update(self, t: float, plan_time: float, T_observed: np.ndarray, T_expected: np.ndarray) -> bool:
        """Compare one valid frame; True exactly when a deviation is detected (the rising edge)."""
        th = self.thresholds
        dpos, drot = pose_error(T_expected @ self._T_obj_ref, T_observed @ self._T_obj_ref)
        over = dpos > th.trigger_m or drot > th.trigger_rad
        matched = dpos <= th.clear_m and drot <= th.clear_rad
        self.last = Deviation(float(t), float(plan_time), float(dpos), float(drot), over, matched)
        if matched and not self.deviating:
            self.last_matched_plan_time = float(plan_time)
        if not self.deviating:
            self._run = self._run + 1 if over else 0
            if self._run >= th.min_frames:
                self.deviating, self._run = True, 0
                self.detections += 1
                return True
        else:
            self._run = self._run + 1 if matched else 0
            if self._run >= th.min_frames:
                self.deviating, self._run = False, 0
        return False
