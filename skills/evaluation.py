"""Seeded trials of the task library: ``rigvid eval --task T --robot R --seeds N`` and ``rigvid eval --all``.

Each trial is :func:`rigvid.skills.demo.run_demo` in its own run folder (``ROOT/<task>-<robot>/seed<N>``)
with the task's default parameters; trials run in ``jobs`` worker processes (spawned, so each
has its own MuJoCo renderer). A trial's exception other than a RigvidError is a bug and is
reported as the ``error`` stage with its message, so one crash does not lose the others.
"""
from __future__ import annotations

import concurrent.futures
import multiprocessing
import traceback
from pathlib import Path

from rigvid.skills.demo import FAILURE_STAGES


def _trial(args: tuple) -> dict:
    from rigvid.skills.demo import run_demo

    run_dir, task, robot, seed = args
    try:
        s = run_demo(Path(run_dir), task, robot, seed)
    except Exception as exc:  # noqa: BLE001 - a bug in one trial must not lose the others
        return {"seed": seed, "success": False, "failed_stage": "error", "duration_s": None,
                "message": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(limit=8)}
    return {"seed": seed, "success": s["success"], "failed_stage": s["failed_stage"], "duration_s": s["duration_s"],
            "message": s["message"], "run_dir": s["run_dir"]}


def _run_trials(jobs_args: list[tuple], jobs: int, on_trial=None) -> list[dict]:
    if jobs <= 1:
        out = []
        for a in jobs_args:
            out.append(_trial(a))
            if on_trial is not None:
                on_trial(a, out[-1])
        return out
    ctx = multiprocessing.get_context("spawn")
    results: dict[int, dict] = {}
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = {pool.submit(_trial, a): i for i, a in enumerate(jobs_args)}
        for f in concurrent.futures.as_completed(futures):
            i = futures[f]
            results[i] = f.result()
            if on_trial is not None:
                on_trial(jobs_args[i], results[i])
    return [results[i] for i in range(len(jobs_args))]


def summarize(task: str, robot: str, trials: list[dict], target: int | None = None) -> dict:
    """The evaluation's JSON: counts, the failures by stage, the mean duration, the target."""
    n = len(trials)
    successes = sum(1 for t in trials if t["success"])
    failures: dict[str, int] = {}
    for t in trials:
        if not t["success"]:
            failures[t["failed_stage"]] = failures.get(t["failed_stage"], 0) + 1
    order = {s: i for i, s in enumerate(FAILURE_STAGES + ("error",))}
    durations = [t["duration_s"] for t in trials if t["duration_s"] is not None]
    out = {
        "task": task, "robot": robot, "trials": n, "successes": successes,
        "success_rate": round(successes / n, 4) if n else 0.0,
        "failures": dict(sorted(failures.items(), key=lambda kv: order.get(kv[0], 99))),
        "mean_duration_s": round(sum(durations) / len(durations), 2) if durations else None,
        "seeds": trials,
    }
    if target is not None:  # the target is out of 10 trials
        out.update(target=f"{target}/10", meets_target=successes * 10 >= target * n)
    return out


def evaluate(task: str, robot: str | None, seeds: int, root: Path, first_seed: int = 0, jobs: int = 1,
             on_trial=None) -> dict:
    """``seeds`` trials of ``task`` on ``robot`` (default: the task's first robot)."""
    from rigvid.skills.tasks import task_entry

    entry = task_entry(task)
    robot = entry.robot_or_default(robot)
    folder = Path(root) / f"{task}-{robot}"
    args = [(str(folder / f"seed{s}"), task, robot, s) for s in range(first_seed, first_seed + seeds)]
    return summarize(task, robot, _run_trials(args, jobs, on_trial), entry.targets[robot])


def evaluate_all(seeds: int, root: Path, first_seed: int = 0, jobs: int = 1, on_trial=None) -> list[dict]:
    """Every (task, robot) pair of the library, in the library's order; one pool for all trials."""
    from rigvid.skills.tasks import TASKS

    pairs = [(e.name, r) for e in TASKS.values() for r in e.robots]
    args = [(str(Path(root) / f"{t}-{r}" / f"seed{s}"), t, r, s) for t, r in pairs
            for s in range(first_seed, first_seed + seeds)]
    trials = _run_trials(args, jobs, on_trial)
    out = []
    for t, r in pairs:
        mine = [tr for a, tr in zip(args, trials) if a[1] == t and a[2] == r]
        out.append(summarize(t, r, mine, TASKS[t].targets[r]))
    return out


def markdown_table(results: list[dict]) -> str:
    """The results table (like the paper's), one row per task and robot."""
    from rigvid.skills.tasks import TASKS

    lines = ["| task | robot | success (sim) | target | paper (real robot, filtered video) | failures by stage | mean trial time |",
             "|---|---|---|---|---|---|---|"]
    for r in results:
        fails = ", ".join(f"{k} {v}" for k, v in r["failures"].items()) or "none"
        paper = TASKS[r["task"]].paper.get(r["robot"], "—")
        mark = "" if r.get("meets_target", True) else " (below target)"
        lines.append(f"| {r['task']} | {r['robot']} | {r['successes']}/{r['trials']}{mark} | {r.get('target', '—')} | "
                     f"{paper} | {fails} | {r['mean_duration_s']} s |")
    return "\n".join(lines)
