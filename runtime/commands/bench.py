"""``rigvid bench ik | loop | track``: benchmarks that print their figures (one JSON object with --json)."""
from __future__ import annotations

import json
import multiprocessing
import threading
import time

from rigvid.runtime.commands.robot_args import add_robot_arguments, robot_options


def register(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks", description="Benchmarks: IK step time, control-loop timing, tracking accuracy.")
    bsub = b.add_subparsers(dest="bench_command", metavar="BENCH", required=True)
    ik = bsub.add_parser("ik", help="the reference IK problem (see rigvid/runtime/ik_benchmark.py)")
    ik.add_argument("--solver", default="daqp", help="QP solver: daqp (default), osqp, or any qpsolvers name")
    ik.add_argument("--json", action="store_true")
    ik.set_defaults(func=bench_ik)
    loop = bsub.add_parser("loop", help="the executive at its rate on the sim, following a path, with a CPU-heavy neighbour")
    add_robot_arguments(loop, arm=False)
    loop.add_argument("--seconds", type=float, default=10.0)
    loop.add_argument("--rate", type=float, help="loop rate in Hz (default: the arm's)")
    loop.add_argument(
        "--neighbour",
        choices=("process", "thread", "none"),
        default="process",
        help="the CPU-heavy neighbour: a busy process, as the live tracker runs (default), a busy Python thread, or none",
    )
    loop.add_argument("--json", action="store_true")
    loop.set_defaults(func=bench_loop)
    tr = bsub.add_parser("track", help="sim tool tracking of reference trajectories (circle, line + 90 deg, 100 deg pour tilt)")
    tr.add_argument("--robot", default="sim-xarm7")
    tr.add_argument("--json", action="store_true")
    tr.set_defaults(func=bench_track)


def _print(args, result: dict) -> int:
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k}: {v}")
    return 0


def bench_ik(args) -> int:
    from rigvid.runtime.ik_benchmark import run_rigvid

    return _print(args, {"library": "rigvid", "solver": args.solver, **run_rigvid(args.solver)})


def _busy_python(stop, off_control_cpu: bool = False) -> None:
    if off_control_cpu:  # as the runtime's tracker process does
        from rigvid.drivers.realtime import keep_off_control_cpu

        keep_off_control_cpu()
    x = 0
    while not stop.is_set():
        for i in range(10_000):
            x = (x * 31 + i) % 1_000_003


def _neighbour(kind: str):
    if kind == "process":
        stop = multiprocessing.get_context("spawn").Event()
        worker = multiprocessing.get_context("spawn").Process(target=_busy_python, args=(stop, True), daemon=True)
    elif kind == "thread":
        stop = threading.Event()
        worker = threading.Thread(target=_busy_python, args=(stop,), daemon=True)
    else:
        return None, None
    worker.start()
    return stop, worker


def bench_loop(args) -> int:
    from rigvid.runtime.bench_paths import circle
    from rigvid.runtime.executive import ExecutiveConfig
    from rigvid.runtime.session import executive_session

    stop, worker = _neighbour(args.neighbour)
    try:
        with executive_session(args.robot, realtime=True, config=ExecutiveConfig(rate_hz=args.rate), **robot_options(args)) as (_, ex):
            turns = max(1.0, args.seconds / 4.0)
            ex.execute(circle(ex.tool_pose(ex.q_cmd), ex.period, radius=0.05, duration=args.seconds + 2.0, turns=turns))
            time.sleep(0.5)  # warm-up is not measured
            ex.stats.reset()
            time.sleep(args.seconds)
            stats = ex.stats.summary()
            notes = [m for _, kind, m in ex.events if kind == "realtime"]
            ex.abort()
    finally:
        if stop is not None:
            stop.set()
            worker.join(2.0)
    result = {
        "robot": args.robot,
        "neighbour": args.neighbour,
        "scheduling": "; ".join(notes),
        **{k: stats[k] for k in ("rate_hz", "ticks", "period_p50_us", "period_p99_us", "deadline_misses")},
        "period_err_p99_us": stats["period_err_p99_us"],
        "period_max_us": stats["period_max_us"],
        "jitter_p99_us": stats["jitter_p99_us"],
        "deadline_miss_ratio": round(stats["deadline_misses"] / max(stats["ticks"], 1), 5),
    }
    return _print(args, result)


def bench_track(args) -> int:
    import numpy as np

    from rigvid.runtime.bench_paths import TRACK_PATHS
    from rigvid.runtime.session import executive_session

    per_path = {}
    for name, make in TRACK_PATHS.items():
        with executive_session(args.robot, realtime=False) as (_, ex):
            ex.execute(make(ex.tool_pose(ex.q_cmd), ex.period))
            ex.wait_idle(60.0)
            per_path[name] = {**ex.tracking.summary(), "final_state": ex.status.state.value}
    n = np.array([p["samples"] for p in per_path.values()], float)
    rms = lambda key: float(np.sqrt(np.sum(n * np.array([p[key] for p in per_path.values()]) ** 2) / n.sum()))  # noqa: E731
    result = {
        "rms_pos_err_mm": round(rms("rms_pos_err_mm"), 3),
        "max_pos_err_mm": max(p["max_pos_err_mm"] for p in per_path.values()),
        "rms_rot_err_deg": round(rms("rms_rot_err_deg"), 3),
        "max_rot_err_deg": max(p["max_rot_err_deg"] for p in per_path.values()),
        "paths": per_path,
    }
    return _print(args, result)
