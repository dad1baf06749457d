"""Closed-loop recovery over seeds: each seed's demo plan executed unperturbed, pushed and twisted.

For every seed the front end runs once (as ``rigvid demo`` does), then the plan is executed
closed loop three times in fresh simulations: no perturbation, ``push``, ``twist``. Prints one
JSON line per execution as it finishes and a summary object last: success counts, runs that
logged detection -> recovery -> resume, spurious recoveries (any recovery without a
perturbation), the worst detection latency in tracker frames. A seed whose front end finds
no plan counts as a failed run of every kind.

Run: python benchmarks/closed_loop_eval.py [--seeds N] [--first S] [--out DIR] [--kinds none,push,twist]
(with --out, a seed's run folder that already holds a plan is reused: its front end is not run again)
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

def _logged_recovery(events: list[dict]) -> bool:
    """detection, then a recovery action, then resume, in that order."""
    kinds = [e["kind"] for e in events]
    if "deviation" not in kinds:
        return False
    i = kinds.index("deviation")
    rest = kinds[i + 1:]
    return any(k in ("backtrack", "realign") for k in rest) and "resume" in rest


def _front_end_failure(seed: int, kind: str | None, exc: Exception) -> dict:
    return {"seed": seed, "perturb": kind or "none", "success": False, "message": f"front end: {exc}",
            "deviations": 0, "backtracks": 0, "realignments": 0, "latency_frames": None, "logged_recovery": False}


def main() -> dict:
    from rigvid.drivers.errors import RigvidError
    from rigvid.skills.demo_execution import execute_demo
    from rigvid.skills.pipeline import load_run, new_run, run_stages
    from rigvid.skills.pour import COMMAND

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--out", type=Path, help="keep the run folders here (default: a temporary folder)")
    ap.add_argument("--kinds", default="none,push,twist", help="comma-separated: none, push, twist (default: all)")
    args = ap.parse_args()
    kinds = [None if k == "none" else k for k in args.kinds.split(",")]
    root = args.out or Path(tempfile.mkdtemp(prefix="rigvid-closed-loop-"))
    rows = []
    for seed in range(args.first, args.first + args.seeds):
        run_dir = root / f"seed{seed}"
        if not (run_dir / "plan.json").is_file():
            try:
                run_stages(new_run(run_dir, COMMAND, "pour", seed))
            except RigvidError as exc:  # no plan, so every execution of this seed fails
                for kind in kinds:
                    rows.append(_front_end_failure(seed, kind, exc))
                    print(json.dumps(rows[-1]), flush=True)
                continue
        task = load_run(run_dir).task
        for kind in kinds:
            t0 = time.perf_counter()
            out = execute_demo(run_dir, task, perturb=kind, closed_loop=True, seed=seed)
            run = out["run"]
            row = {
                "seed": seed, "perturb": kind or "none", "success": bool(out["check"].success and run["ok"]),
                "message": run["message"], "deviations": run["deviations_detected"], "backtracks": run["backtracks"],
                "realignments": run["realignments"], "latency_frames": run["detection_latency_frames_max"],
                "logged_recovery": _logged_recovery(run["events"]), "perturbations": out["perturbations"],
                "spout_to_plant_axis_m": out["check"].horizontal_m, "wall_s": round(time.perf_counter() - t0, 1),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {"seeds": args.seeds}
    for kind in (k or "none" for k in kinds):
        sel = [r for r in rows if r["perturb"] == kind]
        summary[kind] = {
            "runs": len(sel),
            "successes": sum(r["success"] for r in sel),
            "logged_detection_recovery_resume": sum(r["logged_recovery"] for r in sel),
            "recoveries": sum(r["backtracks"] + r["realignments"] for r in sel),
            "max_latency_frames": max((r["latency_frames"] for r in sel if r["latency_frames"] is not None), default=None),
        }
    if "none" in summary:
        summary["spurious_recoveries"] = summary["none"]["recoveries"]
    print(json.dumps(summary), flush=True)
    return summary


if __name__ == "__main__":
    main()
