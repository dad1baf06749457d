"""An RGB-D scene folder: the user's first frame, depth, intrinsics and optional extras, loaded with checks.

The layout extends the RIGVid authors' sample scene (``rigvid.skills.rgbd``); docs/formats.md,
"RGB-D scene folder", is the reference:

=================  ========  ==================================================================
``start_img.png``  required  8-bit RGB, the first frame (the video generator's input image)
``depth.raw``      required  headerless little-endian uint16 depth in millimetres, the image's size
                             (or ``depth.png``: a 16-bit single-channel PNG in millimetres)
``cam_K.txt``      required  3x3 intrinsics of that image (pixels)
``mask.png``       optional  the active object in the first frame (nonzero = object), the image's size
``mesh.obj``       optional  the object's mesh in metres, object frame (also ``.ply`` or ``.stl``)
``calib.yaml``     optional  T_base_cam, the calibration file of ``rigvid calibrate handeye``
``truth.npz``      optional  evaluation only: ``T_cam_obj`` (N, 4, 4) of the video's frames, optionally
                             ``depth_m`` and ``masks`` (N, H, W); used to report errors, never as input
=================  ========  ==================================================================

Checks, each naming the file: a missing required file, an image or mask of another size, depth
that is not millimetres (median of the valid pixels outside 0.1 m .. 20 m), an 8-bit depth PNG,
a principal point outside the image (intrinsics of another resolution), an empty mask.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigvid.drivers.errors import ValidationError
from rigvid.drivers.units import mm_to_m
from rigvid.skills.rgbd import (
    DEPTH_FILE,
    K_FILE,
    MASK_FILE,
    RGB_FILE,
    RgbdFrame,
    check_intrinsics,
    m_to_mm_u16,
    read_depth_raw,
    read_image,
    read_intrinsics,
    valid_depth,
)

DEPTH_PNG_FILE = "depth.png"
MESH_FILES = ("mesh.obj", "mesh.ply", "mesh.stl")
CALIB_FILE = "calib.yaml"
TRUTH_FILE = "truth.npz"
#: Plausible median depth of a tabletop scene; outside it the file is almost surely not millimetres.
DEPTH_MEDIAN_RANGE_M = (0.1, 20.0)


@dataclass(frozen=True)
class SceneTruth:
    """Known object poses (and optionally depth and masks) of a scene's video, for error reports only."""

    T_cam_obj: np.ndarray  # (N, 4, 4)
    depth_m: np.ndarray | None = None  # (N, H, W) metres
    masks: np.ndarray | None = None  # (N, H, W) bool


@dataclass(frozen=True)
class SceneFolder:
    """A loaded scene folder: the first RGB-D frame and the paths of the optional files present."""

    path: Path
    frame: RgbdFrame
    mesh_file: Path | None
    calib_file: Path | None
    truth_file: Path | None


def read_scene_folder(folder: str | Path) -> SceneFolder:
    """Load and check a scene folder (see the module docstring); ValidationError names what is wrong."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValidationError(f"scene folder {folder}: not a directory")
    rgb = read_image(_required(folder, RGB_FILE), "RGB")
    height, width = rgb.shape[:2]
    depth = _read_depth(folder, width, height)
    K = read_intrinsics(_required(folder, K_FILE))
    _check_principal_point(K, width, height, folder / K_FILE)
    mask = _read_mask(folder / MASK_FILE, (height, width)) if (folder / MASK_FILE).exists() else None
    return SceneFolder(
        path=folder.resolve(), frame=RgbdFrame(rgb=rgb, depth_m=depth, mask=mask, K=K),
        mesh_file=next((folder / m for m in MESH_FILES if (folder / m).is_file()), None),
        calib_file=folder / CALIB_FILE if (folder / CALIB_FILE).is_file() else None,
        truth_file=folder / TRUTH_FILE if (folder / TRUTH_FILE).is_file() else None,
    )


def read_truth(path: str | Path) -> SceneTruth:
    """truth.npz: T_cam_obj (N, 4, 4), optional depth_m and masks (N, H, W)."""
    path = Path(path)
    with np.load(path) as f:
        if "T_cam_obj" not in f:
            raise ValidationError(f"{path}: no T_cam_obj array (N, 4, 4)")
        T = np.asarray(f["T_cam_obj"], dtype=float)
        depth = np.asarray(f["depth_m"], dtype=float) if "depth_m" in f else None
        masks = np.asarray(f["masks"], dtype=bool) if "masks" in f else None
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise ValidationError(f"{path}: T_cam_obj has shape {T.shape}, expected (N, 4, 4)")
    return SceneTruth(T, depth, masks)


def write_scene_folder(
    folder: str | Path, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, *, mask: np.ndarray | None = None,
    mesh=None, calib=None, truth: SceneTruth | None = None,
) -> Path:
    """Write a scene folder: depth as uint16 millimetres (``depth.raw``), ``mesh`` (Open3D mesh) as mesh.ply,
    ``calib`` (a CalibrationFile) as calib.yaml."""
    import cv2

    from rigvid.calibration.calib_file import write_calibration

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(folder / RGB_FILE), cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))
    m_to_mm_u16(depth_m).astype("<u2").tofile(folder / DEPTH_FILE)
    np.savetxt(folder / K_FILE, check_intrinsics(K), fmt="%.6f")
    if mask is not None:
        cv2.imwrite(str(folder / MASK_FILE), np.asarray(mask, bool).astype(np.uint8) * 255)
    if mesh is not None:
        from rigvid.skills.o3d import open3d

        open3d().io.write_triangle_mesh(str(folder / "mesh.ply"), mesh)
    if calib is not None:
        write_calibration(folder / CALIB_FILE, calib)
    if truth is not None:
        arrays = {k: v for k, v in (("T_cam_obj", truth.T_cam_obj), ("depth_m", truth.depth_m), ("masks", truth.masks))
                  if v is not None}
        np.savez_compressed(folder / TRUTH_FILE, **arrays)
    return folder


def _required(folder: Path, name: str) -> Path:
    path = folder / name
    if not path.is_file():
        raise ValidationError(f"scene folder {folder}: missing {name} (see docs/formats.md, RGB-D scene folder)")
    return path


def _read_depth(folder: Path, width: int, height: int) -> np.ndarray:
    """depth.raw or depth.png (uint16 millimetres) as metres, with the unit check."""
    if (folder / DEPTH_FILE).is_file():
        path = folder / DEPTH_FILE
        depth = read_depth_raw(path, width, height)
    elif (folder / DEPTH_PNG_FILE).is_file():
        path = folder / DEPTH_PNG_FILE
        depth = _read_depth_png(path, width, height)
    else:
        raise ValidationError(
            f"scene folder {folder}: missing depth: {DEPTH_FILE} (uint16 millimetres, headerless) or "
            f"{DEPTH_PNG_FILE} (16-bit PNG, millimetres)")
    ok = valid_depth(depth)
    if not ok.any():
        raise ValidationError(f"{path}: no valid depth pixel (all zero)")
    median = float(np.median(depth[ok]))
    lo, hi = DEPTH_MEDIAN_RANGE_M
    if not lo <= median <= hi:
        raise ValidationError(
            f"{path}: median depth {median:.4g} m read as millimetres, outside {lo}..{hi} m; "
            "the file must hold uint16 millimetres (metres or 0.1 mm units?)")
    return depth


def _read_depth_png(path: Path, width: int, height: int) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValidationError(f"{path}: not readable as a PNG")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise ValidationError(f"{path}: {image.dtype} with shape {image.shape}; depth must be a 16-bit single-channel "
                              "PNG in millimetres (an 8-bit PNG is a visualisation, not depth)")
    if image.shape != (height, width):
        raise ValidationError(f"{path}: {image.shape[1]}x{image.shape[0]}, the RGB image is {width}x{height}")
    return mm_to_m(image)


def _read_mask(path: Path, shape: tuple[int, int]) -> np.ndarray:
    mask = read_image(path, "L") > 0
    if mask.shape != shape:
        raise ValidationError(
            f"{path}: mask is {mask.shape[1]}x{mask.shape[0]}, the RGB image is {shape[1]}x{shape[0]}")
    if not mask.any():
        raise ValidationError(f"{path}: the mask is empty (nonzero pixels mark the object)")
    return mask


def _check_principal_point(K: np.ndarray, width: int, height: int, path: Path) -> None:
    """A principal point off the image means intrinsics of another resolution."""
    cx, cy = K[0, 2], K[1, 2]
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise ValidationError(
            f"{path}: principal point ({cx:.1f}, {cy:.1f}) lies outside the {width}x{height} image; "
            "intrinsics of another resolution?")
