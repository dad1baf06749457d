"""``rigvid tasks`` and ``rigvid eval``: the task library and seeded trials of it (skills/tasks.py, skills/evaluation.py).

``rigvid tasks [--json]`` lists each task, its robots and targets. ``rigvid eval --task T
[--robot R] --seeds N [--jobs J] [--out DIR] --json`` runs N seeded trials (``rigvid demo``
each) and prints one JSON object; ``rigvid eval --all`` runs every task on every robot and
prints the results table in Markdown (``--json``: a list of the per-task objects). The exit
status is 1 when a result is below its target.
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from rigvid.drivers.errors import RigvidError


def register(sub) -> None:
    t = sub.add_parser("tasks", help="list the simulated tasks, their robots and success targets",
                       description="The task library (skills/tasks.py): each task's name, description, robots (the "
                       "first is the default) and the success target over 10 seeds.")
    t.add_argument("--json", action="store_true", help="print one JSON object")
    t.set_defaults(func=tasks_command)

    e = sub.add_parser("eval", help="seeded trials of a task (or of all of them) with success counts",
                       description="Run N seeded trials of a task on a simulated robot (each is `rigvid demo --task T "
                       "--robot R --seed S`, default parameters) and report trials, successes, success_rate, failures "
                       "by stage and mean_duration_s; with --all, every task on every robot and a Markdown table.")
    which = e.add_mutually_exclusive_group(required=True)
    which.add_argument("--task", help="the task (rigvid tasks)")
    which.add_argument("--all", action="store_true", help="every task on every robot")
    e.add_argument("--robot", help="the simulated robot (default: the task's first)")
    e.add_argument("--seeds", type=int, default=10, help="number of trials, seeds FIRST..FIRST+N-1 (default 10)")
    e.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    e.add_argument("--jobs", type=int, default=1, help="trials run in parallel worker processes (default 1)")
    e.add_argument("--out", type=Path, help="keep the run folders here (default: a new temporary folder)")
    e.add_argument("--json", action="store_true", help="print JSON (with --all: a list of per-task objects)")
    e.set_defaults(func=eval_command)


def tasks_command(args) -> int:
    from rigvid.skills.tasks import TASKS

    rows = [{"task": e.name, "summary": e.summary, "robots": list(e.robots), "targets": e.targets,
             "bimanual": e.bimanual} for e in TASKS.values()]
    if args.json:
        print(json.dumps({"tasks": rows}))
        return 0
    for r in rows:
        robots = ", ".join(f"{robot} (target {k}/10)" for robot, k in r["targets"].items())
        print(f"{r['task']:14s} {r['summary']}\n{'':14s} robots: {robots}")
    return 0


def eval_command(args) -> int:
    from rigvid.skills.evaluation import evaluate, evaluate_all, markdown_table

    if args.seeds < 1 or args.jobs < 1:
        raise RigvidError("--seeds and --jobs must be at least 1")
    if args.all and args.robot:
        raise RigvidError("--robot chooses the robot of one --task; --all runs every task on each of its robots")
    root = args.out or Path(tempfile.mkdtemp(prefix="rigvid-eval-"))
    t0 = time.perf_counter()

    def on_trial(trial_args, result) -> None:
        _, task, robot, seed = trial_args
        verdict = "success" if result["success"] else f"FAILED at {result['failed_stage']}: {result['message']}"
        print(f"[{time.perf_counter() - t0:7.1f} s] {task} {robot} seed {seed}: {verdict}", file=sys.stderr, flush=True)

    if args.all:
        results = evaluate_all(args.seeds, root, args.first_seed, args.jobs, on_trial)
        if args.json:
            print(json.dumps(results, default=float))
        else:
            print(markdown_table(results))
            print(f"\n{args.seeds} seeds per row (from {args.first_seed}); run folders in {root}")
        return 0 if all(r["meets_target"] for r in results) else 1
    result = evaluate(args.task, args.robot, args.seeds, root, args.first_seed, args.jobs, on_trial)
    result["run_root"] = str(root)
    if args.json:
        print(json.dumps(result, default=float))
    else:
        print(markdown_table([result]))
    return 0 if result["meets_target"] else 1
