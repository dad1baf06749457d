"""Executing a simulated task's plan on its robot: closed loop (default) or open loop, optionally perturbed.

The plan runs in the task's scene in lockstep (simulation time), the active object
physically grasped and carried. Closed loop, the task camera's frames are tracked live by
the CPU tracker and the run recovers from deviations (runtime/closed_loop.py). A
perturbation starts part-way through the ``follow`` step (the point chosen from the seed):

* ``push``: a horizontal shove on the arm's wrist (the last joint's link) that displaces the tool
  by about 6 cm before letting go;
* ``twist``: the object turned in the grasp by 25-30 deg (either way) about the pads' axis.

Afterwards: the task's success check and an image strip of the run.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

PERTURBATIONS = ("push", "twist")
#: Side-camera frames saved from the execution for the strip (one every this many seconds).
STRIP_PERIOD_S = 1.0
#: A perturbation starts between these fractions of the follow step (uniform, from the seed).
PERTURB_WINDOW = (0.2, 0.5)
#: The twist's angle (deg, uniform, either way): clearly past the 20 deg deviation threshold.
TWIST_DEG = (25.0, 30.0)


def execute_demo(run_dir: Path, task, perturb: str | None = None, closed_loop: bool = True, seed: int = 0) -> dict:
    """Run plan.json; return {"run": report, "check": TaskCheck, "perturbations": [...]}; writes execution.json and the strip."""
    from rigvid.runtime.session import executive_session
    from rigvid.runtime.trajectory.plan import read_plan
    from rigvid.skills.task import SETTLE_S
    from rigvid.skills.video import Video, write_strip

    if perturb is not None and perturb not in PERTURBATIONS:
        raise ValueError(f"unknown perturbation {perturb!r}; known: {', '.join(PERTURBATIONS)}")
    plan = read_plan(run_dir / "plan.json")
    frames: list[np.ndarray] = []
    with executive_session(task.robot, realtime=False, scene=task.scene()) as (robot, ex):
        camera = robot.cameras[task.camera]
        frames.append(camera.read().rgb)
        next_t = [ex.clock.now() + STRIP_PERIOD_S]
        perturbation = _perturbation(perturb, robot, ex, task, seed)

        def hook(executive) -> None:
            now = executive.clock.now()
            if perturbation is not None:
                perturbation.update(now)
            if now >= next_t[0]:
                frames.append(camera.read().rgb)
                next_t[0] += STRIP_PERIOD_S

        follow = next(s for s in plan.steps if s.name == "follow")
        rng = np.random.default_rng(7000 + seed)
        delay = follow.duration * rng.uniform(*PERTURB_WINDOW)

        def on_step(name: str, executive) -> None:
            executive._tick_hook = hook  # from the first step on (not during the move to the start)
            if name == "follow" and perturbation is not None:
                perturbation.arm(executive.clock.now() + delay)

        if closed_loop:
            report = _closed_loop(plan, robot, ex, camera, task, on_step)
        else:
            from rigvid.runtime.plan_runner import run_plan

            report = run_plan(plan, ex, robot.grippers["arm"], realtime=False, on_step=on_step)
        ex._tick_hook = None
        ex.run(lambda: False, timeout_s=SETTLE_S)  # a released object lands before the check
        frames.append(camera.read().rgb)
        check = task.check(robot.backend)
    strip = Video(frames=np.stack(frames), fps=1.0 / STRIP_PERIOD_S, source={"generator": "rigvid demo execution"},
                  simulated=True)
    write_strip(strip, run_dir / "execution_strip.png", n=min(8, len(frames)))
    applied = perturbation.log if perturbation is not None else []
    (run_dir / "execution.json").write_text(json.dumps(
        {"run": report, "check": check.to_dict(), "perturbations": applied}, indent=2, default=float))
    return {"run": report, "check": check, "perturbations": applied}


def _closed_loop(plan, robot, ex, camera, task, on_step) -> dict:
    from rigvid.drivers.frames import invert
    from rigvid.runtime.closed_loop import ClosedLoopRunner
    from rigvid.runtime.live_tracking import LiveTracker, LockstepFrames, ToolKinematics
    from rigvid.skills.objects import part_mesh
    from rigvid.skills.tracker import IcpConfig, IcpTracker

    world = robot.backend
    T_base_world = invert(task.scene().arms[0].T_world_base)
    live = LiveTracker(IcpTracker(part_mesh(task.active_model), IcpConfig(seed=task.seed)), camera.intrinsics.K,
                       plan.T_base_cam, tool=ToolKinematics(ex.description))
    with LockstepFrames(ex, camera, live) as frames:
        runner = ClosedLoopRunner(plan, ex, robot.grippers["arm"], frames, ex.supervisor.safety, realtime=False,
                                  truth=lambda: T_base_world @ world.object_pose(task.active), on_step=on_step)
        return runner.run()


def _perturbation(kind: str | None, robot, ex, task, seed: int):
    from rigvid.sim_backends.perturb import Push, Twist

    if kind is None:
        return None
    rng = np.random.default_rng(9000 + seed)
    if kind == "push":
        angle = rng.uniform(0.0, 2 * np.pi)

        def displacement() -> float:
            return float(np.linalg.norm(ex.tool_pose(ex.q)[:3, 3] - ex.tool_pose(ex.q_cmd)[:3, 3]))

        return Push(robot.backend, _wrist_body(robot.backend.model, ex.description), np.array([np.cos(angle), np.sin(angle), 0.0]), displacement)
    return Twist(robot.backend, "arm", task.active, angle_deg=float(rng.uniform(*TWIST_DEG)) * rng.choice([-1.0, 1.0]))


def _wrist_body(model, description) -> str:
    """The MuJoCo body that the arm's last joint moves (xArm7: link7)."""
    joint = model.joint(f"arm/{description.arm_joints[-1]}").id
    return model.body(int(model.jnt_bodyid[joint])).name
