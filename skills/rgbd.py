"""RGB-D frames: the sample-scene file format and pinhole (back-)projection.

Camera model: OpenCV pinhole, no distortion, in the camera optical frame (x right, y down,
z forward). Pixel (u, v) is column u, row v, and the centre of pixel [v, u] is at integer
coordinates (u, v) (OpenCV's convention; Open3D's ray generator puts centres at +0.5,
see ``rigvid.skills.tracker``). With intrinsics K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]:

    projection      u = fx x / z + cx,   v = fy y / z + cy
    back-projection x = (u - cx) z / fx,  y = (v - cy) z / fy,  z = depth[v, u]

Depth images are *z-depth* (distance along the optical axis, not along the ray) in
metres; 0 (or non-finite) marks a missing measurement.

Sample-scene format (the authors' RIGVid layout, e.g. ``rigvid_sample_scene/``):
``start_img.png`` (8-bit RGB), ``depth.raw`` (headerless little-endian uint16 depth in
millimetres, row-major, width x height given by the RGB image), ``mask.png`` (active
object, nonzero = object) and ``cam_K.txt`` (3x3 intrinsics as text).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from rigvid.drivers.errors import ValidationError
from rigvid.drivers.units import mm_to_m

RGB_FILE = "start_img.png"
DEPTH_FILE = "depth.raw"
MASK_FILE = "mask.png"
K_FILE = "cam_K.txt"


@dataclass(frozen=True)
class RgbdFrame:
    """One RGB-D frame: rgb (H, W, 3) uint8, depth_m (H, W) float metres (0 = missing),
    mask (H, W) bool or None, K (3, 3) float."""

    rgb: np.ndarray
    depth_m: np.ndarray
    mask: np.ndarray | None
    K: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) in pixels."""
        return self.depth_m.shape


def read_intrinsics(path: str | Path) -> np.ndarray:
    """3x3 intrinsics from a text file (three rows of three numbers); validated."""
    path = Path(path)
    try:
        K = np.loadtxt(path, dtype=float)
    except (OSError, ValueError) as exc:
        raise ValidationError(f"intrinsics file {path}: not readable as a 3x3 matrix ({exc})") from None
    return check_intrinsics(K, str(path))


def check_intrinsics(K, source: str = "K") -> np.ndarray:
    """K as a float 3x3 array, or ValidationError: positive finite focal lengths, last row [0, 0, 1]."""
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValidationError(f"{source}: intrinsics must be a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise ValidationError(f"{source}: intrinsics need fx, fy > 0 and last row [0, 0, 1], got {K.tolist()}")
    return K


def read_depth_raw(path: str | Path, width: int, height: int) -> np.ndarray:
    """Headerless little-endian uint16 depth in millimetres -> (H, W) float metres (0 = missing)."""
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype="<u2")
    except OSError as exc:
        raise ValidationError(f"depth file {path}: not readable ({exc})") from None
    if raw.size != width * height:
        raise ValidationError(
            f"depth file {path}: {raw.size} uint16 values, expected {width}x{height} = {width * height}"
        )
    return mm_to_m(raw.reshape(height, width))


def read_image(path: str | Path, mode: str) -> np.ndarray:
    """An image file as a numpy array in PIL mode ``mode`` ("RGB" or "L")."""
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    try:
        with Image.open(path) as im:
            return np.array(im.convert(mode))
    except (OSError, UnidentifiedImageError) as exc:
        raise ValidationError(f"image file {path}: not readable ({exc})") from None


def read_sample_scene(folder: str | Path) -> RgbdFrame:
    """Load a sample-scene folder (see the module docstring); the mask is optional."""
    folder = Path(folder)
    rgb = read_image(folder / RGB_FILE, "RGB")
    height, width = rgb.shape[:2]
    depth = read_depth_raw(folder / DEPTH_FILE, width, height)
    mask = None
    if (folder / MASK_FILE).exists():
        mask = read_image(folder / MASK_FILE, "L") > 0
        if mask.shape != (height, width):
            raise ValidationError(f"mask {folder / MASK_FILE}: shape {mask.shape}, image is {(height, width)}")
    return RgbdFrame(rgb=rgb, depth_m=depth, mask=mask, K=read_intrinsics(folder / K_FILE))


def m_to_mm_u16(depth_m: np.ndarray) -> np.ndarray:
    """Depth in metres as uint16 millimetres, as an RGB-D sensor stores it (0 = no reading)."""
    return np.clip(np.rint(np.asarray(depth_m) * 1e3), 0, np.iinfo(np.uint16).max).astype(np.uint16)


def mm_u16_to_m(depth_mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres to float metres."""
    return np.asarray(depth_mm, dtype=float) * 1e-3


def valid_depth(depth_m: np.ndarray) -> np.ndarray:
    """Boolean image of pixels with a measurement (finite and > 0)."""
    return np.isfinite(depth_m) & (depth_m > 0)


def back_project_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points of pixel coordinates (u, v) with z-depths z (metres)."""
    x = (np.asarray(u, dtype=float) - K[0, 2]) * z / K[0, 0]
    y = (np.asarray(v, dtype=float) - K[1, 2]) * z / K[1, 1]
    return np.column_stack([x, y, z])


def back_project(depth_m: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None, stride: int = 1) -> np.ndarray:
    """(N, 3) camera-frame points of the valid depth pixels (inside ``mask`` if given).

    ``stride`` keeps every stride-th row and column (pixel [v, u] with u, v multiples of
    stride), a cheap uniform downsampling.
    """
    ok = valid_depth(depth_m)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    if stride > 1:
        sub = np.zeros_like(ok)
        sub[::stride, ::stride] = True
        ok &= sub
    v, u = np.nonzero(ok)
    return back_project_pixels(u, v, depth_m[v, u], K)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) of camera-frame points (N, 3), and a mask of points with z > 0.

    Points at or behind the camera get NaN coordinates.
    """
    P = np.asarray(points, dtype=float).reshape(-1, 3)
    z = P[:, 2]
    front = z > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(front, K[0, 0] * P[:, 0] / z + K[0, 2], np.nan)
        v = np.where(front, K[1, 1] * P[:, 1] / z + K[1, 2], np.nan)
    return np.column_stack([u, v]), front


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points: p' = R p + t."""
    return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]


def scale_intrinsics(K: np.ndarray, factor: float) -> np.ndarray:
    """Intrinsics of the image resized by ``factor`` (pixel centres at integers kept consistent).

    A pixel centre u in the original maps to (u + 0.5) factor - 0.5 in the resized image,
    so fx' = factor fx and cx' = (cx + 0.5) factor - 0.5 (same for y).
    """
    K2 = np.array(K, dtype=float)
    K2[0, 0] *= factor
    K2[1, 1] *= factor
    K2[0, 2] = (K[0, 2] + 0.5) * factor - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * factor - 0.5
    return K2


def clean_object_depth(
    depth_m: np.ndarray, mask: np.ndarray, erode_px: int = 2, max_jump_m: float = 0.01, max_gap_m: float = 0.05
) -> np.ndarray:
    """Object-only depth: the mask eroded by ``erode_px`` pixels, flying pixels and background removed.

    A mask drawn on the RGB image bleeds over the silhouette onto the background, and
    depth sensors produce "flying" pixels between foreground and background. Kept:
    pixels of the eroded mask with valid depth (1) whose depth is within ``max_jump_m``
    of the median of their 3x3 neighbourhood in the depth image, and (2) whose depth
    lies in the cluster of the median depth: sorted depths split wherever consecutive
    values differ by more than ``max_gap_m`` (background seen through gaps, e.g. between
    a spout and a body). Others are set to 0.
    """
    mask = np.asarray(mask, dtype=bool)
    if erode_px > 0:
        mask = ndimage.binary_erosion(mask, iterations=erode_px)
    out = np.zeros_like(depth_m, dtype=float)
    if not mask.any():
        return out
    rows, cols = np.nonzero(mask)
    r0, r1 = max(rows.min() - 1, 0), rows.max() + 2
    c0, c1 = max(cols.min() - 1, 0), cols.max() + 2
    crop = np.where(valid_depth(depth_m[r0:r1, c0:c1]), depth_m[r0:r1, c0:c1], 0.0)
    med = ndimage.median_filter(crop, size=3, mode="nearest")
    d = np.where(mask[r0:r1, c0:c1] & (crop > 0), crop, np.nan)
    keep = np.isfinite(d) & (np.abs(d - med) <= max_jump_m)
    if keep.any():
        lo, hi = depth_cluster(d[keep], max_gap_m)
        keep &= (d >= lo) & (d <= hi)
    out[r0:r1, c0:c1] = np.where(keep, d, 0.0)
    return out


def depth_cluster(z: np.ndarray, max_gap_m: float) -> tuple[float, float]:
    """(lo, hi) of the run of sorted depths containing the median, split at gaps > max_gap_m."""
    z = np.sort(np.asarray(z, dtype=float).ravel())
    breaks = np.flatnonzero(np.diff(z) > max_gap_m)  # a break between z[k] and z[k + 1]
    m = z.size // 2
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [z.size - 1]])
    k = int(np.searchsorted(ends, m))
    return float(z[starts[k]]), float(z[ends[k]])
