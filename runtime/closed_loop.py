"""Closed-loop plan execution: live tracking, deviation detection, backtracking and grasp re-alignment.

The executive follows each path of the plan; meanwhile every camera frame is tracked
(runtime/live_tracking.py) and the object's filtered pose is compared with where the
path puts it, T_base_tool(tau) T_tool_obj, at the plan time of the frame
(runtime/deviation.py). A detected deviation starts a recovery:

1. *Hold* the path and wait until the arm is at rest on its command (a push has let
   go) and the tracked object is steady.
2. *Classify*: the object in the tool, T_obj_ee = T_base_obj^-1 T_base_tool, against
   the grasp in use. Unchanged: the tool was pushed off its path and the object with it
   -> **backtrack**: retrace the path (ruckig on the path parameter) to the last plan
   time where the object matched, and resume from there. Changed (a slip, a twist in the
   grasp): -> **re-align**: the new T_obj_ee is the observed one; every remaining path
   that carries the object becomes T_base_obj_plan(t) T_obj_ee_new; a linear move
   brings the object back onto its planned pose; the remainder is validated (reach,
   joint speeds, workspace, links) before it runs. When that is out of reach (the tool
   would have to turn through a singularity, say), the remainder is tried slower, then with
   part of the object's offset kept (``REALIGN_ATTEMPTS``); the report says which.
3. *Resume* and keep monitoring.

Tracker loss: invalid frames make the filter coast; after a few the tracker
re-registers around the filter's prediction; the executive's own stale-tracker watchdog
holds the path meanwhile; after ``loss_timeout_s`` without a valid frame the run aborts.
At most ``max_recoveries`` recoveries per run. Every detection, recovery and resume is an
event in the report (and in the MCAP log when the executive records one).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from rigvid.drivers.errors import ValidationError
from rigvid.drivers.frames import invert, make_T, pose_error
from rigvid.runtime.deviation import DeviationMonitor, DeviationThresholds
from rigvid.runtime.executive import Executive, State
from rigvid.runtime.live_tracking import Observation
from rigvid.runtime.plan_runner import hold_for
from rigvid.runtime.planner import check_paths
from rigvid.runtime.safety_config import SafetyConfig
from rigvid.runtime.session import wait_done
from rigvid.runtime.trajectory.path import CartesianLimits, PosePath, linear_path, resume_path, retrace_path, slowed_path, spline_path
from rigvid.runtime.trajectory.plan import GripperStep, PathStep, Plan

_STOPS = (State.PROTECTIVE_STOP, State.FAULT, State.ESTOP)
#: Re-alignment attempts, in turn until the remainder validates: (fraction of the object's offset from
#: its plan to keep, slow-down of the remainder). Back on the plan first, slower if need be (near a
#: singularity the servo scales its steps down and falls behind a fast path); part of the offset kept
#: only when the full correction is out of reach.
REALIGN_ATTEMPTS = ((0.0, 1.0), (0.0, 2.0), (0.25, 2.0), (0.5, 2.0))


@dataclass(frozen=True)
class ClosedLoopConfig:
    thresholds: DeviationThresholds = field(default_factory=DeviationThresholds)
    fps: float = 30.0  # tracker frame rate (the camera's)
    max_recoveries: int = 4
    #: Before deciding how to recover: this many consecutive frames with the arm at rest within
    #: ``on_command_m`` of its command and the object slower than ``steady_speed`` (m/s, rad/s).
    settle_frames: int = 5
    settle_timeout_s: float = 6.0
    on_command_m: float = 0.004
    steady_speed: tuple[float, float] = (0.02, np.radians(10.0))
    #: The object moved in the grasp by more than this (m, rad): re-align instead of backtracking.
    grasp_change: tuple[float, float] = (0.01, np.radians(6.0))
    reacquire_after_frames: int = 3
    loss_timeout_s: float = 3.0

    def __post_init__(self):
        if self.max_recoveries < 0:
            raise ValidationError(f"closed loop: max_recoveries = {self.max_recoveries} must be >= 0")
        if not self.fps > 0:
            raise ValidationError(f"closed loop: fps = {self.fps} must be positive")


class Aborted(Exception):
    """The run cannot continue safely; the message says why in plain words."""


@dataclass
class _Segment:
    name: str
    path: PosePath
    carries_object: bool
    backtrack: bool = False


@dataclass
class _Gripper:
    step: GripperStep


def right_multiply(path: PosePath, T: np.ndarray) -> PosePath:
    """Every pose of the path times T on the right (a change of the tool's grip on the object)."""
    return PosePath(path.p + path.R @ T[:3, 3], path.R @ T[:3, :3], path.dt)


def reestimate_grasp(T_base_obj: np.ndarray, T_base_tool: np.ndarray) -> np.ndarray:
    """T_obj_ee from a tracked object pose and the tool pose at the same instant."""
    return invert(T_base_obj) @ T_base_tool


class ClosedLoopRunner:
    """Runs one plan with live tracking; :meth:`run` returns the report (never raises for a failed run)."""

    def __init__(self, plan: Plan, ex: Executive, gripper, frames, safety: SafetyConfig, realtime: bool,
                 config: ClosedLoopConfig = ClosedLoopConfig(), truth=None, on_step=None):
        """``frames``: a LockstepFrames (simulation time) or a TrackerProcess (real time), owned by the caller."""
        self.plan, self.ex, self.gripper, self.frames = plan, ex, gripper, frames
        self.safety, self.realtime, self.config = safety, realtime, config
        self.truth = truth  # optional () -> true T_base_obj (simulation): detection latency in the report
        self.on_step = on_step  # optional (name, executive) at the start of each step
        self.T_obj_ee = np.array(plan.T_obj_ee, dtype=float)
        self.monitor = DeviationMonitor(config.thresholds, frames.centre_obj)
        self.events: list[dict] = []
        self.recoveries: list[dict] = []
        self._last_valid_t: float | None = None
        self._invalid_run = 0
        self._true_over_frame: int | None = None
        self._frame_index = 0
        self._tracker_s: list[float] = []
        self.cart = CartesianLimits(v=safety.auto_speed, a=safety.auto_acceleration, w=safety.auto_angular_speed,
                                    alpha=safety.auto_angular_acceleration)

    # ------------------------------------------------------------------ the run
    def run(self, speed: float = 1.0) -> dict:
        ex = self.ex
        t0 = ex.clock.now()
        try:
            ex.set_speed(speed)
            ex.move_joints(self.plan.q_start)
            if not wait_done(ex, self.realtime, timeout_s=120.0) or ex.status.state != State.IDLE:
                raise Aborted(f"the move to the plan's start did not finish: {ex.status.message}")
            hold_for(ex, self.realtime, 0.2)
            self._register()
            work = self._work_items()
            while work:
                item = work.pop(0)
                if self.on_step is not None:
                    self.on_step(item.step.name if isinstance(item, _Gripper) else item.name, ex)
                if isinstance(item, _Gripper):
                    self._gripper(item.step)
                    self.frames.set_held(item.step.action == "close")
                else:
                    work = self._follow(item, work)
            return self._report(True, "plan done", ex.clock.now() - t0)
        except Aborted as exc:
            self._event("abort", str(exc))
            if ex.status.state not in _STOPS:
                ex.abort()
                self._wait_idle(5.0)
            return self._report(False, str(exc), ex.clock.now() - t0)

    def _work_items(self) -> list:
        items, holding = [], False
        for step in self.plan.steps:
            if isinstance(step, GripperStep):
                items.append(_Gripper(step))
                holding = step.action == "close"
            elif isinstance(step, PathStep):
                items.append(_Segment(step.name, spline_path(step.t, step.T, self.ex.period), holding))
        return items

    def _register(self) -> None:
        """Find the object where the plan expects it before the grasp (the tool's grasp pose times T_ee_obj)."""
        grasp_pose = None
        for step in self.plan.steps:
            if isinstance(step, GripperStep) and step.action == "close":
                break
            if isinstance(step, PathStep):
                grasp_pose = step.T[-1]
        if grasp_pose is None:
            raise Aborted("the plan has no path before its grasp: nothing tells where the object starts")
        expected = grasp_pose @ invert(self.T_obj_ee)
        obs = self.frames.register(expected)
        if not obs.valid:
            raise Aborted(f"the tracker did not find the object at its planned start pose ({obs.reason})")
        dpos, drot = pose_error(expected, obs.T_base_obj)
        th = self.config.thresholds
        if dpos > th.trigger_m or drot > th.trigger_rad:
            raise Aborted(f"the object is {dpos * 1e3:.0f} mm / {np.degrees(drot):.0f} deg from where the plan grasps it")
        self._last_valid_t = obs.t
        self._event("registered", f"object found {dpos * 1e3:.1f} mm / {np.degrees(drot):.1f} deg from the planned pose "
                                  f"(confidence {obs.confidence:.2f})")

    # ------------------------------------------------------------------ steps
    def _gripper(self, step: GripperStep) -> None:
        if self.gripper is None:
            raise Aborted(f"step {step.name!r} needs a gripper")
        self.gripper.command_width(step.width_m, step.force_n)
        t_end = self.ex.clock.now() + step.dwell_s
        while self.ex.clock.now() < t_end:
            self._next()
            if self.ex.status.state != State.IDLE:
                raise Aborted(f"step {step.name!r}: {self.ex.status.message}")

    def _follow(self, seg: _Segment, work: list) -> list:
        """Run one path; on a deviation recover, returning the updated work list."""
        ex = self.ex
        ex.execute(seg.path, require_tracker=True, backtrack=seg.backtrack)
        self.monitor.restart(0.0)
        self._true_over_frame = None
        t_issue = ex.clock.now()
        while True:
            obs = self._next()
            st = ex.status
            if st.state in _STOPS:
                raise Aborted(f"path {seg.name!r}: {st.message}")
            if st.activity is None and (obs is None or obs.t > t_issue + 1.0 / self.config.fps):
                if st.state != State.IDLE:
                    raise Aborted(f"path {seg.name!r} ended {st.state.value}: {st.message}")
                return work
            if obs is None or not obs.valid or not seg.carries_object or st.state not in (State.EXECUTING, State.BACKTRACKING):
                continue
            if obs.t <= t_issue + 1.0 / self.config.fps:
                continue  # captured before this path began
            expected = seg.path.at(obs.plan_time).homogeneous @ invert(self.T_obj_ee)
            self._watch_truth(expected)
            if self.monitor.update(obs.t, obs.plan_time, obs.T_base_obj, expected):
                d = self.monitor.last
                latency = None if self._true_over_frame is None else self._frame_index - self._true_over_frame
                self._event("deviation", f"path {seg.name!r} at plan time {d.plan_time:.2f} s: object "
                                         f"{d.position_m * 1e3:.0f} mm / {np.degrees(d.rotation_rad):.0f} deg off the plan")
                return self._recover(seg, work, latency)

    # ------------------------------------------------------------------ recovery
    def _recover(self, seg: _Segment, work: list, latency_frames: int | None) -> list:
        ex, cfg = self.ex, self.config
        d = self.monitor.last
        record = {"detected_t": round(d.t, 3), "plan_time": round(d.plan_time, 3), "path": seg.name,
                  "position_mm": round(d.position_m * 1e3, 1), "rotation_deg": round(float(np.degrees(d.rotation_rad)), 1),
                  "latency_frames": latency_frames}
        self.recoveries.append(record)
        if len(self.recoveries) > cfg.max_recoveries:
            raise Aborted(f"the object deviated again after {cfg.max_recoveries} recoveries: giving up")
        ex.hold()
        steady = self._settle()
        tau_stop = ex.status.plan_time
        T_obj_ee_obs = reestimate_grasp(steady.T_base_obj, ex.tool_pose())
        slip_pos, slip_rot = pose_error(self.T_obj_ee, T_obj_ee_obs)
        ex.abort()
        self._wait_idle(5.0)
        record.update(slip_mm=round(slip_pos * 1e3, 1), slip_deg=round(float(np.degrees(slip_rot)), 1))
        n = len(self.recoveries)
        if slip_pos > cfg.grasp_change[0] or slip_rot > cfg.grasp_change[1]:
            record["action"] = "realign"
            new = self._realign(seg, work, tau_stop, T_obj_ee_obs, n, record)
            partial = "" if record["restored_fraction"] == 1.0 else (
                f"; {record['restored_fraction']:.0%} of the offset taken back (all of it is out of reach)")
            if record["slowed"] > 1.0:
                partial += f"; the remainder {record['slowed']:g}x slower"
            self._event("realign", f"the object moved {slip_pos * 1e3:.0f} mm / {np.degrees(slip_rot):.0f} deg in the grasp: "
                                   f"grasp re-estimated, remainder re-planned and validated{partial}")
        else:
            record["action"] = "backtrack"
            tau_good = self.monitor.last_matched_plan_time or 0.0
            record["backtrack_to"] = round(tau_good, 3)
            back = retrace_path(seg.path, tau_stop, tau_good, ex.period)
            resume = _Segment(seg.name, resume_path(seg.path, tau_good, ex.period), seg.carries_object)
            new = [_Segment(f"backtrack {n}", back, True, backtrack=True), resume] + work
            self._event("backtrack", f"back along the path from {tau_stop:.2f} s to {tau_good:.2f} s (the last matching point)")
        self._event("resume", f"resuming {seg.name!r}")
        return new

    def _settle(self) -> Observation:
        """Wait (observing) until the arm rests on its command and the object is steady."""
        ex, cfg = self.ex, self.config
        t_end = ex.clock.now() + cfg.settle_timeout_s
        run = 0
        while run < cfg.settle_frames:
            if ex.clock.now() > t_end:
                raise Aborted(f"the arm or the object did not come to rest within {cfg.settle_timeout_s:.0f} s of the deviation")
            obs = self._next()
            st = ex.status
            if st.state in _STOPS:
                raise Aborted(f"stopped while recovering: {st.message}")
            off = np.linalg.norm(ex.tool_pose(st.q)[:3, 3] - ex.tool_pose(st.q_cmd)[:3, 3])
            steady = (obs is not None and obs.valid and np.linalg.norm(obs.velocity[0]) < cfg.steady_speed[0]
                      and np.linalg.norm(obs.velocity[1]) < cfg.steady_speed[1])
            run = run + 1 if (st.state == State.HOLDING and st.at_rest and off < cfg.on_command_m and steady) else 0
        return obs

    def _realign(self, seg: _Segment, work: list, tau_stop: float, T_obj_ee_new: np.ndarray, n: int, record: dict) -> list:
        """Carry the object on its planned poses with the new grasp; if that is out of reach, keep part of its offset."""
        errors = []
        for keep, slower in REALIGN_ATTEMPTS:
            try:
                new = self._realigned(seg, work, tau_stop, T_obj_ee_new, keep, slower, n)
            except ValidationError as exc:
                errors.append(f"{1 - keep:.0%} back, {slower:g}x slower: {exc}")
                continue
            record["restored_fraction"], record["slowed"] = round(1.0 - keep, 2), slower
            self.T_obj_ee = T_obj_ee_new
            return new
        raise Aborted("re-alignment rejected, nothing moved: " + "; ".join(errors))

    def _realigned(self, seg: _Segment, work: list, tau_stop: float, T_obj_ee_new: np.ndarray, keep: float,
                   slower: float, n: int) -> list:
        """Validated segments holding the object at its planned poses times exp(keep * log(offset)), ``slower`` x slower."""
        ex = self.ex
        offset = self.T_obj_ee @ invert(T_obj_ee_new)  # the object's pose in its planned pose (object frame)
        D = pin.exp6(keep * pin.log6(pin.SE3(offset[:3, :3], offset[:3, 3]))).homogeneous
        C = invert(self.T_obj_ee) @ D @ T_obj_ee_new  # tool path correction: T_base_tool' = T_base_tool C
        rest = slowed_path(right_multiply(resume_path(seg.path, tau_stop, ex.period), C), slower)
        connect = slowed_path(linear_path(ex.tool_pose(ex.status.q_cmd), rest.pose(0), ex.period, self.cart), slower)
        corrected, carrying = [], True
        for item in work:
            if isinstance(item, _Gripper):
                carrying = carrying and item.step.action != "open"
                corrected.append(item)
            elif carrying and item.carries_object:
                corrected.append(_Segment(item.name, slowed_path(right_multiply(item.path, C), slower), True))
            else:
                corrected.append(item)
        paths = [(f"realign {n}", connect), (seg.name, rest)] + [(i.name, i.path) for i in corrected if isinstance(i, _Segment)]
        check_paths(paths, ex.description, self.safety, ex.status.q_cmd)
        return [_Segment(f"realign {n}", connect, True), _Segment(seg.name, rest, True)] + corrected

    # ------------------------------------------------------------------ observations
    def _next(self) -> Observation | None:
        obs = self.frames.next(timeout_s=0.5)
        if getattr(self.frames, "error", None):
            raise Aborted(f"the tracker stopped: {self.frames.error}")
        if obs is None:
            self._check_loss(self.ex.clock.now(), "no frames from the tracker")
            return None
        self._frame_index += 1
        self._tracker_s.append(obs.tracker_s)
        q = pin.Quaternion(obs.T_base_obj[:3, :3]).coeffs()
        self.ex.object_observed(obs.t, [*obs.T_base_obj[:3, 3], *q], obs.confidence, obs.valid)
        if obs.valid:
            self._last_valid_t, self._invalid_run = obs.t, 0
        else:
            self._invalid_run += 1
            if self._invalid_run % self.config.reacquire_after_frames == 0:
                self.frames.request_reacquire()
                if self._invalid_run == self.config.reacquire_after_frames:
                    self._event("tracker_lost", f"{self._invalid_run} frames without a valid pose ({obs.reason}); re-acquiring")
            self._check_loss(obs.t, obs.reason)
        return obs

    def _check_loss(self, now: float, reason: str) -> None:
        if self._last_valid_t is not None and now - self._last_valid_t > self.config.loss_timeout_s:
            raise Aborted(f"the tracker lost the object for {now - self._last_valid_t:.1f} s ({reason})")

    def _watch_truth(self, expected: np.ndarray) -> None:
        """Simulation only: the frame at which the true object first exceeds a trigger threshold."""
        if self.truth is None or self._true_over_frame is not None:
            return
        th = self.config.thresholds
        ref = make_T(t=self.frames.centre_obj)
        dpos, drot = pose_error(expected @ ref, self.truth() @ ref)
        if dpos > th.trigger_m or drot > th.trigger_rad:
            self._true_over_frame = self._frame_index

    def _wait_idle(self, timeout_s: float) -> None:
        t_end = self.ex.clock.now() + timeout_s
        while self.ex.status.activity is not None and self.ex.clock.now() < t_end:
            if self.realtime:
                time.sleep(0.01)
            else:
                self.ex.run(lambda: False, timeout_s=self.ex.period)

    def _event(self, kind: str, message: str) -> None:
        t = self.ex.clock.now()
        self.events.append({"t": round(t, 3), "kind": kind, "message": message})
        if self.ex.log is not None:
            self.ex.log.record_event(t, f"closed_loop.{kind}", message)

    def _report(self, ok: bool, message: str, duration: float) -> dict:
        st = self.ex.status
        kinds = [e["kind"] for e in self.events]
        latencies = [r["latency_frames"] for r in self.recoveries if r.get("latency_frames") is not None]
        return {
            "ok": bool(ok and st.state == State.IDLE),
            "state": st.state.value,
            "message": message,
            "duration_s": round(float(duration), 3),
            "deviations_detected": kinds.count("deviation"),
            "backtracks": kinds.count("backtrack"),
            "realignments": kinds.count("realign"),
            "recoveries": self.recoveries,
            "detection_latency_frames_max": max(latencies) if latencies else None,
            "tracker": {**self.frames.stats(),
                        "mean_ms": round(float(np.mean(self._tracker_s)) * 1e3, 2) if self._tracker_s else None},
            "T_obj_ee": np.round(self.T_obj_ee, 6).tolist(),
            "events": self.events,
            "loop": self.ex.stats.summary(),
        }
