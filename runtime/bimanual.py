"""Two arms, one run: collision-free timing of two plans, then both executed on a shared clock.

A bimanual task gives each arm its own plan (its own rollout, grasp and base frame). Run at
the same time, two plans that each pass validation can still meet, e.g. both grippers over
one box. :func:`collision_free_timing` finds the smallest start delay of one arm that keeps
the arms apart over the whole run: each plan's joint trajectory comes from the planner's IK
dry run (the same servo the executive runs), each arm is a chain of capsules around its links
(:func:`arm_capsules`) in the world frame, and the clearance of every sample is the smallest
capsule-to-capsule surface distance. Both orders are tried (left first, right first); the
smaller delay wins. A pair that stays too close even one after the other is refused before
anything moves.

:class:`BimanualRun` then drives both executives in lockstep on the robot's one clock: both
arms move to their start configurations together, then each runs its plan's steps (paths
and gripper actions) from the common start time plus its delay, and moves back to its start
configuration (out of the other arm's way; the timing accounts for that move too). The clearance is measured
on the arms' measured joints as they move; a step that does not finish stops the other arm
too (hold), and the report says which arm and why.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from rigvid.drivers.errors import ValidationError
from rigvid.runtime.ik import IKConfig, dry_run
from rigvid.runtime.trajectory.path import spline_path
from rigvid.runtime.trajectory.plan import GripperStep, PathStep, Plan

#: Capsule radii (m) around an arm's links and around its last segment (wrist to TCP: the gripper,
#: ViperX's gripper bar is 14 cm wide).
LINK_RADIUS_M = 0.04
GRIPPER_RADIUS_M = 0.075
#: Smallest allowed surface distance between the two arms' capsules (m).
CLEARANCE_M = 0.02
#: Time grid of the timing search and of the clearance check (s).
TIMING_STEP_S = 0.05
#: The clearance must hold for every start delay within this much of the chosen one (s): the executive
#: settles at the end of each path and a real arm lags its command, so the arms never run exactly
#: on their timelines.
TIMING_TOLERANCE_S = 0.4


@dataclass(frozen=True)
class Timeline:
    """An arm's joint trajectory over plan time (t = 0 when its first step starts)."""

    t: np.ndarray  # (N,) s
    q: np.ndarray  # (N, dof) rad

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def at(self, times: np.ndarray) -> np.ndarray:
        """q at each time (held before the start and after the end), by nearest sample."""
        k = np.clip(np.searchsorted(self.t, times), 0, len(self.t) - 1)
        return self.q[k]


def plan_timeline(plan: Plan, description, safety) -> Timeline:
    """The plan's joint trajectory as the executive's servo follows it (IK dry run), gripper dwells held,
    then the jerk-limited joint move back to the plan's start (out of the other arm's way)."""
    model = description.pinocchio_model
    limits = safety.joint_limits(description.limits)
    dt = 1.0 / description.control_rate_hz
    q = np.array(plan.q_start, float)
    rows = [q[None]]
    for step in plan.steps:
        if isinstance(step, PathStep):
            r = dry_run(model, description.tcp_frame, limits, spline_path(step.t, step.T, dt), q, IKConfig(), settle_steps=0)
            rows.append(r.q)
            q = r.q_final
        elif isinstance(step, GripperStep):
            rows.append(np.repeat(q[None], max(1, int(round(step.dwell_s / dt))), axis=0))
    rows.append(_joint_move(limits, dt, q, np.asarray(plan.q_start, float)))
    qs = np.vstack(rows)
    return Timeline(np.arange(len(qs)) * dt, qs)


def _joint_move(limits, dt: float, q_from: np.ndarray, q_to: np.ndarray) -> np.ndarray:
    """Samples of the executive's joint move (ruckig, the same limits) from q_from to q_to."""
    from rigvid.runtime.motion import JointMotion, MotionResult

    motion = JointMotion(limits, dt)
    zero = np.zeros_like(q_from)
    motion.start(q_from, zero, zero, q_to)
    out = []
    while motion.update() == MotionResult.WORKING:
        out.append(motion.q.copy())
    out.append(motion.q.copy())
    return np.array(out)


class ArmCapsules:
    """An arm as capsules between successive joint origins and from the last joint to the TCP (world frame)."""

    def __init__(self, description, T_world_base: np.ndarray):
        self.model = description.pinocchio_model
        self.data = self.model.createData()
        self.tcp = self.model.getFrameId(description.tcp_frame)
        self.T_world_base = np.asarray(T_world_base, float)
        n = self.model.njoints - 1
        self.radii = np.array([LINK_RADIUS_M] * (n - 1) + [GRIPPER_RADIUS_M])

    def segments(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(starts (S, 3), ends (S, 3)) of the capsules' axes at q, world frame."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        points = [self.data.oMi[j].translation.copy() for j in range(1, self.model.njoints)]
        points.append(self.data.oMf[self.tcp].translation.copy())
        P = np.array(points) @ self.T_world_base[:3, :3].T + self.T_world_base[:3, 3]
        return P[:-1], P[1:]


def segment_distances(a0, a1, b0, b1) -> np.ndarray:
    """Distances between every segment (a0, a1) (..., A, 3) and every segment (b0, b1) (..., B, 3): (..., A, B)."""
    p, d1 = a0[..., :, None, :], (a1 - a0)[..., :, None, :]
    q, d2 = b0[..., None, :, :], (b1 - b0)[..., None, :, :]
    r = p - q
    a = np.sum(d1 * d1, axis=-1)
    e = np.sum(d2 * d2, axis=-1)
    f = np.sum(d2 * r, axis=-1)
    c = np.sum(d1 * r, axis=-1)
    b = np.sum(d1 * d2, axis=-1)
    denom = a * e - b * b
    eps = 1e-12
    s = np.where(denom > eps, np.clip((b * f - c * e) / np.maximum(denom, eps), 0.0, 1.0), 0.0)
    t = (b * s + f) / np.maximum(e, eps)
    # t outside [0, 1]: clamp it and recompute s for that end of segment b.
    t_clamped = np.clip(t, 0.0, 1.0)
    s = np.where(t != t_clamped, np.clip((b * t_clamped - c) / np.maximum(a, eps), 0.0, 1.0), s)
    return np.linalg.norm((p + d1 * s[..., None]) - (q + d2 * t_clamped[..., None]), axis=-1)


def clearance(arm_a: ArmCapsules, q_a: np.ndarray, arm_b: ArmCapsules, q_b: np.ndarray) -> float:
    """Smallest surface distance between the two arms' capsules (m; negative: they overlap)."""
    a0, a1 = arm_a.segments(q_a)
    b0, b1 = arm_b.segments(q_b)
    d = segment_distances(a0, a1, b0, b1) - arm_a.radii[:, None] - arm_b.radii[None, :]
    return float(d.min())


class TimingError(ValidationError):
    """No start delay keeps the two arms apart: the plans cannot run together."""


@dataclass(frozen=True)
class Timing:
    """When each arm starts (s after the common start) and the clearance that timing keeps."""

    delays: dict[str, float]
    min_clearance_m: float
    simultaneous_clearance_m: float  # what starting both together would have kept

    def to_dict(self) -> dict:
        return {"delays_s": {k: round(v, 3) for k, v in self.delays.items()},
                "planned_min_clearance_m": round(self.min_clearance_m, 4),
                "simultaneous_min_clearance_m": round(self.simultaneous_clearance_m, 4)}


def collision_free_timing(timelines: dict[str, Timeline], arms: dict[str, ArmCapsules],
                          clearance_m: float = CLEARANCE_M, step_s: float = TIMING_STEP_S,
                          tolerance_s: float = TIMING_TOLERANCE_S) -> Timing:
    """The smallest start delay of one arm (either) that keeps ``clearance_m`` between the arms for every
    delay within ``tolerance_s`` of it; else TimingError."""
    (ka, ta), (kb, tb) = timelines.items()
    slack = int(np.ceil(tolerance_s / step_s))
    horizon = ta.duration + tb.duration + (slack + 1) * step_s
    grid = np.arange(0.0, horizon + step_s, step_s)
    seg = {}
    for k in (ka, kb):
        pairs = [arms[k].segments(q) for q in timelines[k].at(grid)]
        seg[k] = (np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]))  # (G, S, 3) each

    def worst(first: str, second: str, shift: int) -> float:
        """Min clearance with ``second`` starting ``shift`` grid steps after ``first``."""
        j = np.clip(np.arange(len(grid)) - shift, 0, len(grid) - 1)
        d = segment_distances(seg[first][0], seg[first][1], seg[second][0][j], seg[second][1][j])
        return float((d - arms[first].radii[:, None] - arms[second].radii[None, :]).min())

    cache: dict[tuple[str, int], float] = {}

    def robust(first: str, second: str, shift: int) -> float:
        """Min clearance over every shift within the tolerance (a negative shift: ``first`` starts later)."""
        out = np.inf
        for s in range(shift - slack, shift + slack + 1):
            key = (first, s) if s >= 0 else (second, -s)
            if key not in cache:
                cache[key] = worst(first, second, s) if s >= 0 else worst(second, first, -s)
            out = min(out, cache[key])
        return out

    together = robust(ka, kb, 0)
    if together >= clearance_m:
        return Timing({ka: 0.0, kb: 0.0}, together, together)
    best = None
    for first, second in ((ka, kb), (kb, ka)):
        limit = int(np.ceil(timelines[first].duration / step_s)) + slack + 1
        for shift in range(1, limit + 1):
            c = robust(first, second, shift)
            if c >= clearance_m:
                if best is None or shift < best[2]:
                    best = (first, second, shift, c)
                break
    if best is None:
        raise TimingError(f"the {ka} and {kb} plans come within {together * 1e3:.0f} mm of each other and stay "
                              f"closer than {clearance_m * 1e3:.0f} mm even run one after the other")
    first, second, shift, c = best
    return Timing({first: 0.0, second: shift * step_s}, c, together)


@dataclass
class _ArmRun:
    """One arm's plan, its steps started one after another on its executive (a state machine polled per tick)."""

    key: str
    plan: Plan
    ex: object
    gripper: object
    start_t: float
    index: int = 0
    busy: bool = False
    dwell_until: float | None = None
    failure: str | None = None
    steps: dict = field(default_factory=dict)

    returned: bool = False  # the last step: back to q_start, out of the other arm's way

    @property
    def done(self) -> bool:
        return self.failure is None and self.returned and not self.busy

    def poll(self, now: float) -> None:
        from rigvid.runtime.executive import State

        if self.failure is not None or now < self.start_t:
            return
        if self.busy:
            if not self.ex.idle():
                return
            self.busy = False
            name = self.plan.steps[self.index - 1].name if self.index <= len(self.plan.steps) else "return"
            self.steps[name] = self.ex.tracking.summary() if name != "return" else {"q": np.round(self.ex.q, 4).tolist()}
            if self.ex.status.state != State.IDLE:
                self.failure = f"step {name!r}: {self.ex.status.state.value}: {self.ex.status.message}"
                return
        if self.dwell_until is not None:
            if now < self.dwell_until:
                return
            self.dwell_until = None
            g = self.gripper.read_state()
            self.steps[self.plan.steps[self.index - 1].name] = {"width_m": round(g.width, 4), "grasped": g.grasped}
        if self.index >= len(self.plan.steps):
            if not self.returned:
                self.returned = True
                self.index += 1
                self.ex.move_joints(self.plan.q_start)
                self.busy = True
            return
        step = self.plan.steps[self.index]
        self.index += 1
        if isinstance(step, PathStep):
            self.ex.execute(spline_path(step.t, step.T, self.ex.period))
            self.busy = True
        else:
            self.gripper.command_width(step.width_m, step.force_n)
            self.dwell_until = now + step.dwell_s


class BimanualRun:
    """Both arms' plans on one lockstep clock (see the module docstring)."""

    def __init__(self, plans: dict[str, Plan], executives: dict, grippers: dict, arms: dict[str, ArmCapsules],
                 timing: Timing, on_tick=None):
        periods = {round(ex.period, 9) for ex in executives.values()}
        if len(periods) != 1:
            raise ValidationError(f"the arms run at different rates ({sorted(periods)} s): one shared tick is needed")
        self.plans, self.executives, self.grippers, self.arms = plans, executives, grippers, arms
        self.timing, self.on_tick = timing, on_tick
        self.period = periods.pop()

    def hold(self, seconds: float) -> None:
        """Tick both arms (holding their commands) for ``seconds`` of the clock."""
        for _ in range(int(round(seconds / self.period))):
            self._tick()

    def _tick(self) -> None:
        for ex in self.executives.values():
            ex.run(lambda: False, timeout_s=self.period)
        if self.on_tick is not None:
            self.on_tick()

    def run(self, timeout_s: float = 300.0) -> dict:
        from rigvid.runtime.executive import State

        clock = next(iter(self.executives.values())).clock
        t_begin = clock.now()
        for key, ex in self.executives.items():
            ex.move_joints(self.plans[key].q_start)
        while not all(ex.idle() for ex in self.executives.values()):
            self._tick()
            if clock.now() - t_begin > timeout_s:
                return self._report({}, t_begin, f"the moves to the start configurations took over {timeout_s} s")
        bad = {k: ex.status for k, ex in self.executives.items() if ex.status.state != State.IDLE}
        if bad:
            k, st = next(iter(bad.items()))
            return self._report({}, t_begin, f"{k}: the move to the start ended {st.state.value}: {st.message}")
        t0 = clock.now() + 0.2  # the servos settle on the start configurations
        runs = {k: _ArmRun(k, self.plans[k], ex, self.grippers[k], t0 + self.timing.delays.get(k, 0.0))
                for k, ex in self.executives.items()}
        keys = list(runs)
        min_clear = np.inf
        while True:
            now = clock.now()
            for r in runs.values():
                r.poll(now)
            failed = [r for r in runs.values() if r.failure is not None]
            if failed or all(r.done for r in runs.values()):
                break
            if now - t0 > timeout_s:
                failed = [runs[keys[0]]]
                runs[keys[0]].failure = f"the run took over {timeout_s} s"
                break
            self._tick()
            a, b = keys
            min_clear = min(min_clear, clearance(self.arms[a], self.executives[a].q, self.arms[b], self.executives[b].q))
        if failed:
            for r in runs.values():
                if r.failure is None:
                    r.ex.hold()
            self.hold(0.5)
        message = "; ".join(f"{r.key}: {r.failure}" for r in failed) if failed else "both plans done"
        return self._report(runs, t0, message, ok=not failed, min_clear=min_clear)

    def _report(self, runs: dict, t0: float, message: str, ok: bool = False,
                min_clear: float = np.inf) -> dict:
        clock = next(iter(self.executives.values())).clock
        return {
            "ok": ok,
            "message": message,
            "duration_s": round(float(clock.now() - t0), 3),
            "timing": self.timing.to_dict(),
            "measured_min_clearance_m": None if not np.isfinite(min_clear) else round(float(min_clear), 4),
            "arms": {k: {"state": ex.status.state.value, "message": ex.status.message,
                         "steps": runs[k].steps if k in runs else {}, "loop": ex.stats.summary()}
                     for k, ex in self.executives.items()},
        }
