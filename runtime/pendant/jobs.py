"""Running a plan (or the demo skill) from the pendant, with pause, resume, step and abort.

A job runs in a thread of the server and talks to the executive only through its public API.
Everything CPU-heavy happens in a child process, never beside the control loop: the demo's front
end (``rigvid imitate``) and the plan's validation and path sampling (``python -m
rigvid.runtime.pendant.jobs``, which re-validates the plan for this robot with ``check_plan`` and
writes the spline-sampled tool paths to an ``.npz`` file). The server then only loads arrays.

The server runs in manual (teach) mode, so a job is slowed to the teach speed: its speed override
is capped so the plan's fastest tool motion stays below the manual TCP limit.

Unlike ``rigvid run``, a job can stay paused as long as the operator wants; pausing between steps
(during a gripper dwell) holds before the next step.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigvid.drivers.errors import RigvidError

DEMO_COMMAND = "pour water on the plant"
#: Margin below the teach speed for a job's fastest plan segment (the spline may overshoot the samples).
TEACH_MARGIN = 0.9


@dataclass(frozen=True)
class PreparedStep:
    name: str
    kind: str  # "path" or "gripper"
    path: object = None  # PosePath for a path step
    width_m: float = 0.0
    force_n: float | None = None
    dwell_s: float = 0.0


def plan_peak_speed(plan) -> float:
    """The fastest tool speed (m/s) between consecutive samples of the plan's path steps."""
    peak = 0.0
    for step in plan.path_steps():
        v = np.linalg.norm(np.diff(step.T[:, :3, 3], axis=0), axis=1) / np.diff(step.t)
        peak = max(peak, float(v.max(initial=0.0)))
    return peak


def job_speed(override: float, peak_speed: float, teach_speed: float) -> float:
    """The speed override a job runs at: the operator's, capped to keep the tool under the teach speed."""
    if peak_speed <= 0.0:
        return override
    return float(min(override, TEACH_MARGIN * teach_speed / peak_speed))


class Job:
    """One plan run; ``state``: preparing, moving-to-start, running, paused, done, failed or aborted."""

    def __init__(self, name: str, ex, gripper, robot: str, arm: str, override: float, teach_speed: float, work_dir: Path):
        self.name, self.ex, self.gripper = name, ex, gripper
        self.robot, self.arm, self.work_dir = robot, arm, Path(work_dir)
        self.override, self.teach_speed = override, teach_speed
        self.state = "preparing"
        self.message = ""
        self.step_name = ""
        self.step_index = 0
        self.steps_total = 0
        self.speed = override
        self.result: dict = {}
        self._abort = threading.Event()
        self._resume = threading.Event()
        self._resume.set()
        self._child: subprocess.Popen | None = None
        self._peak: float | None = None  # the plan's fastest tool speed (m/s), once read
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ control (server threads)
    def start_plan(self, plan_path: Path) -> None:
        self._thread = threading.Thread(target=self._guard, args=(lambda: Path(plan_path),), name="rigvid-job", daemon=True)
        self._thread.start()

    def start_demo(self) -> None:
        self._thread = threading.Thread(target=self._guard, args=(self._imitate,), name="rigvid-job", daemon=True)
        self._thread.start()

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed", "aborted")

    def set_override(self, override: float) -> None:
        self.override = override
        if self._peak is not None:
            self.speed = job_speed(override, self._peak, self.teach_speed)
            self.ex.set_speed(max(self.speed, 0.01))

    def pause(self) -> None:
        self._resume.clear()
        self.ex.pause()

    def resume(self) -> None:
        self._resume.set()
        self.ex.resume()

    def abort(self) -> None:
        self._abort.set()
        self._resume.set()
        child = self._child
        if child is not None and child.poll() is None:
            child.terminate()
        self.ex.abort()

    def to_dict(self) -> dict:
        return {"name": self.name, "state": self.state, "message": self.message, "step": self.step_name,
                "step_index": self.step_index, "steps": self.steps_total, "speed": round(self.speed, 4), **self.result}

    # ------------------------------------------------------------------ the job thread
    def _guard(self, get_plan) -> None:
        try:
            self._run(get_plan())
        except RigvidError as exc:
            self._end("aborted" if self._abort.is_set() else "failed", str(exc))
        except Exception as exc:  # noqa: BLE001 - a job's bug must end the job, not the server
            self._end("failed", f"{type(exc).__name__}: {exc}")

    def _run(self, plan_path: Path) -> None:
        from rigvid.runtime.trajectory.path import PosePath
        from rigvid.runtime.trajectory.plan import read_plan

        self.state, self.message = "preparing", f"validating {plan_path.name} for {self.robot}"
        plan = read_plan(plan_path)
        paths_file = self.work_dir / f"{plan_path.stem}.paths.npz"
        self._child_run([sys.executable, "-m", "rigvid.runtime.pendant.jobs", str(plan_path), "--robot", self.robot,
                         "--arm", self.arm, "--out", str(paths_file)], "validation")
        with np.load(paths_file) as arrays:
            paths = {k: arrays[k] for k in arrays.files}
        steps = [PreparedStep(s.name, "path", path=PosePath(paths[f"p{i}"], paths[f"R{i}"], self.ex.period))
                 if hasattr(s, "T") else PreparedStep(s.name, "gripper", width_m=s.width_m, force_n=s.force_n, dwell_s=s.dwell_s)
                 for i, s in enumerate(plan.steps)]
        self.steps_total = len(steps)
        self._peak = plan_peak_speed(plan)
        self.speed = job_speed(self.override, self._peak, self.teach_speed)
        self.ex.set_speed(max(self.speed, 0.01))
        self.state, self.step_name, self.message = "moving-to-start", "start", "joint move to the plan's start"
        self.ex.move_joints(plan.q_start)
        self._wait_activity("move done")
        t0 = time.monotonic()
        for i, step in enumerate(steps):
            self._resume.wait()
            self._check_abort()
            self.step_index, self.step_name = i + 1, step.name
            self.state, self.message = "running", f"step {i + 1}/{len(steps)}: {step.name}"
            if step.kind == "path":
                self.ex.execute(step.path)
                self._wait_activity("path done")
            else:
                self._gripper(step)
        self.result = {"duration_s": round(time.monotonic() - t0, 3)}
        self._end("done", f"{self.name}: all {len(steps)} steps done")

    def _imitate(self) -> Path:
        """The demo skill's front end in a child process: a plan from the simulated pour demonstration."""
        run_dir = self.work_dir / f"demo-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"
        self.state, self.message = "preparing", f"imitating {DEMO_COMMAND!r} (front end in a child process)"
        self._child_run([sys.executable, "-m", "rigvid.runtime.cli", "imitate", DEMO_COMMAND, "--scene", "pour",
                         "--out", str(run_dir), "--json"], "the demo's front end")
        return run_dir / "plan.json"

    def _child_run(self, argv: list[str], what: str) -> None:
        from rigvid.drivers.realtime import keep_off_control_cpu

        self.work_dir.mkdir(parents=True, exist_ok=True)
        self._child = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                       preexec_fn=lambda: (os.nice(10), keep_off_control_cpu()))
        out, err = self._child.communicate()
        code, self._child = self._child.returncode, None
        self._check_abort()
        if code != 0:
            lines = [ln for ln in (err or out).strip().splitlines() if ln.strip()]
            raise RigvidError(f"{what} failed: {lines[-1] if lines else f'exit code {code}'}")

    def _gripper(self, step: PreparedStep) -> None:
        if self.gripper is None:
            raise RigvidError(f"step {step.name!r} needs a gripper; {self.robot} has none")
        self.gripper.command_width(step.width_m, step.force_n)
        t_end = time.monotonic() + step.dwell_s
        while time.monotonic() < t_end:
            self._check_abort()
            self._check_stopped()
            time.sleep(0.02)

    def _wait_activity(self, done: str) -> None:
        """Wait, without a timeout (pauses may be long), until the activity ends with a message starting ``done``."""
        time.sleep(0.05)  # let the loop take the command
        while True:
            st = self.ex.status
            self._check_abort()
            self._check_stopped()
            if st.activity is None and st.state.value == "idle":
                if not st.message.startswith(done):  # refused, or ended by someone else
                    raise RigvidError(st.message)
                return
            if st.state.value == "paused":
                self.state = "paused"
            elif self.state == "paused":
                self.state = "running" if self.step_index else "moving-to-start"
            time.sleep(0.02)

    def _check_stopped(self) -> None:
        st = self.ex.status
        if st.state.value in ("protective_stop", "fault", "estop"):
            raise RigvidError(f"stopped: {st.state.value}: {st.message}")

    def _check_abort(self) -> None:
        if self._abort.is_set():
            raise RigvidError("aborted by the operator")

    def _end(self, state: str, message: str) -> None:
        self.state, self.message = state, message


# ---------------------------------------------------------------------- the child process
def prepare(plan_path: Path, robot: str, arm: str, out: Path) -> None:
    """Re-validate a plan for the robot and sample its path steps at the control period into ``out`` (.npz)."""
    from rigvid.drivers import registry
    from rigvid.runtime.planner import check_plan
    from rigvid.runtime.safety_config import load_safety_config
    from rigvid.runtime.trajectory.path import spline_path
    from rigvid.runtime.trajectory.plan import read_plan

    desc = registry.entry(robot).load_descriptions()[arm]
    plan = read_plan(plan_path)
    check_plan(plan, desc, load_safety_config(desc))
    arrays = {}
    for i, step in enumerate(plan.steps):
        if hasattr(step, "T"):
            path = spline_path(step.t, step.T, 1.0 / desc.control_rate_hz)
            arrays[f"p{i}"], arrays[f"R{i}"] = path.p, path.R
    tmp = out.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rigvid.runtime.pendant.jobs", description=prepare.__doc__)
    p.add_argument("plan", type=Path)
    p.add_argument("--robot", required=True)
    p.add_argument("--arm", required=True)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    try:
        prepare(args.plan, args.robot, args.arm, args.out)
    except RigvidError as exc:
        print(f"rigvid: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps({"ok": True, "paths": str(args.out)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
