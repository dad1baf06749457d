"""One trial of a simulated task: the front end on its simulated demonstration, execution, the success check.

:func:`run_demo` is what ``rigvid demo --task T --robot R`` and every trial of ``rigvid eval``
run: the imitation stages (skills/pipeline.py) on the task's scene, its plan executed on the
simulated robot in the same scene (skills/demo_execution.py, closed loop by default), the
task's success check. A stage that raises, an execution that does not end IDLE and a failed
check are all a *failure* with the stage it happened in (``failed_stage``: a pipeline stage,
``execute`` or ``check``), never an exception, so an evaluation counts them; a bug that is not
a RigvidError still raises.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable

from rigvid.drivers.errors import RigvidError

#: Where a trial can fail, in pipeline order (the stages, then execution, then the task's check).
FAILURE_STAGES = ("video", "filter", "mask", "depth", "track", "grasp", "plan", "execute", "check")


def run_demo(run_dir: Path, task_name: str, robot: str | None = None, seed: int = 0, perturb: str | None = None,
             closed_loop: bool = True, on_stage: Callable[[str, str], None] | None = None,
             progress: Callable[[int, int], None] | None = None) -> dict:
    """Run one trial into ``run_dir``; returns the summary (also written to summary.json)."""
    from rigvid.drivers.errors import ValidationError
    from rigvid.skills.tasks import task_entry

    entry = task_entry(task_name)
    entry.robot_or_default(robot)
    if entry.bimanual and (perturb is not None or not closed_loop):
        raise ValidationError(f"task {task_name!r} is bimanual and runs open loop: --perturb and --open-loop do not apply")
    t0 = time.perf_counter()
    if entry.bimanual:
        from rigvid.skills.bimanual_demo import run_bimanual_demo

        summary = run_bimanual_demo(Path(run_dir), task_name, robot, seed, on_stage=on_stage, progress=progress)
    else:
        summary = _single_arm(Path(run_dir), task_name, robot, seed, perturb, closed_loop, on_stage, progress)
    summary.update(task=task_name, seed=seed, duration_s=round(time.perf_counter() - t0, 2), run_dir=str(run_dir))
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    (Path(run_dir) / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def _single_arm(run_dir: Path, task_name: str, robot: str | None, seed: int, perturb: str | None, closed_loop: bool,
                on_stage, progress) -> dict:
    from rigvid.skills.demo_execution import execute_demo
    from rigvid.skills.pipeline import new_run, run_stages
    from rigvid.skills.scene import open_scene

    current = ["video"]

    def stage_seen(name: str, event: str) -> None:
        current[0] = name
        if on_stage is not None:
            on_stage(name, event)

    try:
        scene = open_scene(task_name, run_dir, seed, robot)
        ctx = new_run(run_dir, scene.task.command, scene, seed)
        stages = run_stages(ctx, on_stage=stage_seen, progress=progress)
    except RigvidError as exc:
        return failure_summary(current[0], str(exc), robot or "")
    task = ctx.task
    stage_seen("execute", "start")
    t_exec = time.perf_counter()
    try:
        executed = execute_demo(run_dir, task, perturb=perturb, closed_loop=closed_loop, seed=seed)
    except RigvidError as exc:
        return failure_summary("execute", str(exc), task.robot, stages)
    run, check = executed["run"], executed["check"]
    track = stages["track"]
    return {
        **check.to_dict(),  # the check's measurements; its "success" is overridden by the verdict's
        **verdict(run, check, task.robot),
        "tracker_hz": round(track["tracker_hz"], 1),
        "rollout_trans_err_mm": round(track["trans_err_mm_rms"], 3),
        "rollout_rot_err_deg": round(track["rot_err_deg_rms"], 3),
        "rollout_trans_err_mm_max": round(track["trans_err_mm_max"], 3),
        "rollout_rot_err_deg_max": round(track["rot_err_deg_max"], 3),
        "depth_rel_err_on_object": round(stages["depth"]["object_rel_err_median"], 5),
        "grasp": stages["grasp"]["source"],
        "execution_ok": run["ok"],
        "execution_state": run["state"],
        "execution_message": run["message"],
        "closed_loop": closed_loop,
        "perturbations": executed["perturbations"],
        "deviations_detected": run.get("deviations_detected", 0),
        "backtracks": run.get("backtracks", 0),
        "realignments": run.get("realignments", 0),
        "detection_latency_frames_max": run.get("detection_latency_frames_max"),
        "stage_s": {**{k: v["seconds"] for k, v in stages.items()}, "execute": round(time.perf_counter() - t_exec, 3)},
        "strip": str(run_dir / "execution_strip.png"),
    }


def verdict(run: dict, check, robot: str) -> dict:
    """Success, the failing stage (``execute``: the run did not end IDLE; ``check``: the task failed) and why."""
    failed = None if run["ok"] and check.success else ("execute" if not run["ok"] else "check")
    return {"success": failed is None, "failed_stage": failed,
            "message": run["message"] if not run["ok"] else check.summary(), "robot": robot,
            "check_summary": check.summary()}


def failure_summary(stage: str, message: str, robot: str, stages: dict | None = None) -> dict:
    """The summary of a trial that failed at ``stage``."""
    return {"success": False, "failed_stage": stage, "message": message, "robot": robot,
            "stage_s": {k: v["seconds"] for k, v in (stages or {}).items()}}
