"""From a 6D pose rollout to a validated plan: smooth, retarget, add approach/lift/retreat, time, dry-run.

The walk (DESIGN.md): rollout T_cam_obj(t) -> smoothed (centred moving average) ->
T_base_obj(t) = T_base_cam T_cam_obj(t) -> T_base_ee(t) = T_base_obj(t) T_obj_ee ->
steps: approach (from T_pre = T_grasp · translate(0, 0, -approach) down the tool axis),
close the gripper, lift straight up by ``lift_m`` and join the rollout at the first
frame that has risen as much, follow the rollout, optionally release and retreat.

Timing. The rollout is followed at one uniform time scale k >= 1 (never faster than the
video): the smallest k that keeps TCP linear and angular speed (1/k) and acceleration
(1/k^2) within the safety configuration's limits for automatic runs, divided by the
speed factor (<= 1 slows further). An IK dry run on the robot model then follows every
step within the configured joint limits; where joints saturate their velocity limit, k
grows and the dry run repeats. It starts from the IK solution of the pre-grasp pose nearest
the home configuration; when that cannot follow the steps, an arm with more than 6 joints
tries the same tool pose with its elbow swivelled (``SWIVELS_RAD``).

Validation. Anything malformed, unsafe or out of range raises ValidationError naming
the step, the frame or sample, the value and the limit; nothing is written then.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from rigvid.drivers.description import RobotDescription
from rigvid.drivers.errors import ValidationError
from rigvid.drivers.frames import check_rigid, make_T
from rigvid.runtime.ik import IKConfig, dry_run, solve_pose
from rigvid.runtime.safety_config import SafetyConfig
from rigvid.runtime.trajectory.grasp import Grasp, retarget
from rigvid.runtime.trajectory.path import CartesianLimits, PosePath, linear_path, spline_path
from rigvid.runtime.trajectory.plan import GripperStep, PathStep, Plan
from rigvid.runtime.trajectory.rollout import PoseRollout
from rigvid.runtime.trajectory.smoothing import smooth_rollout
from rigvid.runtime.trajectory.validate import RolloutLimits, validate_rollout


@dataclass(frozen=True)
class PlanOptions:
    smoothing_window: int = 5
    speed_factor: float = 1.0  # <= 1: fraction of the fastest allowed timing
    lift_m: float = 0.02
    release: bool = False
    retreat_m: float = 0.10
    grasp_dwell_s: float = 0.6
    #: Sampling of the approach, lift, join and retreat steps in the plan file (Hz).
    sample_rate_hz: float = 50.0
    max_time_scale: float = 20.0
    duration_bounds_s: tuple[float, float] = (0.5, 600.0)
    #: The dry run must follow every step this closely (m, rad).
    reach_tolerance: tuple[float, float] = (0.003, np.radians(2.0))
    #: Joint speed above this fraction of its limit in the dry run means "too fast": slow down.
    joint_speed_margin: float = 0.95
    rollout_limits: RolloutLimits = field(default_factory=RolloutLimits)


@dataclass
class PlanReport:
    warnings: list[str]
    jitter_before: dict
    jitter_after: dict
    time_scale: float
    limited_by: str
    dry_run_max_pos_err_mm: float
    dry_run_max_rot_err_deg: float
    peak_joint_speed_ratio: float


def build_plan(
    rollout: PoseRollout,
    T_base_cam: np.ndarray,
    grasp: Grasp,
    description: RobotDescription,
    safety: SafetyConfig,
    options: PlanOptions = PlanOptions(),
    provenance: dict | None = None,
) -> tuple[Plan, PlanReport]:
    T_base_cam = check_rigid(T_base_cam, name="calibration T_base_cam")
    if not 0.0 < options.speed_factor <= 1.0:
        raise ValidationError(f"speed factor {options.speed_factor} must be in (0, 1]")
    warnings = list(validate_rollout(rollout, "rollout", options.rollout_limits))
    smoothed, smoothing = smooth_rollout(rollout, window=options.smoothing_window)
    warnings += [w for w in validate_rollout(rollout, "rollout", options.rollout_limits, smoothed=smoothed) if w not in warnings]
    T_base_obj, T_base_ee = retarget(T_base_cam, smoothed.T_cam_obj, grasp.T_obj_ee)
    _check_workspace(T_base_ee, safety, "rollout frame")

    limits = safety.joint_limits(description.limits)
    dt = 1.0 / description.control_rate_hz
    cart = CartesianLimits(v=safety.auto_speed, a=safety.auto_acceleration, w=safety.auto_angular_speed, alpha=safety.auto_angular_acceleration)
    sample_dt = 1.0 / options.sample_rate_hz

    T_grasp = T_base_ee[0]
    approach = np.asarray(description.gripper.approach_axis if description.gripper else (0.0, 0.0, 1.0), float)
    T_pre = T_grasp @ make_T(t=-grasp.approach_m * approach)
    _check_workspace(T_pre[None], safety, "pre-grasp pose")
    model = description.pinocchio_model
    ik_cfg = IKConfig()
    q_first, dpos, drot = solve_pose(model, description.tcp_frame, limits, T_pre, description.home_q, ik_cfg, dt)
    if dpos > options.reach_tolerance[0] or drot > options.reach_tolerance[1]:
        raise ValidationError(
            f"pre-grasp pose {np.round(T_pre[:3, 3], 3).tolist()} m is not reachable within the joint limits "
            f"(closest {dpos * 1e3:.1f} mm / {np.degrees(drot):.1f} deg away)"
        )

    join = _join_frame(T_base_obj, options.lift_m)
    fps = smoothed.fps
    gripper = description.gripper
    steps: list = [
        _sampled("approach", linear_path(T_pre, T_grasp, sample_dt, cart)),
        GripperStep("grasp", "close", grasp.close_width_m, grasp.force_n, options.grasp_dwell_s),
    ]
    if join > 0:
        T_lift = make_T(t=(0.0, 0.0, options.lift_m)) @ T_grasp
        steps.append(_sampled("lift", linear_path(T_grasp, T_lift, sample_dt, cart)))
        steps.append(_sampled("join", linear_path(T_lift, T_base_ee[join], sample_dt, cart)))
    elif options.lift_m > 0:
        warnings.append(f"the object never rises {options.lift_m * 1e3:.0f} mm in the rollout: no separate lift step")
    follow_T, follow_obj = T_base_ee[join:], T_base_obj[join:]
    if len(follow_T) < 2:
        raise ValidationError(f"rollout: only {len(follow_T)} frame(s) left to follow after the lift")
    k, limited_by = _time_scale(follow_T, fps, dt, cart, options, ease_in=join > 0)
    tail: list = []
    if options.release:
        open_width = grasp.open_width_m if grasp.open_width_m is not None else (gripper.width_max if gripper else 0.0)
        tail.append(GripperStep("release", "open", open_width, None, options.grasp_dwell_s))
        if options.retreat_m > 0:
            T_end = follow_T[-1]
            tail.append(_sampled("retreat", linear_path(T_end, T_end @ make_T(t=-options.retreat_m * approach), sample_dt, cart)))

    errors = []
    for label, q_start in _start_configurations(description, limits, T_pre, q_first, ik_cfg, dt, options.reach_tolerance):
        try:
            k, all_steps, result, limited_by, timing_warnings = _fit_timing(
                steps, follow_T, follow_obj, tail, fps, k, limited_by, join > 0, description, limits, q_start, ik_cfg, dt,
                safety, options)
            break
        except ValidationError as exc:
            errors.append(f"{label}: {exc}" if errors else str(exc))
    else:
        raise ValidationError("; ".join(errors))
    warnings += timing_warnings
    if errors:
        warnings.append(f"planned from {label}; from the first: {errors[0]}")

    plan = Plan(
        robot=description.name,
        tcp_frame=description.tcp_frame,
        q_start=q_start,
        steps=tuple(all_steps),
        T_obj_ee=grasp.T_obj_ee,
        T_base_cam=T_base_cam,
        timing={"video_fps": fps, "time_scale": round(k, 4), "speed_factor": options.speed_factor, "limited_by": limited_by},
        limits={"safety": safety.as_dict(), "joints": {"q_min": limits.q_min.tolist(), "q_max": limits.q_max.tolist(), "v_max": limits.v_max.tolist()}},
        validation={
            "dry_run_max_pos_err_mm": round(result["max_pos_err"] * 1e3, 3),
            "dry_run_max_rot_err_deg": round(float(np.degrees(result["max_rot_err"])), 3),
            "peak_joint_speed_ratio": round(result["speed_ratio"], 3),
            "warnings": warnings,
        },
        provenance={**(provenance or {}), "rollout": dict(rollout.provenance), "smoothing_window": options.smoothing_window},
    )
    lo, hi = options.duration_bounds_s
    if not lo <= plan.duration <= hi:
        raise ValidationError(f"plan duration {plan.duration:.2f} s is outside [{lo}, {hi}] s")
    report = PlanReport(
        warnings=warnings,
        jitter_before=_jitter(smoothing.jitter_before),
        jitter_after=_jitter(smoothing.jitter_after),
        time_scale=k,
        limited_by=limited_by,
        dry_run_max_pos_err_mm=plan.validation["dry_run_max_pos_err_mm"],
        dry_run_max_rot_err_deg=plan.validation["dry_run_max_rot_err_deg"],
        peak_joint_speed_ratio=result["speed_ratio"],
    )
    return plan, report


#: Ramp time (s, video time) over which a follow step that starts or ends mid-motion gets up to speed.
EASE_S = 0.5
#: Below this TCP speed (m/s) at an end of the rollout, the end counts as at rest (no ramp).
REST_SPEED = 0.01


def eased_times(T: np.ndarray, fps: float, k: float, ease_in: bool) -> np.ndarray:
    """Robot times of the rollout samples: video time x k, with ramps where the motion does not start or end at rest.

    The robot is at rest before and after the follow step. Where the rollout is still moving
    (a follow step that joins after the lift, a video cut mid-motion), time is warped so the
    speed ramps linearly from zero over EASE_S: tau(t) = t^2 / (2 EASE_S) for t < EASE_S.
    """
    tau = np.arange(len(T)) / fps
    t = tau.copy()
    if ease_in:
        t = np.where(tau < EASE_S / 2, np.sqrt(2.0 * EASE_S * tau), tau + EASE_S / 2)
    end_speed = np.linalg.norm(T[-1, :3, 3] - T[-2, :3, 3]) * fps
    if end_speed > REST_SPEED:
        tail = t[-1] - t
        warped = np.where(tail < EASE_S / 2, np.sqrt(2.0 * EASE_S * tail), tail + EASE_S / 2)
        t = warped[0] - warped
    return t * k


def _jitter(j) -> dict:
    return {"translation_rms_m": round(j.translation_rms_m, 6), "rotation_rms_deg": round(j.rotation_rms_deg, 4)}


def _sampled(name: str, path: PosePath) -> PathStep:
    T = np.tile(np.eye(4), (path.n, 1, 1))
    T[:, :3, :3], T[:, :3, 3] = path.R, path.p
    if path.n < 2:  # a zero-length move: keep two identical samples so the step is well formed
        T = np.concatenate([T, T])
    return PathStep(name, np.arange(len(T)) * path.dt, T)


def _check_workspace(T: np.ndarray, safety: SafetyConfig, what: str) -> None:
    for i, Ti in enumerate(T):
        why = safety.tcp_violation(Ti[:3, 3])
        if why:
            where = f"{what} {i}" if len(T) > 1 else what
            raise ValidationError(f"{where}: TCP {why} (safety config {safety.source})")


def _join_frame(T_base_obj: np.ndarray, lift_m: float) -> int:
    """First frame whose object has risen ``lift_m`` above its start (0: no separate lift)."""
    if lift_m <= 0:
        return 0
    rise = T_base_obj[:, 2, 3] - T_base_obj[0, 2, 3]
    above = np.nonzero(rise >= lift_m)[0]
    return int(above[0]) if above.size else 0


def _time_scale(T: np.ndarray, fps: float, dt: float, cart: CartesianLimits, options: PlanOptions, ease_in: bool) -> tuple[float, str]:
    """The uniform slow-down k >= 1 that keeps TCP speed and acceleration within limits."""
    path = spline_path(eased_times(T, fps, 1.0, ease_in), T, dt)
    v, w = path.speeds()
    a, alpha = path.accelerations()
    needs = {
        "video timing": 1.0,
        "TCP speed": float(v.max(initial=0.0)) / cart.v,
        "TCP angular speed": float(w.max(initial=0.0)) / cart.w,
        "TCP acceleration": float(np.sqrt(a.max(initial=0.0) / cart.a)),
        "TCP angular acceleration": float(np.sqrt(alpha.max(initial=0.0) / cart.alpha)),
    }
    limited_by = max(needs, key=needs.get)
    k = needs[limited_by] / options.speed_factor
    if k > options.max_time_scale:
        raise ValidationError(f"the rollout would have to run {k:.1f}x slower than the video ({limited_by}); the limit is {options.max_time_scale:g}x")
    if options.speed_factor < 1.0 and limited_by == "video timing":
        limited_by = "speed factor"
    return k, limited_by


def _fit_timing(steps, follow_T, follow_obj, tail, fps, k, limited_by, ease_in, description, limits, q_start, ik_cfg, dt,
                safety, options):
    """Dry-run the steps from q_start; slow the follow step down while joints saturate, as long as slowing down helps.

    Returns (time scale, steps, dry-run result, what limits the timing, warnings); ValidationError when, from
    q_start, the steps cannot be followed within the joint limits or a link would reach the table or a keep-out box.
    """
    warnings = []
    previous = None
    while True:
        follow = PathStep("follow", eased_times(follow_T, fps, k, ease_in=ease_in), follow_T, follow_obj)
        all_steps = steps + [follow] + tail
        result = _dry_run_steps(all_steps, description, limits, q_start, ik_cfg, dt, safety)
        ratio = result["follow_speed_ratio"]
        if ratio <= options.joint_speed_margin or k >= options.max_time_scale:
            break
        if previous is not None and ratio > 0.98 * previous[2]["follow_speed_ratio"]:
            # Slower does not help: a joint saturates near a singularity whatever the timing.
            k, all_steps, result, limited_by = previous
            warnings.append(
                f"step 'follow': a joint reaches its velocity limit near a singular configuration "
                f"(dry run still within {result['max_pos_err'] * 1e3:.2f} mm); consider another grasp"
            )
            break
        previous = (k, all_steps, result, limited_by)
        k = min(options.max_time_scale, k * ratio / (0.9 * options.joint_speed_margin))
        limited_by = "joint velocity (IK dry run)"
    if result["max_pos_err"] > options.reach_tolerance[0] or result["max_rot_err"] > options.reach_tolerance[1]:
        raise ValidationError(
            f"step {result['worst_step']!r} sample {result['worst_sample']} cannot be followed {_why(result, ik_cfg)}: "
            f"the tool would be {result['max_pos_err'] * 1e3:.1f} mm / {np.degrees(result['max_rot_err']):.1f} deg off "
            f"(limits {options.reach_tolerance[0] * 1e3:.0f} mm / {np.degrees(options.reach_tolerance[1]):.0f} deg)"
        )
    if result["follow_speed_ratio"] > 1.0 + 1e-6:
        raise ValidationError(f"the rollout needs joints faster than their limits even {options.max_time_scale:g}x slower than the video")
    return k, all_steps, result, limited_by, warnings


#: A redundant arm's other start configurations, tried in turn when the plan cannot be followed from the
#: first: its joints moved this far (rad) along the tool Jacobian's null space (an elbow swivel), then
#: brought back onto the pre-grasp pose. The swivel decides which joint limits and obstacles the links run into.
SWIVELS_RAD = (0.6, -0.6)


def _start_configurations(description, limits, T_pre, q_first, ik_cfg, dt, tolerance):
    """(label, q_start): the first IK solution, then, for an arm with more joints than 6, swivelled ones."""
    yield "the first start configuration", q_first
    model = description.pinocchio_model
    if model.nv <= 6:
        return
    data = model.createData()
    J = pin.computeFrameJacobian(model, data, q_first, model.getFrameId(description.tcp_frame), pin.LOCAL)
    null = np.linalg.svd(J)[2][-1]  # the direction that moves no part of the tool pose
    for s in SWIVELS_RAD:
        seed = np.clip(q_first + s * null, limits.q_min, limits.q_max)
        q, dpos, drot = solve_pose(model, description.tcp_frame, limits, T_pre, seed, ik_cfg, dt)
        if dpos <= tolerance[0] and drot <= tolerance[1]:
            yield f"the start configuration swivelled {s:+g} rad", q


def _dry_run_steps(steps, description, limits, q0, ik_cfg, dt, safety) -> dict:
    """Follow every path step from q0 on the model; errors, joint speed ratios and monitored-link checks."""
    paths = [(step.name, spline_path(step.t, step.T, dt), step) for step in steps if isinstance(step, PathStep)]
    return _dry_run_paths(paths, description, limits, q0, ik_cfg, dt, safety)


def _dry_run_paths(paths, description, limits, q0, ik_cfg, dt, safety) -> dict:
    """Follow (name, PosePath, PathStep or None) in turn from q0; samples are reported in the step's own samples."""
    model = description.pinocchio_model
    data = model.createData()
    link_ids = [model.getFrameId(name) for name in safety.monitored_links]
    q = np.array(q0, dtype=float)
    out = {"max_pos_err": 0.0, "max_rot_err": 0.0, "worst_step": None, "worst_sample": 0, "worst_condition": 1.0,
           "speed_ratio": 0.0, "follow_speed_ratio": 0.0}
    for name, path, step in paths:
        r = dry_run(model, description.tcp_frame, limits, path, q, ik_cfg)
        if r.max_pos_err > out["max_pos_err"]:
            if step is not None:
                sample = int(round(r.worst_index * dt / max(step.duration, 1e-9) * (len(step.t) - 1)))
                sample = min(sample, len(step.t) - 1)
            else:
                sample = int(r.worst_index)
            out.update(max_pos_err=r.max_pos_err, worst_step=name, worst_sample=sample, worst_condition=r.worst_condition)
        out["max_rot_err"] = max(out["max_rot_err"], r.max_rot_err)
        speeds = np.abs(np.diff(np.vstack([q, r.q]), axis=0)) / dt
        ratio = float(np.max(speeds / limits.v_max)) if len(speeds) else 0.0
        out["speed_ratio"] = max(out["speed_ratio"], ratio)
        if name == "follow":
            out["follow_speed_ratio"] = ratio
        for k in range(0, len(r.q), 5):
            pin.framesForwardKinematics(model, data, r.q[k])
            for fid, link in zip(link_ids, safety.monitored_links):
                p = data.oMf[fid].translation
                if p[2] < safety.table_z + safety.table_clearance or any(b.contains(p) for b in safety.keep_out):
                    raise ValidationError(
                        f"step {name!r}: link {link} would reach {np.round(p, 3).tolist()} m (below the table plane "
                        f"+ clearance or inside a keep-out box) at t = {k * dt:.2f} s"
                    )
        q = r.q_final
    return out


def _why(result: dict, ik_cfg: IKConfig) -> str:
    """Why the dry run fell behind at its worst sample: a singular configuration there, else the joint limits."""
    c = result["worst_condition"]
    if c > ik_cfg.singular_start:
        return (f"near a singular configuration (the Jacobian's condition number is {c:.0f} there; the servo slows "
                f"down from {ik_cfg.singular_start:g} and holds from {ik_cfg.singular_stop:g})")
    return "within the joint limits"


def check_paths(paths: list[tuple[str, PosePath]], description: RobotDescription, safety: SafetyConfig, q0: np.ndarray,
                options: PlanOptions = PlanOptions()) -> dict:
    """Validate tool paths to be run in turn from q0 (a re-planned remainder): workspace, reach, joint speed, links."""
    limits = safety.joint_limits(description.limits)
    for name, path in paths:
        poses = np.tile(np.eye(4), (path.n, 1, 1))
        poses[:, :3, :3], poses[:, :3, 3] = path.R, path.p
        _check_workspace(poses, safety, f"step {name!r} sample")
    dt = 1.0 / description.control_rate_hz
    result = _dry_run_paths([(n, p, None) for n, p in paths], description, limits, q0, IKConfig(), dt, safety)
    if result["max_pos_err"] > options.reach_tolerance[0] or result["max_rot_err"] > options.reach_tolerance[1]:
        raise ValidationError(
            f"step {result['worst_step']!r} sample {result['worst_sample']} cannot be followed {_why(result, IKConfig())} "
            f"({result['max_pos_err'] * 1e3:.1f} mm / {np.degrees(result['max_rot_err']):.1f} deg off)"
        )
    if result["speed_ratio"] > 1.0 + 1e-6:
        raise ValidationError(f"the paths need joints {result['speed_ratio']:.2f}x faster than their limits")
    return result


def check_plan(plan: Plan, description: RobotDescription, safety: SafetyConfig, options: PlanOptions = PlanOptions()) -> dict:
    """Re-validate a plan read from a file against this robot and safety configuration, before it runs."""
    if plan.robot != description.name:
        raise ValidationError(f"plan is for robot {plan.robot!r}, this is {description.name!r}")
    if plan.tcp_frame != description.tcp_frame:
        raise ValidationError(f"plan tool frame {plan.tcp_frame!r} differs from {description.name}'s {description.tcp_frame!r}")
    limits = safety.joint_limits(description.limits)
    if plan.q_start.shape != (limits.dof,):
        raise ValidationError(f"plan q_start has {plan.q_start.size} joints, {description.name} has {limits.dof}")
    bad = np.nonzero((plan.q_start < limits.q_min) | (plan.q_start > limits.q_max))[0]
    if bad.size:
        i = int(bad[0])
        raise ValidationError(f"plan q_start: joint {limits.names[i]} = {plan.q_start[i]:.4f} rad outside [{limits.q_min[i]:.4f}, {limits.q_max[i]:.4f}]")
    for step in plan.path_steps():
        _check_workspace(step.T, safety, f"step {step.name!r} sample")
    lo, hi = options.duration_bounds_s
    if not lo <= plan.duration <= hi:
        raise ValidationError(f"plan duration {plan.duration:.2f} s is outside [{lo}, {hi}] s")
    dt = 1.0 / description.control_rate_hz
    result = _dry_run_steps(list(plan.steps), description, limits, plan.q_start, IKConfig(), dt, safety)
    if result["max_pos_err"] > options.reach_tolerance[0] or result["max_rot_err"] > options.reach_tolerance[1]:
        raise ValidationError(
            f"plan step {result['worst_step']!r} sample {result['worst_sample']} cannot be followed {_why(result, IKConfig())} "
            f"({result['max_pos_err'] * 1e3:.1f} mm / {np.degrees(result['max_rot_err']):.1f} deg off)"
        )
    first = plan.path_steps()[0].T[0] if plan.path_steps() else None
    if first is not None:
        model = description.pinocchio_model
        data = model.createData()
        pin.framesForwardKinematics(model, data, plan.q_start)
        T = data.oMf[model.getFrameId(description.tcp_frame)]
        gap = float(np.linalg.norm(T.translation - first[:3, 3]))
        if gap > options.reach_tolerance[0]:
            raise ValidationError(f"plan q_start puts the tool {gap * 1e3:.1f} mm from the first pose of the plan")
    return result
