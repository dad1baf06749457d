"""``rigvid imitate | demo``: the imitation front end in a run folder, and a simulated task end to end.

``rigvid imitate "COMMAND" --scene pour|SCENE_DIR [--out RUN_DIR] [--seed N] [adapter options]``
runs every stage (video, filter, mask, depth, track, grasp, plan; skills/pipeline.py, the
adapters of skills/adapters.py) and writes their artifacts; ``rigvid imitate --from-stage
STAGE RUN_DIR`` re-runs from STAGE on the artifacts already there, with the recorded adapters. ``rigvid demo --task T --robot R`` runs imitate on a simulated task's scene, executes the
plan on the simulated robot in the same scene (lockstep, the object physically grasped and
carried), checks the task's success and saves an image strip of the run (skills/demo.py). Stage progress goes to stderr.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from rigvid.drivers.errors import RigvidError



def register(sub) -> None:
    p = sub.add_parser(
        "imitate",
        help="run the imitation front end (video -> plan) into a run folder",
        description="Run the stages video, filter, mask, depth, track, grasp, plan on a scene (the simulated pour scene, "
        "or an RGB-D scene folder: docs/formats.md) and write every artifact into RUN_DIR; or re-run from one stage on "
        "an existing run folder with --from-stage STAGE RUN_DIR (with the adapters recorded in its task.json). Every "
        "stage defaults to what runs offline on a CPU.",
    )
    p.add_argument("target", metavar="COMMAND_OR_RUN_DIR", help='the task command (e.g. "pour water on the plant"), '
                   "or with --from-stage the run folder")
    p.add_argument("--scene", default="pour", help="a simulated task (default pour; rigvid tasks) or an RGB-D scene "
                   "folder")
    p.add_argument("--out", type=Path, help="run folder (default: rigvid-runs/<scene>-<UTC time>)")
    p.add_argument("--seed", type=int, default=0, help="demonstration seed, and the seed of the random fits (default 0)")
    p.add_argument("--from-stage", metavar="STAGE", help="re-run from STAGE on the run folder COMMAND_OR_RUN_DIR")
    p.add_argument("--to-stage", metavar="STAGE", default="plan", help="stop after STAGE (default: plan)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    _add_adapter_arguments(p)
    p.set_defaults(func=imitate_command)

    d = sub.add_parser(
        "demo",
        help="a task end to end on a simulated robot (default: pour on sim-xarm7; offline, CPU)",
        description="Simulated demonstration -> filter -> mask -> depth -> CPU tracker -> grasp -> plan -> execution on "
        "the simulated robot in the same MuJoCo scene -> the task's success check -> summary and image strip. "
        "Tasks and their robots: rigvid tasks.",
    )
    d.add_argument("--task", default="pour", help="the task (default pour; rigvid tasks lists them)")
    d.add_argument("--robot", help="the simulated robot (default: the task's first, e.g. sim-xarm7)")
    d.add_argument("--seed", type=int, default=0, help="demonstration seed (default 0)")
    d.add_argument("--out", type=Path, help="run folder (default: rigvid-runs/demo-<task>-<UTC time>)")
    d.add_argument("--perturb", choices=("push", "twist"), help="perturb the execution part-way through the task: push "
                   "shoves the arm, twist turns the object in the grasp (the closed loop detects and recovers)")
    d.add_argument("--open-loop", action="store_true", help="execute without live tracking (no deviation detection or recovery)")
    d.add_argument("--json", action="store_true", help="print one JSON object")
    d.set_defaults(func=demo_command)


def _default_dir(prefix: str) -> Path:
    return Path("rigvid-runs") / f"{prefix}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"


def _stage_printer(t0: float):
    def on_stage(name: str, event: str) -> None:
        if event == "start":
            print(f"[{time.perf_counter() - t0:6.1f} s] {name} ...", file=sys.stderr, flush=True)

    return on_stage


def _progress(frame: int, frames: int) -> None:
    if frame % 30 == 0 or frame == frames:
        print(f"           track {frame}/{frames} frames", file=sys.stderr, flush=True)


def _box(text: str) -> tuple[float, float, float, float]:
    import argparse

    parts = text.split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X0,Y0,X1,Y1 in pixels")
    return values  # type: ignore[return-value]


#: Adapter options (argparse dests); None when not given, so the scene's defaults apply.
ADAPTER_OPTIONS = (
    "video", "video_source", "judge", "vlm_model", "vlm_base_url", "max_attempts", "mask", "box", "segmenter",
    "object", "gdino_model", "sam2_checkpoint", "sam2_config", "video_depth", "depth_model", "depth_space",
    "depth_fit", "rolling_depth_checkpoint", "tracker", "mesh", "mesh_units", "grasp", "anygrasp_checkpoint",
    "calib", "robot", "safety",
)


def _add_adapter_arguments(p) -> None:
    """The adapter of each stage (skills/adapters.py); defaults: offline on a CPU."""
    from rigvid.skills import adapters as a

    g = p.add_argument_group("video", "default: the simulated demonstration (pour) or --video FILE (scene folder)")
    g.add_argument("--video", action="append", metavar="FILE", help="a video of the task in this scene (mp4, gif, "
                   "frame folder); repeat for several attempts, which the filter replays in turn")
    g.add_argument("--video-source", choices=a.VIDEO_SOURCES, help="kling: generate from the scene image "
                   "(KLING_ACCESS_KEY, KLING_SECRET_KEY)")
    g = p.add_argument_group("filter", "default: pass-through; regenerations (up to --max-attempts) need a source that can")
    g.add_argument("--judge", choices=a.JUDGES, help="openai: an OpenAI-compatible VLM (OPENAI_API_KEY, OPENAI_BASE_URL)")
    g.add_argument("--vlm-model", help="VLM model for the judge and the object namer (default gpt-4o)")
    g.add_argument("--vlm-base-url", help="OpenAI-compatible base URL, e.g. a local server's http://127.0.0.1:8000/v1")
    g.add_argument("--max-attempts", type=int, help="videos tried by the filter (default 5, the paper's)")
    g = p.add_argument_group("mask", "default: the simulator's mask (pour) or the scene's mask.png")
    g.add_argument("--mask", type=Path, help="active-object mask image of frame 0 (white = object)")
    g.add_argument("--box", type=_box, metavar="X0,Y0,X1,Y1", help="active-object box in pixels (filled, or segmented "
                   "by SAM-2 with --segmenter gdino-sam2)")
    g.add_argument("--segmenter", choices=("gdino-sam2",), help="VLM naming + Grounding DINO + SAM-2 (needs the models)")
    g.add_argument("--object", help="name the active object yourself (skips the VLM namer)")
    g.add_argument("--gdino-model", help="Grounding DINO weights: a local directory or a cached Hugging Face id")
    g.add_argument("--sam2-checkpoint", type=Path, help="SAM-2 checkpoint file (.pt)")
    g.add_argument("--sam2-config", help="SAM-2 config name (default: sam2.1 hiera tiny)")
    g = p.add_argument_group("depth", "default: distorted sim depth (pour) or --video-depth FILE (scene folder)")
    g.add_argument("--video-depth", type=Path, metavar="FILE", help="your monocular depth of the video's frames "
                   "(npz, docs/formats.md)")
    g.add_argument("--depth-model", choices=a.DEPTH_MODELS, help="rolling-depth: RollingDepth (needs the model)")
    g.add_argument("--rolling-depth-checkpoint", type=Path, help="RollingDepth weights directory")
    g.add_argument("--depth-space", choices=a.DEPTH_SPACES, help="what the prediction is: depth (default) or inverse")
    g.add_argument("--depth-fit", choices=a.DEPTH_FITS, help="static: per frame over the static scene (default); "
                   "object: the paper's one fit over the object")
    g = p.add_argument_group("track", "default: the CPU ICP tracker")
    g.add_argument("--tracker", choices=a.TRACKERS, help="foundationpose: needs the model (GPU)")
    g.add_argument("--mesh", type=Path, help="the object's mesh (default: the scene's mesh.obj/.ply/.stl)")
    g.add_argument("--mesh-units", choices=tuple(a.MESH_UNITS), help="units of --mesh (default m)")
    g = p.add_argument_group("grasp", "default: the CPU antipodal sampler")
    g.add_argument("--grasp", choices=a.GRASPS, help="anygrasp: needs the licensed SDK")
    g.add_argument("--anygrasp-checkpoint", type=Path, help="AnyGrasp checkpoint (checkpoint_detection.tar)")
    g = p.add_argument_group("plan", "default: the simulated scene's robot and camera, or the scene's calib.yaml")
    g.add_argument("--calib", type=Path, help="calibration file with T_base_cam (rigvid calibrate handeye)")
    g.add_argument("--robot", help=f"robot model or registered robot (default {a.DEFAULT_ROBOT})")
    g.add_argument("--safety", type=Path, help="safety configuration (default: the robot's shipped one)")


def _imitate(args, run_dir: Path | None, t0: float) -> tuple[Path, dict]:
    from rigvid.skills.adapters import choices_from_options
    from rigvid.skills.pipeline import load_run, new_run, run_stages
    from rigvid.skills.scene import open_scene

    opts = {k: getattr(args, k, None) for k in ADAPTER_OPTIONS}
    last = getattr(args, "to_stage", None) or "plan"
    if args.from_stage:
        given = sorted("--" + k.replace("_", "-") for k, v in opts.items() if v is not None)
        if given:
            raise RigvidError(f"{', '.join(given)}: the adapters are fixed when a run is created (task.json); "
                              "start a new run to change them")
        ctx = load_run(Path(args.target))
        return ctx.run_dir, run_stages(ctx, first=args.from_stage, last=last, on_stage=_stage_printer(t0),
                                       progress=_progress)
    folder = run_dir or _default_dir(Path(args.scene).name)
    scene = open_scene(args.scene, folder, args.seed, args.robot)
    has_mask = (not scene.simulated) and scene.frame0().mask is not None
    choices = choices_from_options(opts, scene.simulated, has_mask)
    ctx = new_run(folder, args.target, scene, args.seed, choices, last=last)
    return ctx.run_dir, run_stages(ctx, last=last, on_stage=_stage_printer(t0), progress=_progress)


def imitate_command(args) -> int:
    t0 = time.perf_counter()
    run_dir, stages = _imitate(args, args.out, t0)
    result = {"run_dir": str(run_dir), "stages": stages, "duration_s": round(time.perf_counter() - t0, 2)}
    if args.json:
        print(json.dumps(result, default=float))
    else:
        for name, s in stages.items():
            print(f"{name:7s} {s['seconds']:6.1f} s")
        print(f"artifacts in {run_dir}")
    return 0


def demo_command(args) -> int:
    from rigvid.skills.demo import run_demo

    t0 = time.perf_counter()
    run_dir = args.out or _default_dir(f"demo-{args.task}")
    summary = run_demo(run_dir, args.task, args.robot, args.seed, perturb=args.perturb, closed_loop=not args.open_loop,
                       on_stage=_stage_printer(t0), progress=_progress)
    if args.json:
        print(json.dumps(summary, default=float))
        return 0 if summary["success"] else 1
    verdict = "SUCCESS" if summary["success"] else f"FAILURE at {summary['failed_stage']}"
    print(f"{verdict}: {summary['message']}")
    if "tracker_hz" in summary:
        print(f"tracker {summary['tracker_hz']} Hz, rollout error {summary['rollout_trans_err_mm']} mm / "
              f"{summary['rollout_rot_err_deg']} deg RMS vs sim truth; depth "
              f"{summary['depth_rel_err_on_object'] * 100:.2f} % on the object")
    print(f"{summary['duration_s']} s; run folder {run_dir}" + (f"; strip {summary['strip']}" if "strip" in summary else ""))
    if not summary["success"]:
        raise RigvidError(f"the demo did not succeed (see {Path(run_dir) / 'summary.json'})")
    return 0
