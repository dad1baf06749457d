"""The imitation front end as stages with artifacts in a run folder.

Stages, in order (each reads only the artifacts of earlier stages, so any stage can be
re-run alone with :func:`run_stages` ``(run_dir, first=NAME)``). The scene is a
:class:`~rigvid.skills.scene.SceneSource` (a simulated task's scene, or an RGB-D scene
folder) and every stage's adapter a recorded choice (:mod:`rigvid.skills.adapters`):

==========  ==========================================================================
``video``   video.mp4 (+ .json sidecar), frames.npz (at the scene image's size),
            provenance.json; the simulated scene also writes ground_truth.npz (sim
            truth: T_cam_obj, depth, active-object masks, K, T_world_cam; it is the scene's
            "sensor" frame 0 and the error reference)
``filter``  verdicts.json (pass-through judge by default: offline); with a VLM judge and a
            source that can regenerate (Kling, several video files), up to 5 attempts
``mask``    mask.png, mask.json: the active object in frame 0 (sim segmentation, the
            scene's mask.png, a user mask or box, or VLM + Grounding DINO + SAM-2)
``depth``   depth.npz: the relative prediction (sim: ``distort_depth`` of the rendered
            depth; else the user's npz or RollingDepth; float16) and its metric
            alignment to the real first frame (uint16 mm, as a sensor stores depth);
            depth.json: diagnostics
``track``   rollout.json (IcpTracker, or FoundationPose, registered on frame 0 from the
            mask), track.json (tracker rate; errors against the truth when it is known)
``grasp``   grasp.json: a grasp on frame 0 (sensor depth + mask) as T_obj_ee;
            grasp_alternatives.json: the other candidates
``plan``    calib.yaml (the scene's T_base_cam, or --calib) and plan.json
            (``build_plan``): the first grasp (grasp.json, then the alternatives; each
            also with the jaws turned 180 deg) and speed factor whose plan passes the IK
            dry run (from the arm's first start configuration, else, for a 7-joint
            arm, from one swivelled along the null space)
==========  ==========================================================================

Grasp choice with task knowledge (the pour can, :meth:`SceneSource.grasp_hint`):
candidates whose grasp centre lies in the can's handle region (object frame, through the
tracker's frame-0 pose) are kept, and of those the most top-down approach wins (then the
highest score); the table plane comes from around the whole can: a handle grasp from above
holds the can through the tilt and keeps the wrist clear of the body. If the sampler finds
none there, the model's nominal handle grasp is used and grasp.json says so. Without task
knowledge (a scene folder) the sampler's (or AnyGrasp's) best grasps on the whole mask are
used in score order.
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from scipy import ndimage

from rigvid.drivers.errors import RigvidError, ValidationError
from rigvid.drivers.frames import invert, make_T, pose_error
from rigvid.skills.adapters import Choices, check_choices, default_choices
from rigvid.skills.rgbd import m_to_mm_u16, mm_u16_to_m
from rigvid.skills.scene import SceneSource, open_scene

STAGES = ("video", "filter", "mask", "depth", "track", "grasp", "plan")
#: Pixels per frame in the depth alignment fit (two unknowns; more only costs time).
DEPTH_FIT_POINTS = 4000
#: Speed factors tried in turn by the plan stage (fractions of the fastest allowed timing).
PLAN_SPEED_FACTORS = (1.0, 0.6)
#: A parallel-jaw grasp turned 180 deg about its approach (the grasp frame's z axis) holds the same
#: way; the plan stage tries it when the sampled orientation cannot be followed (another wrist configuration).
JAW_FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])
#: Relative difference of aspect ratios (width / height) up to which a video is resized to the scene image.
ASPECT_TOLERANCE = 0.01


class StageError(RigvidError):
    """A stage cannot run (missing artifact, unknown stage, ...)."""


@dataclass(frozen=True)
class RunContext:
    """What every stage knows (from task.json): the run folder, the command, the scene and the adapters."""

    run_dir: Path
    command: str
    seed: int
    scene: SceneSource
    choices: Choices

    @property
    def task(self):
        """The simulated scene's task (``SimTask``: the demo executes and checks it)."""
        if not self.scene.simulated:
            raise StageError(f"{self.scene.spec} is a scene folder, not a simulated task")
        return self.scene.task

    def path(self, name: str) -> Path:
        return self.run_dir / name

    def need(self, name: str) -> Path:
        p = self.path(name)
        if not p.exists():
            raise StageError(f"{p}: missing; run the earlier stages first")
        return p


def new_run(run_dir: Path, command: str, scene: str | SceneSource = "pour", seed: int = 0, choices: Choices | None = None,
            last: str = "plan", robot: str | None = None) -> RunContext:
    """Create the run folder and its task.json; the choices are checked for the stages up to ``last``.

    ``scene``: a simulated task's name (on ``robot``, default the task's), a scene folder's path,
    or a source already opened for ``run_dir``.
    """
    run_dir = Path(run_dir)
    source = open_scene(scene, run_dir, seed, robot) if isinstance(scene, str) else scene
    if choices is None:
        choices = default_choices(source.simulated, source.frame0().mask is not None if not source.simulated else False)
    if last not in STAGES:
        raise StageError(f"unknown stage {last!r}; stages: {', '.join(STAGES)}")
    check_choices(choices, source, STAGES[: STAGES.index(last) + 1])
    run_dir.mkdir(parents=True, exist_ok=True)
    doc = {"scene": source.spec, "seed": seed, "command": command, "adapters": choices.to_dict()}
    if source.simulated:
        doc["robot"] = source.task.robot
    (run_dir / "task.json").write_text(json.dumps(doc, indent=2))
    return RunContext(run_dir, command, seed, source, choices)


def load_run(run_dir: Path) -> RunContext:
    """The context of an existing run folder (the adapters recorded at its creation)."""
    run_dir = Path(run_dir)
    p = run_dir / "task.json"
    if not p.is_file():
        raise StageError(f"{run_dir}: not a run folder (no task.json)")
    doc = json.loads(p.read_text())
    scene = open_scene(doc.get("scene", "pour"), run_dir, int(doc["seed"]), doc.get("robot"))
    if "adapters" in doc:
        choices = Choices.from_dict(doc["adapters"])
    else:  # a run folder written before adapters were recorded: the sim defaults and its user mask
        choices = default_choices(True)
        if doc.get("user_mask"):
            choices = dataclasses.replace(choices, mask=dataclasses.replace(choices.mask, source="file", file=doc["user_mask"]))
    return RunContext(run_dir, doc.get("command", ""), int(doc["seed"]), scene, choices)


def _write_json(path: Path, doc: dict) -> Path:
    path.write_text(json.dumps(doc, indent=2, default=float))
    return path


# --------------------------------------------------------------------------- stages


def stage_video(ctx: RunContext) -> dict:
    """The video: the simulated demonstration (with the sim truth), a file, or a Kling generation."""
    if ctx.choices.video.source == "simulated":
        return _film_simulated(ctx)
    from rigvid.skills.adapters import video_source

    video = video_source(ctx.choices.video, ctx.path("generations")).generate(ctx.scene.image(), ctx.command, attempt=1)
    return _store_video(ctx, video)


def _film_simulated(ctx: RunContext) -> dict:
    """Film the simulated demonstration; write the video, its frames and the sim ground truth."""
    from rigvid.skills.sim_demo import SimulatedDemonstration
    from rigvid.skills.video import write_video

    source = SimulatedDemonstration(ctx.task)
    video = source.generate(np.zeros((1, 1, 3), np.uint8), ctx.task.command, attempt=1)
    rec = source.recording
    write_video(video, ctx.path("video.mp4"))
    np.savez_compressed(ctx.path("frames.npz"), rgb=rec.rgb, fps=rec.fps)
    np.savez_compressed(ctx.path("ground_truth.npz"), T_cam_obj=rec.T_cam_obj, depth_m=rec.depth_m, masks=rec.masks,
                        K=rec.K, T_world_cam=rec.T_world_cam)
    _write_json(ctx.path("provenance.json"), {"simulated": True, "label": video.label(), "source": dict(video.source),
                                              "note": "SIMULATED demonstration: not a generated or real video"})
    return {"frames": video.n_frames, "fps": video.fps, "simulated": True}


def _store_video(ctx: RunContext, video) -> dict:
    """Write a loaded or generated video at the scene image's size: video.mp4, frames.npz, provenance.json."""
    from rigvid.skills.video import write_video

    video = _fit_to_scene(video, ctx.scene.image().shape[:2])
    write_video(video, ctx.path("video.mp4"))
    np.savez_compressed(ctx.path("frames.npz"), rgb=video.frames, fps=video.fps)
    note = "SIMULATED video" if video.simulated else "generated or recorded video"
    _write_json(ctx.path("provenance.json"), {"simulated": video.simulated, "label": video.label(),
                                              "source": dict(video.source), "note": note})
    return {"frames": video.n_frames, "fps": video.fps, "simulated": video.simulated, "label": video.label()}


def _fit_to_scene(video, shape_hw: tuple[int, int]):
    """The video resized to the scene image (the intrinsics are the scene's); refused for another aspect ratio."""
    import cv2

    from rigvid.skills.video import Video

    H, W = shape_hw
    if (video.height, video.width) == (H, W):
        return video
    if abs((video.width / video.height) / (W / H) - 1.0) > ASPECT_TOLERANCE:
        raise StageError(f"the video is {video.width}x{video.height} but the scene image is {W}x{H} (another aspect "
                         "ratio): the scene's intrinsics would not hold; crop the video to the scene's view")
    frames = np.stack([cv2.resize(f, (W, H), interpolation=cv2.INTER_AREA) for f in video.frames])
    source = {**video.source, "resized_from": [video.width, video.height]}
    return Video(frames=frames, fps=video.fps, source=source, simulated=video.simulated)


def _video(ctx: RunContext):
    from rigvid.skills.video import Video

    with np.load(ctx.need("frames.npz")) as f:
        frames, fps = f["rgb"], float(f["fps"])
    simulated = bool(json.loads(ctx.need("provenance.json").read_text()).get("simulated", True))
    return Video(frames=frames, fps=fps, source={"loader": "frames.npz"}, simulated=simulated)


def stage_filter(ctx: RunContext, judge=None) -> dict:
    """Judge the video; on No regenerate (up to max_attempts) when the source can; write verdicts.json.

    Attempt 1 is the stored video; a later attempt that is kept replaces the video artifacts.
    """
    from rigvid.skills.adapters import can_regenerate, video_judge, video_source
    from rigvid.skills.vlm_filter import generate_filtered

    video = _video(ctx)
    choice = ctx.choices.video
    regenerate = video_source(choice, ctx.path("generations")) if can_regenerate(choice) else None

    class _StoredFirst:
        def generate(self, image_rgb, command, attempt):
            return video if attempt == 1 else regenerate.generate(image_rgb, command, attempt)

    judge = judge or video_judge(ctx.choices.filter)
    attempts = ctx.choices.filter.max_attempts if regenerate is not None else 1
    image = video.frames[0] if ctx.scene.simulated else ctx.scene.image()
    command = ctx.task.command if ctx.scene.simulated else ctx.command
    result = generate_filtered(_StoredFirst(), judge, image, command, max_attempts=attempts)
    if result.attempt > 1:
        _store_video(ctx, result.video)
    _write_json(ctx.path("verdicts.json"), result.to_dict())
    return {"passed": result.passed, "summary": result.summary()}


def stage_mask(ctx: RunContext) -> dict:
    """The active object's mask in frame 0: the sim segmentation, the scene's mask.png, a user mask or box, or the models."""
    import cv2

    from rigvid.skills.adapters import object_finder

    finder = object_finder(ctx.choices.mask, ctx.scene, ctx.choices.filter)
    if finder is None:
        mask = ctx.scene.frame0().mask
        doc = {"source": "simulator segmentation (ground truth)", "object": ctx.task.active}
    else:
        found = finder.find(ctx.scene.image(), ctx.command)  # checks the size against the scene image
        mask = found.mask
        prov = dict(found.provenance)
        doc = {"source": prov.get("source") or prov.get("method"), **found.to_dict()}
        doc["object"] = ctx.task.active if ctx.scene.simulated else found.name
    if not mask.any():
        raise StageError("the active-object mask is empty")
    cv2.imwrite(str(ctx.path("mask.png")), mask.astype(np.uint8) * 255)
    _write_json(ctx.path("mask.json"), {**doc, "pixels": int(mask.sum())})
    return {"pixels": int(mask.sum()), "source": doc["source"]}


def _mask(ctx: RunContext) -> np.ndarray:
    import cv2

    return cv2.imread(str(ctx.need("mask.png")), cv2.IMREAD_GRAYSCALE) > 127


def _predict_depth(ctx: RunContext, rng: np.random.Generator, n_frames: int, shape_hw: tuple[int, int]):
    """(relative depth (N, H, W), its fit space, description) from the chosen depth model."""
    d = ctx.choices.depth
    if d.model == "simulated":
        from rigvid.skills.depth_align import distort_depth

        pred, params = distort_depth(ctx.scene.truth(with_depth=True).depth_m, rng)
        return pred, "depth", {
            "model": "distort_depth (scale/shift, 1 % / 5 mm flicker, 2 mm noise) of the rendered depth: monocular-like, SIMULATED",
            "true_scale": params.scale, "true_shift": params.shift}
    if d.model == "file":
        from rigvid.skills.depth_file import read_video_depth

        pred, space = read_video_depth(d.file, n_frames, shape_hw, d.space)
        return pred, space, {"model": f"user's monocular video depth {d.file}"}
    from rigvid.skills.adapters import depth_estimator
    from rigvid.skills.rolling_depth import fit_space

    rel = depth_estimator(d).estimate(_video(ctx).frames)
    return rel.depth, d.space or fit_space(rel.kind), {"model": f"RollingDepth {d.checkpoint}"}


def stage_depth(ctx: RunContext) -> dict:
    """The video's relative depth made metric per frame against the scene's real first-frame depth."""
    from rigvid.skills.depth_align import align_robust

    mask = _mask(ctx)
    with np.load(ctx.need("frames.npz")) as f:
        n, h, w = f["rgb"].shape[:3]
    rng = np.random.default_rng(1000 + ctx.seed)
    pred, space, info = _predict_depth(ctx, rng, n, (h, w))
    real0 = ctx.scene.frame0().depth_m  # the RGB-D sensor's first frame
    if real0.shape != pred.shape[1:]:
        raise StageError(f"the scene's depth is {real0.shape[1]}x{real0.shape[0]}, the video {w}x{h}")
    if ctx.choices.depth.fit == "object":
        region = ndimage.binary_erosion(mask, iterations=2) & (real0 > 0)
        fit = align_robust(pred[0], real0, region, rng, space=space, max_points=DEPTH_FIT_POINTS)
        fits = [fit] * len(pred)
        how = f"one RANSAC fit of frame 0 over the eroded object mask ({space} space), applied to every frame"
    else:
        static = ~ndimage.binary_dilation(mask, iterations=15) & (real0 > 0)
        fits = [align_robust(pred[k], real0, static, rng, space=space, max_points=DEPTH_FIT_POINTS) for k in range(len(pred))]
        how = f"per-frame RANSAC fit to the real first frame over the static scene ({DEPTH_FIT_POINTS} random pixels)"
        how += "" if space == "depth" else f", {space} space"
    aligned = np.stack([f.apply(pred[k]) for k, f in enumerate(fits)])
    np.savez(ctx.path("depth.npz"), pred=pred.astype(np.float16), aligned_mm=m_to_mm_u16(aligned),
             real0_m=real0.astype(np.float32))
    diag = {"model": info.pop("model"), "alignment": how, **info, **_depth_errors(ctx, mask, real0, aligned),
            "fits": [{"scale": f.scale, "shift": f.shift, "inliers": f.inlier_fraction, "rms_m": f.residual_rms_m}
                     for f in fits[:3]]}
    _write_json(ctx.path("depth.json"), diag)
    keys = ("object_rel_err_median", "object_rel_err_max", "object_rel_err_frame0")
    return {k: diag[k] for k in keys if k in diag} or {"fit_rms_m_frame0": fits[0].residual_rms_m}


def _depth_errors(ctx: RunContext, mask: np.ndarray, real0: np.ndarray, aligned: np.ndarray) -> dict:
    """Relative depth error on the object: frame 0 against the real depth; every frame against the truth if known."""
    obj = mask & (real0 > 0)
    out = {"object_rel_err_frame0": float(np.median(np.abs(aligned[0][obj] - real0[obj]) / real0[obj]))}
    truth = ctx.scene.truth(with_depth=True)
    if truth is None or truth.depth_m is None or truth.masks is None or len(truth.depth_m) != len(aligned):
        return out
    rels = []
    for k in range(len(aligned)):
        m = truth.masks[k] & (truth.depth_m[k] > 0) & (aligned[k] > 0)
        if m.any():
            rels.append(float(np.median(np.abs(aligned[k][m] - truth.depth_m[k][m]) / truth.depth_m[k][m])))
    if rels:
        out.update(object_rel_err_median=float(np.median(rels)), object_rel_err_max=float(np.max(rels)))
    return out


def _object_mesh(ctx: RunContext):
    """The tracked object's mesh: --mesh FILE, else the scene's; StageError when there is none."""
    from rigvid.skills.adapters import mesh_scale
    from rigvid.skills.scene import load_mesh

    t = ctx.choices.track
    mesh = load_mesh(t.mesh, mesh_scale(t)) if t.mesh else ctx.scene.mesh()
    if mesh is None:
        raise StageError(f"track: the tracker needs the object's mesh (metres): put mesh.obj, mesh.ply or mesh.stl into "
                         f"{ctx.scene.spec} or give --mesh FILE")
    return mesh


def stage_track(ctx: RunContext, progress: Callable[[int, int], None] | None = None) -> dict:
    """The pose tracker on the aligned depth: register on frame 0 from the mask, track the rest; rollout.json."""
    from rigvid.runtime.trajectory.rollout import CameraIntrinsics, ObjectInfo, PoseRollout, write_rollout
    from rigvid.skills.adapters import pose_tracker

    mask = _mask(ctx)
    video = _video(ctx)
    with np.load(ctx.need("depth.npz")) as d:
        depth = mm_u16_to_m(d["aligned_mm"])
    K = ctx.scene.intrinsics()
    t = ctx.choices.track
    mesh_file = Path(t.mesh) if t.mesh else ctx.scene.mesh_file(ctx.run_dir)
    tracker = pose_tracker(t, _object_mesh(ctx) if t.tracker == "icp" else None, mesh_file, ctx.seed,
                           ctx.path("foundationpose"))
    t0 = time.perf_counter()
    first = tracker.register(video.frames[0], depth[0], mask, K)
    t_reg = time.perf_counter() - t0
    if not first.ok:
        raise StageError(f"tracker registration failed: {first.reason}")
    poses, scores, valid = [first.T_cam_obj], [first.score], [True]
    t1 = time.perf_counter()
    n = len(depth)
    for k in range(1, n):
        r = tracker.track(video.frames[k], depth[k], K)
        poses.append(r.T_cam_obj if r.ok else poses[-1])
        scores.append(r.score)
        valid.append(r.ok)
        if progress is not None:
            progress(k + 1, n)
    hz = (n - 1) / max(time.perf_counter() - t1, 1e-9)
    poses = np.array(poses)
    h, w = depth.shape[1:]
    names = {"icp": "IcpTracker (CPU ICP on aligned monocular-like depth)", "foundationpose": "FoundationPose"}
    rollout = PoseRollout(
        T_cam_obj=poses, fps=video.fps, valid=np.array(valid), score=np.array(scores),
        camera=CameraIntrinsics(K=K, width=w, height=h), object_info=ObjectInfo(name=_object_name(ctx)),
        provenance={"video": "SIMULATED demonstration" if ctx.scene.simulated else video.label(),
                    "tracker": names[t.tracker]},
    )
    write_rollout(rollout, ctx.path("rollout.json"))
    summary = {"frames": n, "valid_frames": int(np.sum(valid)), "tracker_hz": float(hz), "register_s": float(t_reg),
               **_pose_errors(ctx, poses)}
    _write_json(ctx.path("track.json"), summary)
    return summary


def _object_name(ctx: RunContext) -> str:
    if ctx.scene.simulated:
        return ctx.task.active
    doc = json.loads(ctx.need("mask.json").read_text())
    return str(doc.get("object") or "object")


def _pose_errors(ctx: RunContext, poses: np.ndarray) -> dict:
    """Rollout errors against the known poses (the sim's, or a folder's truth.npz); empty when unknown."""
    truth = ctx.scene.truth()
    if truth is None or len(truth.T_cam_obj) != len(poses):
        return {}
    errs = np.array([pose_error(truth.T_cam_obj[k], poses[k]) for k in range(len(poses))])
    return {
        "trans_err_mm_rms": float(np.sqrt(np.mean(errs[:, 0] ** 2)) * 1e3), "trans_err_mm_max": float(errs[:, 0].max() * 1e3),
        "rot_err_deg_rms": float(np.degrees(np.sqrt(np.mean(errs[:, 1] ** 2)))), "rot_err_deg_max": float(np.degrees(errs[:, 1].max())),
    }


def stage_grasp(ctx: RunContext) -> dict:
    """A grasp on frame 0 (sensor depth + mask) as T_obj_ee (the robot's TCP in the object frame).

    With the scene's task knowledge (the pour can's handle) the grasps are restricted to its
    region, with the model's nominal grasp as the fallback; otherwise the best on the whole mask.
    """
    from rigvid.runtime.trajectory.grasp import Grasp, write_grasp
    from rigvid.runtime.trajectory.rollout import read_rollout
    from rigvid.skills.frame0_grasp import frame0_grasps, hinted_grasps

    mask = _mask(ctx)
    rollout = read_rollout(ctx.need("rollout.json"))
    frame = ctx.scene.frame0()
    depth0, K = frame.depth_m, frame.K
    T_cam_obj0 = rollout.T_cam_obj[0]
    T_tcp_grasp = _robot(ctx).gripper.T_tcp_grasp  # the sampler's grasp frame on this robot's TCP
    to_tcp = invert(T_tcp_grasp)
    hint = ctx.scene.grasp_hint()
    if hint is not None:
        sampled, info = hinted_grasps(hint, T_cam_obj0, depth0, mask, K, ctx.seed)
        ranked = [invert(T_cam_obj0) @ T @ to_tcp for T in sampled]
        nominal = hint.T_obj_nominal @ make_T(T_tcp_grasp[:3, :3].T)  # tool z approach, y closing -> the TCP's axes
        if ranked:
            source = f"CPU antipodal sampler on frame 0, {hint.name} region, most top-down"
        else:
            ranked = [nominal]
            source = f"FALLBACK: the object model's nominal {hint.name} grasp (sampler found none on the {hint.name})"
        alternatives = ranked[1:] + ([nominal] if sampled else [])
        note = f"the last is the model's nominal {hint.name} grasp"
    else:
        cands, info = frame0_grasps(ctx.choices.grasp, ctx.scene.image(), depth0, mask, K, ctx.seed)
        if not cands:
            raise StageError(f"grasp: {info['sampler']} found no grasp on the masked object; check the mask and the "
                             "depth around it (grasp_sampler's GraspConfig), or try --grasp anygrasp")
        ranked = [invert(T_cam_obj0) @ c.T_cam_ee @ to_tcp for c in cands]
        source = f"{info['sampler']} on frame 0 within the mask, best score"
        info.update(score=cands[0].score, approach_cos=cands[0].approach_cos, width_m=cands[0].width_m)
        alternatives = ranked[1:]
        note = "best score first"
    grasp = Grasp(T_obj_ee=ranked[0], approach_m=0.10, metadata={"source": source, **info})
    write_grasp(ctx.path("grasp.json"), grasp)
    _write_json(ctx.path("grasp_alternatives.json"), {
        "note": "T_obj_ee of the other grasps, in order; the plan stage tries them when grasp.json cannot be "
                f"followed; {note}",
        "T_obj_ee": [T.tolist() for T in alternatives]})
    if hint is None:
        return {"source": source, "alternatives": len(alternatives), **info}
    dt, _ = pose_error(nominal, ranked[0])
    return {"source": source, "offset_from_nominal_mm": float(dt * 1e3), "alternatives": len(alternatives), **info}


def _calibration(ctx: RunContext):
    """T_base_cam: --calib FILE, else the scene's; an eye-to-hand calibration is required."""
    from rigvid.calibration.calib_file import read_calibration

    calib = read_calibration(ctx.choices.plan.calib) if ctx.choices.plan.calib else ctx.scene.calibration()
    if calib is None:
        raise StageError(f"plan: needs the camera's pose in the robot base (T_base_cam): put calib.yaml into "
                         f"{ctx.scene.spec} or give --calib FILE (`rigvid calibrate handeye` writes it)")
    if calib.T_base_cam is None:
        raise StageError("plan: the calibration is eye-in-hand (T_ee_cam); imitation needs a camera fixed beside the "
                         "robot (T_base_cam, eye-to-hand), as in the paper")
    return calib


def _robot(ctx: RunContext):
    """The robot description: the simulated scene's, else --robot NAME (default sim-xarm7's)."""
    from rigvid.skills.adapters import DEFAULT_ROBOT

    desc = ctx.scene.robot()
    if desc is not None:
        return desc
    from rigvid.runtime.commands.plan import description_for

    return description_for(ctx.choices.plan.robot or DEFAULT_ROBOT)


def stage_plan(ctx: RunContext) -> dict:
    """calib.yaml (the scene's or the user's T_base_cam), then plan.json by build_plan."""
    from rigvid.calibration.calib_file import write_calibration
    from rigvid.runtime.planner import PlanOptions, build_plan
    from rigvid.runtime.safety_config import load_safety_config
    from rigvid.runtime.trajectory.grasp import read_grasp
    from rigvid.runtime.trajectory.plan import write_plan
    from rigvid.runtime.trajectory.rollout import read_rollout

    calib = _calibration(ctx)
    write_calibration(ctx.path("calib.yaml"), calib)
    T_base_cam = calib.T_base_cam
    rollout = read_rollout(ctx.need("rollout.json"))
    grasp = read_grasp(ctx.need("grasp.json"))
    desc = _robot(ctx)
    safety = load_safety_config(desc, ctx.choices.plan.safety)
    provenance = {"run_dir": str(ctx.run_dir), "scene": ctx.scene.spec, "seed": ctx.seed}
    alt_path = ctx.path("grasp_alternatives.json")
    alternatives = json.loads(alt_path.read_text())["T_obj_ee"] if alt_path.is_file() else []
    release = bool(ctx.scene.simulated and ctx.task.release)  # a placing task lets go at the end
    retreat = getattr(ctx.task, "retreat_m", PlanOptions.retreat_m) if release else PlanOptions.retreat_m
    grasps = [("grasp.json", grasp.T_obj_ee)] + [(f"alternative {i + 1}", np.array(T)) for i, T in enumerate(alternatives)]
    T_tcp_grasp = desc.gripper.T_tcp_grasp if desc.gripper else np.eye(4)
    jaw_flip = T_tcp_grasp @ JAW_FLIP @ invert(T_tcp_grasp)  # about the approach axis, in the TCP frame
    errors = []
    for which, T_obj_ee in grasps:
        for jaws, T_flip in (("as sampled", np.eye(4)), ("turned 180 deg about the tool axis", jaw_flip)):
            for speed in PLAN_SPEED_FACTORS:
                candidate = dataclasses.replace(grasp, T_obj_ee=T_obj_ee @ T_flip)
                try:
                    plan, report = build_plan(rollout, T_base_cam, candidate, desc, safety,
                                              PlanOptions(speed_factor=speed, release=release, retreat_m=retreat),
                                              provenance={**provenance, "grasp": which, "jaws": jaws})
                except ValidationError as exc:
                    errors.append(f"{which}, jaws {jaws}, speed {speed}: {exc}")
                    continue
                write_plan(plan, ctx.path("plan.json"))
                return {"duration_s": plan.duration, "time_scale": report.time_scale, "limited_by": report.limited_by,
                        "grasp": which, "jaws": jaws, "speed_factor": speed, "rejected": errors, "warnings": report.warnings,
                        "robot": desc.name}
    raise StageError("no feasible plan: " + "; ".join(errors))


STAGE_FUNCTIONS: dict[str, Callable[..., dict]] = {
    "video": stage_video, "filter": stage_filter, "mask": stage_mask, "depth": stage_depth,
    "track": stage_track, "grasp": stage_grasp, "plan": stage_plan,
}


def run_stages(ctx: RunContext, first: str = "video", last: str = "plan",
               on_stage: Callable[[str, str], None] | None = None,
               progress: Callable[[int, int], None] | None = None) -> dict:
    """Run stages ``first``..``last`` in order; returns {stage: {"seconds", ...summary}}.

    ``on_stage(name, "start" | "done")`` reports progress (the CLI prints it); ``progress``
    is passed to the long ``track`` stage as (frame, frames).
    """
    for name in (first, last):
        if name not in STAGES:
            raise StageError(f"unknown stage {name!r}; stages: {', '.join(STAGES)}")
    i, j = STAGES.index(first), STAGES.index(last)
    out = {}
    for name in STAGES[i : j + 1]:
        if on_stage is not None:
            on_stage(name, "start")
        t0 = time.perf_counter()
        fn = STAGE_FUNCTIONS[name]
        result = fn(ctx, progress=progress) if name == "track" else fn(ctx)
        result["seconds"] = round(time.perf_counter() - t0, 3)
        out[name] = result
        if on_stage is not None:
            on_stage(name, "done")
    _write_json(ctx.path("stages.json"), {**_read_json(ctx.path("stages.json")), **out})
    return out


def _read_json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}
