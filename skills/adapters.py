"""Which adapter each imitation stage uses: the choices (recorded in task.json) and their factories.

Every stage defaults to what runs offline on a CPU: on the simulated scene the simulated
demonstration, the pass-through filter, the simulator's mask, the monocular-like distorted
depth, the ICP tracker and the antipodal sampler; on a scene folder the user's video file,
the folder's mask.png, the user's monocular depth file, ICP and the sampler. The model
adapters (Kling, an OpenAI-compatible VLM, Grounding DINO + SAM-2, RollingDepth,
FoundationPose, AnyGrasp) are chosen by name and built only when their stage runs;
:func:`check_choices` refuses impossible combinations and missing inputs before any stage
runs (so no video is generated for a run that cannot finish), naming the option to change.

The choices are plain JSON in task.json under ``adapters`` (paths absolute), so
``--from-stage`` re-runs use the same adapters.
"""
from __future__ import annotations

import dataclasses
import importlib.util
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rigvid.drivers.errors import RigvidError, ValidationError

VIDEO_SOURCES = ("simulated", "file", "kling")
JUDGES = ("passthrough", "openai")
MASK_SOURCES = ("simulator", "scene", "file", "box", "gdino-sam2")
DEPTH_MODELS = ("simulated", "file", "rolling-depth")
DEPTH_SPACES = ("depth", "inverse")
#: "static": each frame fitted to the real first frame over the static scene (absorbs flicker);
#: "object": the paper's one fit of frame 0 over the eroded object mask, applied to every frame.
DEPTH_FITS = ("static", "object")
TRACKERS = ("icp", "foundationpose")
GRASPS = ("sampler", "anygrasp")
MESH_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
DEFAULT_ROBOT = "sim-xarm7"


class AdapterError(RigvidError):
    """An adapter cannot be used as chosen (missing input, model not installed, sim-only choice, ...)."""


@dataclass(frozen=True)
class VideoChoice:
    source: str = "simulated"
    files: tuple[str, ...] = ()  # one per attempt (the filter's regenerations replay them in turn)


@dataclass(frozen=True)
class FilterChoice:
    judge: str = "passthrough"
    model: str | None = None
    base_url: str | None = None
    max_attempts: int = 5  # the paper's regenerations, when the video source can regenerate


@dataclass(frozen=True)
class MaskChoice:
    source: str = "simulator"
    file: str | None = None
    box: tuple[float, float, float, float] | None = None
    object_name: str | None = None  # skips the VLM namer of gdino-sam2
    gdino_model: str | None = None
    sam2_checkpoint: str | None = None
    sam2_config: str | None = None


@dataclass(frozen=True)
class DepthChoice:
    model: str = "simulated"
    file: str | None = None
    space: str | None = None  # of the prediction: "depth" (larger = farther) or "inverse"
    fit: str = "static"
    checkpoint: str | None = None


@dataclass(frozen=True)
class TrackChoice:
    tracker: str = "icp"
    mesh: str | None = None
    mesh_units: str = "m"


@dataclass(frozen=True)
class GraspChoice:
    grasp: str = "sampler"
    checkpoint: str | None = None


@dataclass(frozen=True)
class PlanChoice:
    calib: str | None = None
    robot: str | None = None
    safety: str | None = None


@dataclass(frozen=True)
class Choices:
    """The adapter of every stage."""

    video: VideoChoice = field(default_factory=VideoChoice)
    filter: FilterChoice = field(default_factory=FilterChoice)
    mask: MaskChoice = field(default_factory=MaskChoice)
    depth: DepthChoice = field(default_factory=DepthChoice)
    track: TrackChoice = field(default_factory=TrackChoice)
    grasp: GraspChoice = field(default_factory=GraspChoice)
    plan: PlanChoice = field(default_factory=PlanChoice)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> Choices:
        parts = {}
        for f in dataclasses.fields(cls):
            sub = dict(doc.get(f.name) or {})
            for k in ("files", "box"):  # JSON lists back to the tuples of the dataclasses
                if sub.get(k) is not None:
                    sub[k] = tuple(sub[k])
            parts[f.name] = dataclasses.replace(f.default_factory(), **sub)  # type: ignore[misc]
        return cls(**parts)


def default_choices(simulated: bool, scene_has_mask: bool = False) -> Choices:
    """The offline CPU defaults for a simulated scene or a scene folder."""
    if simulated:
        return Choices()
    return Choices(video=VideoChoice(source="file"), mask=MaskChoice(source="scene" if scene_has_mask else "box"),
                   depth=DepthChoice(model="file"))


def _abs(path) -> str | None:
    return str(Path(path).expanduser().resolve()) if path is not None else None


def choices_from_options(opts: dict[str, Any], simulated: bool, scene_has_mask: bool) -> Choices:
    """Choices from the command line's options (None = not given), over the scene's defaults."""
    d = default_choices(simulated, scene_has_mask)
    get = opts.get
    files = tuple(_abs(p) for p in (get("video") or ()))
    video_source = get("video_source") or ("file" if files else d.video.source)
    mask_source = get("segmenter") or ("file" if get("mask") else "box" if get("box") else d.mask.source)
    depth_model = get("depth_model") or ("file" if get("video_depth") else d.depth.model)
    return Choices(
        video=VideoChoice(source=video_source, files=files),
        filter=FilterChoice(judge=get("judge") or d.filter.judge, model=get("vlm_model"), base_url=get("vlm_base_url"),
                            max_attempts=d.filter.max_attempts if get("max_attempts") is None else get("max_attempts")),
        mask=MaskChoice(source=mask_source, file=_abs(get("mask")), box=get("box"), object_name=get("object"),
                        gdino_model=get("gdino_model"), sam2_checkpoint=_abs(get("sam2_checkpoint")),
                        sam2_config=get("sam2_config")),
        depth=DepthChoice(model=depth_model, file=_abs(get("video_depth")), space=get("depth_space"),
                          fit=get("depth_fit") or d.depth.fit, checkpoint=_abs(get("rolling_depth_checkpoint"))),
        track=TrackChoice(tracker=get("tracker") or d.track.tracker, mesh=_abs(get("mesh")),
                          mesh_units=get("mesh_units") or d.track.mesh_units),
        grasp=GraspChoice(grasp=get("grasp") or d.grasp.grasp, checkpoint=_abs(get("anygrasp_checkpoint"))),
        plan=PlanChoice(calib=_abs(get("calib")), robot=get("robot"), safety=_abs(get("safety"))),
    )


# --------------------------------------------------------------------------- checks


#: Python packages each model adapter imports, with the install hint of its module.
def _model_packages() -> dict[str, tuple[tuple[str, ...], str]]:
    from rigvid.skills import anygrasp, foundationpose, grounding_dino, rolling_depth, sam2

    return {
        "gdino-sam2": (("torch", "transformers", "sam2"), f"{grounding_dino.INSTALL_HINT}; {sam2.INSTALL_HINT}"),
        "rolling-depth": (("rollingdepth",), rolling_depth.INSTALL_HINT),
        "foundationpose": (("estimater", "nvdiffrast"), foundationpose.INSTALL_HINT),
        "anygrasp": (("gsnet",), anygrasp.INSTALL_HINT),
    }


def require_model(name: str) -> None:
    """AdapterError with the install hint when a model adapter's packages are not importable."""
    packages, hint = _model_packages()[name]
    missing = [p for p in packages if importlib.util.find_spec(p) is None]
    if missing:
        raise AdapterError(f"{name}: Python package(s) {', '.join(missing)} not installed; {hint}")


def _one_of(value: str, allowed: tuple[str, ...], option: str) -> None:
    if value not in allowed:
        raise ValidationError(f"{option} {value!r}: expected one of {', '.join(allowed)}")


def _need_file(path: str | None, what: str, option: str) -> None:
    if path is None:
        raise AdapterError(f"{what}: give {option}")
    if not Path(path).exists():
        raise AdapterError(f"{option} {path}: no such file")


def check_choices(c: Choices, scene, stages: tuple[str, ...]) -> None:
    """Refuse choices the scene or the installation cannot satisfy, for the stages that will run."""
    for value, allowed, option in (
        (c.video.source, VIDEO_SOURCES, "--video-source"), (c.filter.judge, JUDGES, "--judge"),
        (c.mask.source, MASK_SOURCES, "mask source"), (c.depth.model, DEPTH_MODELS, "--depth-model"),
        (c.depth.fit, DEPTH_FITS, "--depth-fit"), (c.track.tracker, TRACKERS, "--tracker"),
        (c.grasp.grasp, GRASPS, "--grasp"), (c.track.mesh_units, tuple(MESH_UNITS), "--mesh-units"),
    ):
        _one_of(value, allowed, option)
    if isinstance(c.filter.max_attempts, bool) or not isinstance(c.filter.max_attempts, int) or c.filter.max_attempts < 1:
        raise ValidationError(f"--max-attempts {c.filter.max_attempts!r}: expected an integer >= 1")
    if c.depth.space is not None:
        _one_of(c.depth.space, DEPTH_SPACES, "--depth-space")
    sim_only = [(c.video.source == "simulated", "--video-source simulated"),
                (c.mask.source == "simulator", "the simulator's mask"),
                (c.depth.model == "simulated", "--depth-model simulated")]
    for chosen, what in sim_only:
        if chosen and not scene.simulated:
            raise AdapterError(f"{what} exists only for the simulated scene; for {scene.spec} see --help")
    if scene.simulated and c.video.source != "simulated":
        raise AdapterError("the simulated scene films its own demonstration (--video-source simulated); to imitate a "
                           "video file or a Kling generation, export the scene as a folder (rigvid.skills.scene_export)")
    if "video" in stages:
        _check_video(c.video)
    if "filter" in stages and c.filter.judge == "openai":
        _check_openai(c.filter)
    if "mask" in stages:
        _check_mask(c.mask, scene)
    if "depth" in stages:
        _check_depth(c.depth)
    if "track" in stages:
        _check_track(c.track, scene)
    if "grasp" in stages and c.grasp.grasp == "anygrasp":
        require_model("anygrasp")
        _need_file(c.grasp.checkpoint, "--grasp anygrasp needs its checkpoint", "--anygrasp-checkpoint")
    if "plan" in stages:
        _check_plan(c.plan, scene)


def _check_video(v: VideoChoice) -> None:
    if v.source == "file":
        if not v.files:
            raise AdapterError("video: give --video FILE (a generated or recorded video of the task in this scene), "
                               "or --video-source kling")
        for f in v.files:
            _need_file(f, "video", "--video")
    elif v.source == "kling":
        from rigvid.skills.kling import KlingSettings

        KlingSettings.from_env()  # names the missing environment variable


def _check_openai(f: FilterChoice) -> None:
    from rigvid.skills.vlm_filter import OpenAIVideoJudge

    OpenAIVideoJudge(model=f.model, base_url=f.base_url).close()  # checks the URL and the key


def _check_mask(m: MaskChoice, scene) -> None:
    if m.source == "scene" and scene.frame0().mask is None:
        raise AdapterError(f"mask: {scene.spec} has no mask.png; give --mask FILE, --box X0,Y0,X1,Y1 or "
                           "--segmenter gdino-sam2")
    if m.source == "file":
        _need_file(m.file, "mask", "--mask")
    if m.source == "box" and m.box is None:
        raise AdapterError(f"mask: {scene.spec} has no mask.png; give --mask FILE, --box X0,Y0,X1,Y1 or "
                           "--segmenter gdino-sam2")
    if m.source == "gdino-sam2":
        require_model("gdino-sam2")
        _need_file(m.sam2_checkpoint, "--segmenter gdino-sam2 needs a SAM-2 checkpoint", "--sam2-checkpoint")


def _check_depth(d: DepthChoice) -> None:
    if d.model == "file":
        _need_file(d.file, "depth: a real scene needs a monocular depth of the video's frames", "--video-depth FILE "
                   "(npz, docs/formats.md) or --depth-model rolling-depth")
    elif d.model == "rolling-depth":
        require_model("rolling-depth")
        _need_file(d.checkpoint, "--depth-model rolling-depth needs its weights", "--rolling-depth-checkpoint")


def _check_track(t: TrackChoice, scene) -> None:
    if t.mesh is not None:
        _need_file(t.mesh, "mesh", "--mesh")
    elif not scene.simulated and scene.mesh() is None:
        raise AdapterError(f"track: the {t.tracker} tracker needs the object's mesh (metres): put mesh.obj, mesh.ply or "
                           f"mesh.stl into {scene.spec} or give --mesh FILE")
    if t.tracker == "foundationpose":
        require_model("foundationpose")


def _check_plan(p: PlanChoice, scene) -> None:
    if p.calib is not None:
        _need_file(p.calib, "calibration", "--calib")
    elif not scene.simulated and scene.calibration() is None:
        raise AdapterError(f"plan: needs the camera's pose in the robot base (T_base_cam): put calib.yaml into "
                           f"{scene.spec} or give --calib FILE (`rigvid calibrate handeye` writes it)")
    if scene.simulated and p.calib:
        raise AdapterError("a simulated task plans with its own camera's true pose; --calib is for scene folders")
    if scene.simulated and p.robot and p.robot != scene.task.robot:
        raise AdapterError(f"the simulated {scene.spec} scene was built for {scene.task.robot}, not {p.robot}")


# --------------------------------------------------------------------------- factories


def can_regenerate(v: VideoChoice) -> bool:
    """Whether the filter may ask the source for another attempt (Kling, or several video files)."""
    return v.source == "kling" or (v.source == "file" and len(v.files) > 1)


def video_source(v: VideoChoice, keep_dir: Path):
    """The VideoSource of a file or Kling choice (Kling keeps every download in ``keep_dir``)."""
    if v.source == "file":
        from rigvid.skills.video import FileVideoSource

        return FileVideoSource(v.files)
    if v.source == "kling":
        from rigvid.skills.kling import KlingSettings, KlingVideoSource

        return KlingVideoSource(KlingSettings.from_env(progress=True, keep_dir=keep_dir))
    raise AdapterError(f"video source {v.source!r} is not built here (the simulated one belongs to the sim scene)")


def video_judge(f: FilterChoice):
    """PassThroughJudge, or the OpenAI-compatible judge (key from OPENAI_API_KEY)."""
    from rigvid.skills.vlm_filter import OpenAIVideoJudge, PassThroughJudge

    return OpenAIVideoJudge(model=f.model, base_url=f.base_url) if f.judge == "openai" else PassThroughJudge()


def object_finder(m: MaskChoice, scene, vlm: FilterChoice):
    """The ActiveObjectFinder of a mask choice; None for the simulator's mask."""
    from rigvid.skills.active_object import UserMask

    if m.source == "scene":
        return UserMask.from_mask(scene.frame0().mask, source=f"mask file {scene.spec}/mask.png")
    if m.source == "file":
        return UserMask.from_png(m.file)
    if m.source == "box":
        return UserMask.from_box(m.box)
    if m.source == "gdino-sam2":
        return _detect_then_segment(m, vlm)
    return None


def _detect_then_segment(m: MaskChoice, vlm: FilterChoice):
    """SAM-2 on the user's box, or the paper's VLM name -> Grounding DINO box -> SAM-2 mask."""
    from rigvid.skills.active_object import DetectThenSegment, FixedObjectName, UserMask, VlmObjectNamer
    from rigvid.skills.grounding_dino import DEFAULT_MODEL_ID, GroundingDinoDetector
    from rigvid.skills.sam2 import DEFAULT_CONFIG, Sam2Segmenter

    segmenter = Sam2Segmenter.from_checkpoint(m.sam2_checkpoint, config=m.sam2_config or DEFAULT_CONFIG)
    if m.box is not None:
        return UserMask.from_box(m.box, segmenter=segmenter)
    namer = FixedObjectName(m.object_name) if m.object_name else VlmObjectNamer(model=vlm.model, base_url=vlm.base_url)
    return DetectThenSegment(namer, GroundingDinoDetector.from_pretrained(m.gdino_model or DEFAULT_MODEL_ID), segmenter)


def depth_estimator(d: DepthChoice):
    """RollingDepth from its local checkpoint."""
    from rigvid.skills.rolling_depth import RollingDepthEstimator

    return RollingDepthEstimator.from_checkpoint(d.checkpoint)


def pose_tracker(t: TrackChoice, mesh, mesh_file: Path | None, seed: int, output_dir: Path):
    """IcpTracker on the mesh, or FoundationPose on the mesh file (writing the authors' layout to output_dir)."""
    if t.tracker == "foundationpose":
        from rigvid.skills.foundationpose import FoundationPoseTracker

        return FoundationPoseTracker.from_checkout(mesh_file, mesh_scale_to_m=mesh_scale(t) if t.mesh else 1.0,
                                                   output_dir=output_dir)
    from rigvid.skills.tracker import IcpConfig, IcpTracker

    return IcpTracker(mesh, IcpConfig(seed=seed))


def anygrasp_sampler(g: GraspChoice):
    from rigvid.skills.anygrasp import AnyGraspSampler

    return AnyGraspSampler.from_checkpoint(g.checkpoint)


def mesh_scale(t: TrackChoice) -> float:
    """Metres per unit of --mesh FILE."""
    return MESH_UNITS[t.mesh_units]
