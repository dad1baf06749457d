"""``rigvid plan | run | plot``: from a pose rollout to a validated plan, its execution, and a picture of it."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from rigvid.drivers.errors import RigvidError
from rigvid.runtime.commands.robot_args import add_robot_arguments, robot_options
from rigvid.skills.tasks import TASKS


def register(sub) -> None:
    p = sub.add_parser(
        "plan",
        help="turn a pose rollout into a validated plan",
        description="Smooth a 6D pose rollout, retarget it to the tool through the calibration and the grasp, time it within "
        "the robot's limits, dry-run it on the robot model and write PLAN. On any problem: a one-line error, a non-zero "
        "exit, and no PLAN file.",
    )
    p.add_argument("rollout", type=Path, metavar="ROLLOUT", help="rollout file (rigvid.pose_rollout) or a FoundationPose ob_in_cam/ directory")
    p.add_argument("--calib", type=Path, required=True, help="calibration file with T_base_cam (YAML or JSON)")
    p.add_argument("--grasp", type=Path, required=True, help="grasp file with T_obj_ee (JSON)")
    p.add_argument("--robot", default="xarm7", help="robot model: xarm7, aloha-vx300s, or a registered robot name (default: xarm7)")
    p.add_argument("--out", type=Path, required=True, help="plan file to write")
    p.add_argument("--fps", type=float, help="frame rate of a FoundationPose directory (required for one)")
    p.add_argument("--speed-factor", type=float, default=1.0, help="fraction (0, 1] of the fastest allowed timing (default 1)")
    p.add_argument("--window", type=int, default=5, help="smoothing window in frames, odd (default 5)")
    p.add_argument("--lift", type=float, default=0.02, help="post-grasp lift in metres (default 0.02; 0 to follow from the grasp)")
    p.add_argument("--release", action="store_true", help="open the gripper and retreat at the end")
    p.add_argument("--safety", type=Path, help="safety configuration (default: the robot's shipped one)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=plan_command)

    r = sub.add_parser("run", help="execute a plan on a robot", description="Re-validate PLAN for the robot, then execute it through the executive: open loop, "
                       "or with --track CAMERA closed loop (live object tracking, deviation detection, recovery).")
    r.add_argument("plan", type=Path, metavar="PLAN")
    add_robot_arguments(r)
    r.add_argument("--speed", type=float, default=1.0, help="speed override in (0, 1] (default 1)")
    r.add_argument("--safety", type=Path, help="safety configuration (default: the robot's shipped one)")
    r.add_argument("--lockstep", action="store_true", help="sim only: run as fast as possible instead of in real time")
    r.add_argument(
        "--inject",
        metavar="KIND@SECONDS",
        help="sim only: inject a fault SECONDS after the plan starts; KIND: estop, protective-stop, disconnect, "
        "stale-state, nan-reference, overrun",
    )
    r.add_argument("--log", type=Path, help="execution log (MCAP) to write (default: rigvid-logs/run-<UTC time>.mcap)")
    r.add_argument("--miss-limit", type=int, help="consecutive deadline misses before a protective stop (default: the "
                   "executive's 5; raise it only for simulated arms on loaded machines)")
    r.add_argument("--track", metavar="CAMERA", help="closed loop: track the object live in this camera's frames, detect "
                   "deviations from the plan and recover (backtrack / re-align); needs --mesh or --scene")
    r.add_argument("--mesh", type=Path, help="the tracked object's mesh (.ply, .obj, .stl; metres, the rollout's object frame)")
    r.add_argument("--scene", choices=tuple(TASKS), help="sim only: run in a task's scene instead of the robot's bare "
                   "one (rigvid tasks; with --track, the task's active object is tracked)")
    r.add_argument("--seed", type=int, default=0, help="seed of the --scene (default 0; use the plan's)")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=run_command)

    q = sub.add_parser("plot", help="draw a plan", description="The 3D tool path with orientation triads, the object path, and speed over time.")
    q.add_argument("plan", type=Path, metavar="PLAN")
    q.add_argument("--out", type=Path, required=True, help="image file (.png)")
    q.set_defaults(func=plot_command)


def description_for(name: str):
    """A robot model by description name (xarm7) or by registered robot name with one arm (sim-xarm7)."""
    from rigvid.drivers import registry

    known = {}
    for e in registry.entries():
        for d in e.load_descriptions().values():
            known.setdefault(d.name, d)
    if name in known:
        return known[name]
    descs = registry.entry(name).load_descriptions()
    if len(descs) != 1:
        raise RigvidError(f"{name} has several arms; name the model instead ({', '.join(sorted(known))})")
    return next(iter(descs.values()))


def plan_command(args) -> int:
    try:
        result = _plan(args)
    except RigvidError as exc:
        if args.out.exists():  # a stale plan at this path must not be run by mistake
            args.out.unlink()
            raise RigvidError(f"{exc} (removed the old {args.out})") from None
        raise
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{args.out}: {result['steps']} steps, {result['duration_s']:.2f} s, time scale {result['time_scale']} ({result['limited_by']})")
        print(f"jitter before/after smoothing: {result['jitter_before']} -> {result['jitter_after']}")
        print(f"dry run: worst tool error {result['dry_run_max_pos_err_mm']} mm / {result['dry_run_max_rot_err_deg']} deg")
        for w in result["warnings"]:
            print(f"warning: {w}")
    return 0


def _plan(args) -> dict:
    from rigvid.calibration.calib_file import read_calibration
    from rigvid.runtime.planner import PlanOptions, build_plan
    from rigvid.runtime.safety_config import load_safety_config
    from rigvid.runtime.trajectory.grasp import read_grasp
    from rigvid.runtime.trajectory.plan import write_plan
    from rigvid.runtime.trajectory.rollout import load_rollout

    description = description_for(args.robot)
    rollout = load_rollout(args.rollout, fps=args.fps)
    calib = read_calibration(args.calib)
    if calib.T_base_cam is None:
        raise RigvidError(f"{args.calib}: an eye-in-hand calibration (T_ee_cam) cannot place a rollout in the base frame; use an eye-to-hand one")
    grasp = read_grasp(args.grasp)
    safety = load_safety_config(description, args.safety)
    options = PlanOptions(smoothing_window=args.window, speed_factor=args.speed_factor, lift_m=args.lift, release=args.release)
    provenance = {"rollout_file": str(args.rollout), "calibration_file": str(args.calib), "grasp_file": str(args.grasp)}
    plan, report = build_plan(rollout, calib.T_base_cam, grasp, description, safety, options, provenance)
    write_plan(plan, args.out)
    return {
        "plan": str(args.out),
        "steps": len(plan.steps),
        "duration_s": round(plan.duration, 3),
        "time_scale": round(report.time_scale, 3),
        "limited_by": report.limited_by,
        "jitter_before": report.jitter_before,
        "jitter_after": report.jitter_after,
        "dry_run_max_pos_err_mm": report.dry_run_max_pos_err_mm,
        "dry_run_max_rot_err_deg": report.dry_run_max_rot_err_deg,
        "warnings": report.warnings,
    }


def run_command(args) -> int:
    from rigvid.drivers import registry
    from rigvid.runtime.executive import ExecutiveConfig
    from rigvid.runtime.fault_injection import FaultInjector, parse_injection
    from rigvid.runtime.plan_runner import hold_for, run_plan
    from rigvid.runtime.planner import check_plan
    from rigvid.runtime.safety_config import load_safety_config
    from rigvid.runtime.session import executive_session
    from rigvid.runtime.trajectory.plan import read_plan

    if not 0.0 < args.speed <= 1.0:
        raise RigvidError(f"--speed {args.speed} must be in (0, 1]")
    injection = parse_injection(args.inject) if args.inject else None
    if injection is not None and registry.entry(args.robot).kind != "sim":
        raise RigvidError(f"--inject is for simulated robots only; {args.robot} is real hardware")
    plan = read_plan(args.plan)
    realtime = not args.lockstep
    injector = None
    log_path = args.log or Path("rigvid-logs") / f"run-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}.mcap"
    metadata = {"plan": str(args.plan), "command_line": " ".join(sys.argv), "inject": args.inject or ""}
    descriptions = registry.entry(args.robot).load_descriptions()
    key = args.arm or (next(iter(descriptions)) if len(descriptions) == 1 else None)
    if key not in descriptions:
        raise RigvidError(f"{args.robot} has arms {', '.join(descriptions)}; choose one with --arm")
    # Validate before the control loop starts: heavy work beside a running loop would compete with it for the GIL.
    check_plan(plan, descriptions[key], load_safety_config(descriptions[key], args.safety))
    options = robot_options(args)
    task, mesh = _scene_and_mesh(args)
    if args.track:
        _import_closed_loop()
    if task is not None:
        options["scene"] = task.scene()
    config = ExecutiveConfig()
    if args.miss_limit is not None:
        if args.miss_limit < 1:
            raise RigvidError(f"--miss-limit {args.miss_limit} must be at least 1")
        config = ExecutiveConfig(max_consecutive_misses=args.miss_limit)
    with executive_session(args.robot, realtime=realtime, arm=key, config=config, log_path=log_path, log_metadata=metadata,
                           **options) as (robot, ex):

        def start_injection(executive):
            nonlocal injector
            if injection is not None:
                injector = FaultInjector(injection, robot.arms[key], robot.backend, executive.clock.now())
                executive._tick_hook = injector

        if args.track:
            report = _run_closed_loop(plan, robot, ex, key, args.track, mesh, realtime, args.speed, start_injection)
        else:
            report = run_plan(plan, ex, robot.grippers.get(key), realtime, args.speed, on_start=start_injection)
        if injector is not None:
            hold_for(ex, realtime, 1.5)  # let the stop complete and watch the arm stay at rest
            report["injection"] = injector.report(ex)
            report.update({k: report["injection"][k] for k in ("stop_reason", "stop_time_s", "max_joint_speed_after_stop", "commands_after_fault")})
    report["log"] = str(log_path)
    if args.json:
        print(json.dumps(report))
    else:
        tr = report["tracking"]
        print(f"{report['state']}: {report['message']}")
        print(f"duration {report['duration_s']} s; tool tracking RMS {tr['rms_pos_err_mm']} mm / {tr['rms_rot_err_deg']} deg, "
              f"max {tr['max_pos_err_mm']} mm / {tr['max_rot_err_deg']} deg")
        if "injection" in report:
            print(f"injection: {report['injection']}")
    if not report["ok"] and not args.json:
        raise RigvidError(f"the run ended {report['state']}: {report['message']}")
    return 0 if report["ok"] else 1


def _scene_and_mesh(args):
    """(the --scene task or None, the tracked object's mesh or None), checked before anything opens."""
    from rigvid.drivers import registry

    task = mesh = None
    if args.scene is not None:
        if registry.entry(args.robot).kind != "sim":
            raise RigvidError(f"--scene is for simulated robots only; {args.robot} is real hardware")
        from rigvid.skills.tasks import make_task

        task = make_task(args.scene, args.seed, args.robot)
    if args.mesh is not None:
        from rigvid.skills.scene import load_mesh

        mesh = load_mesh(args.mesh)
    elif task is not None:
        from rigvid.skills.objects import part_mesh

        mesh = part_mesh(task.active_model)
    if args.track and mesh is None:
        raise RigvidError("--track needs the object's mesh: --mesh FILE (or --scene for a simulated task)")
    if not args.track and args.mesh is not None:
        raise RigvidError("--mesh is only used with --track CAMERA")
    return task, mesh


def _import_closed_loop() -> None:
    """Import the closed loop before the control loop starts: an import holds the interpreter lock
    throughout (about 1 s for these, which stalled a SCHED_FIFO thread by up to 126 ms here)."""
    import importlib

    for module in ("rigvid.runtime.closed_loop", "rigvid.runtime.live_tracking", "rigvid.skills.tracker"):
        importlib.import_module(module)


def _run_closed_loop(plan, robot, ex, key, camera_name, mesh, realtime, speed, on_start) -> dict:
    """Closed loop: in real time the tracker runs in a child process (see runtime/live_tracking.py)."""
    from rigvid.drivers.realtime import process_on_control_cpu
    from rigvid.runtime.closed_loop import ClosedLoopRunner
    from rigvid.runtime.live_tracking import LockstepFrames, TrackerProcess, TrackerSpec
    from rigvid.skills.tracker import mesh_arrays

    if camera_name not in robot.cameras:
        raise RigvidError(f"--track {camera_name}: the robot's cameras are {', '.join(robot.cameras) or '(none)'}")
    camera = robot.cameras[camera_name]
    V, F = mesh_arrays(mesh)
    spec = TrackerSpec(V, F, camera.intrinsics.K, plan.T_base_cam, ex.description)
    first = [True]

    def on_step(name, executive):
        if first[0]:
            first[0] = False
            on_start(executive)

    def run(frames) -> dict:
        return ClosedLoopRunner(plan, ex, robot.grippers.get(key), frames, ex.supervisor.safety, realtime, on_step=on_step).run(speed)

    if not realtime:
        with LockstepFrames(ex, camera, spec.build()) as frames:
            return run(frames)
    # The tracker and a sim camera's renderer are processes off the control CPU; this one keeps to it.
    with process_on_control_cpu(), TrackerProcess(ex, camera, spec) as frames:
        return run(frames)


def plot_command(args) -> int:
    from rigvid.runtime.plan_plot import plot_plan
    from rigvid.runtime.trajectory.plan import read_plan

    if args.out.suffix.lower() != ".png":
        raise RigvidError(f"--out {args.out}: use a .png file name")
    if not args.out.parent.exists():
        raise RigvidError(f"cannot write {args.out}: folder {args.out.parent} does not exist")
    plot_plan(read_plan(args.plan), args.out)
    print(f"{args.out}: plan picture")
    return 0
