"""One trial of a bimanual task: the front end once per arm, then both plans in one coordinated run.

Each arm's part of the task (``task.arm_view(key)``, e.g. scene "shoes:left") goes through
the same imitation stages as a single-arm task, in ``RUN_DIR/<arm>``: the video of both
hands' demonstration, that arm's object mask, depth, track, a grasp and a plan in that arm's
base frame. Then both plans run on the simulated bimanual robot in the task's scene, on the
robot's one lockstep clock, with the start delay that keeps the arms apart
(runtime/bimanual.py), and the task's success check reads the world after a settle.
Execution is open loop (live tracking runs per arm in the single-arm demo only).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from rigvid.drivers.errors import RigvidError
from rigvid.skills.task import SETTLE_S

#: Camera frames saved for the strip (one every this many simulated seconds).
STRIP_PERIOD_S = 1.0


def run_bimanual_demo(run_dir: Path, task_name: str, robot: str | None, seed: int, on_stage=None, progress=None) -> dict:
    """Front end per arm, coordinated execution, check; a summary like ``run_demo``'s (failed_stage on failure)."""
    from rigvid.runtime.bimanual import TimingError
    from rigvid.skills.demo import failure_summary, verdict
    from rigvid.skills.pipeline import new_run, run_stages
    from rigvid.skills.scene import open_scene

    stages: dict[str, dict] = {}
    task = None
    for arm in ("left", "right"):
        current = ["video"]

        def seen(name: str, event: str, arm=arm) -> None:
            current[0] = name
            if on_stage is not None:
                on_stage(f"{arm} {name}", event)

        try:
            scene = open_scene(f"{task_name}:{arm}", run_dir / arm, seed, robot)
            task = scene.task.parent
            stages[arm] = run_stages(new_run(run_dir / arm, scene.task.command, scene, seed), on_stage=seen,
                                     progress=progress)
        except RigvidError as exc:
            return failure_summary(current[0], f"{arm} arm: {exc}", robot or "")
    if on_stage is not None:
        on_stage("execute", "start")
    t_exec = time.perf_counter()
    try:
        executed = execute_bimanual(run_dir, task)
    except TimingError as exc:  # the two plans cannot run together: a planning failure
        return failure_summary("plan", str(exc), task.robot)
    except RigvidError as exc:
        return failure_summary("execute", str(exc), task.robot)
    run, check = executed["run"], executed["check"]
    return {
        **check.to_dict(),  # the check's measurements; its "success" is overridden by the verdict's
        **verdict(run, check, task.robot),
        "execution_ok": run["ok"],
        "timing": run["timing"],
        "measured_min_clearance_m": run["measured_min_clearance_m"],
        "closed_loop": False,
        "per_arm": {arm: {"tracker_hz": round(s["track"]["tracker_hz"], 1),
                          "rollout_trans_err_mm": round(s["track"]["trans_err_mm_rms"], 3),
                          "rollout_rot_err_deg": round(s["track"]["rot_err_deg_rms"], 3),
                          "grasp": s["grasp"]["source"], "plan_s": round(s["plan"]["duration_s"], 2)}
                    for arm, s in stages.items()},
        "stage_s": {**{f"{arm} {k}": v["seconds"] for arm, s in stages.items() for k, v in s.items()},
                    "execute": round(time.perf_counter() - t_exec, 3)},
        "strip": str(run_dir / "execution_strip.png"),
    }


def execute_bimanual(run_dir: Path, task) -> dict:
    """Both arms' plan.json on the simulated robot in the task's scene; writes execution.json and the strip."""
    from rigvid.drivers import registry
    from rigvid.runtime.bimanual import ArmCapsules, BimanualRun, collision_free_timing, plan_timeline
    from rigvid.runtime.executive import Executive, ExecutiveConfig
    from rigvid.runtime.planner import check_plan
    from rigvid.runtime.safety_config import load_safety_config
    from rigvid.runtime.trajectory.plan import read_plan
    from rigvid.skills.video import Video, write_strip

    scene = task.scene()
    keys = [a.key for a in scene.arms]
    plans = {k: read_plan(run_dir / k / "plan.json") for k in keys}
    descriptions = {a.key: a.description for a in scene.arms}
    safety = {k: load_safety_config(descriptions[k]) for k in keys}
    for k in keys:  # the files are re-read: validate them against the arm that will run them
        check_plan(plans[k], descriptions[k], safety[k])
    arms = {a.key: ArmCapsules(a.description, a.T_world_base) for a in scene.arms}
    timelines = {k: plan_timeline(plans[k], descriptions[k], safety[k]) for k in keys}
    timing = collision_free_timing(timelines, arms)
    robot = registry.create(task.robot, realtime=False, scene=scene)
    frames: list[np.ndarray] = []
    try:
        executives = {}
        for k in keys:
            robot.arms[k].connect()
            robot.arms[k].enable()
            executives[k] = Executive(robot.arms[k], robot.clock, descriptions[k], ExecutiveConfig())
        camera = robot.cameras[task.camera]
        frames.append(camera.read().rgb)
        next_t = [robot.clock.now() + STRIP_PERIOD_S]

        def on_tick() -> None:
            if robot.clock.now() >= next_t[0]:
                frames.append(camera.read().rgb)
                next_t[0] += STRIP_PERIOD_S

        run = BimanualRun(plans, executives, {k: robot.grippers[k] for k in keys}, arms, timing, on_tick)
        report = run.run()
        run.hold(SETTLE_S)  # released shoes land before the check
        frames.append(camera.read().rgb)
        check = task.check(robot.backend)
    finally:
        robot.close()
    strip = Video(frames=np.stack(frames), fps=1.0 / STRIP_PERIOD_S, source={"generator": "rigvid bimanual execution"},
                  simulated=True)
    write_strip(strip, run_dir / "execution_strip.png", n=min(8, len(frames)))
    (run_dir / "execution.json").write_text(json.dumps({"run": report, "check": check.to_dict()}, indent=2, default=float))
    return {"run": report, "check": check}
