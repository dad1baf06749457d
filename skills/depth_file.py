"""A monocular depth prediction of a video's frames, produced by the user's own model, as an npz file.

Format (docs/formats.md, "Monocular video depth"): ``depth`` — float array (N, H, W), one
prediction per video frame, in any affine-invariant units (the alignment finds scale and
shift); NaN or inf where the model gives nothing. Optional ``space`` — the string
``"depth"`` (larger = farther: metric-like or relative depth) or ``"inverse"`` (larger =
nearer: disparity, RollingDepth's and MiDaS' output); default ``"depth"``. A prediction
of another size with the same aspect ratio is resized (bilinear) to the video's frames.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rigvid.drivers.errors import ValidationError

SPACES = ("depth", "inverse")
#: Relative difference of aspect ratios (width / height) still treated as the same frame.
ASPECT_TOLERANCE = 0.01


def read_video_depth(path: str | Path, n_frames: int, shape_hw: tuple[int, int],
                     space: str | None = None) -> tuple[np.ndarray, str]:
    """(prediction (N, H, W) float32 at the video's size, its space); ValidationError naming what is wrong.

    ``space`` (if given) overrides the file's.
    """
    path = Path(path)
    if not path.is_file():
        raise ValidationError(f"video depth {path}: no such file")
    try:
        with np.load(path) as f:
            if "depth" not in f:
                raise ValidationError(f"video depth {path}: no 'depth' array (N, H, W); has {', '.join(f.files) or 'nothing'}")
            pred = np.asarray(f["depth"], dtype=np.float32)
            file_space = str(f["space"]) if "space" in f else None
    except (OSError, ValueError) as exc:
        raise ValidationError(f"video depth {path}: not a readable npz file ({exc})") from None
    space = space or file_space or "depth"
    if space not in SPACES:
        raise ValidationError(f"video depth {path}: space {space!r}, expected one of {', '.join(SPACES)}")
    if pred.ndim != 3:
        raise ValidationError(f"video depth {path}: 'depth' has shape {pred.shape}, expected (N, H, W)")
    if pred.shape[0] != n_frames:
        raise ValidationError(f"video depth {path}: {pred.shape[0]} frames, the video has {n_frames}")
    if not np.isfinite(pred).any(axis=(1, 2)).all():
        bad = int(np.flatnonzero(~np.isfinite(pred).any(axis=(1, 2)))[0])
        raise ValidationError(f"video depth {path}: frame {bad} has no finite value")
    return _resize(pred, shape_hw, path), space


def _resize(pred: np.ndarray, shape_hw: tuple[int, int], path: Path) -> np.ndarray:
    h, w = pred.shape[1:]
    H, W = shape_hw
    if (h, w) == (H, W):
        return pred
    if abs((w / h) / (W / H) - 1.0) > ASPECT_TOLERANCE:
        raise ValidationError(f"video depth {path}: frames are {w}x{h}, the video is {W}x{H} (another aspect ratio)")
    return np.stack([cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR) for p in pred])
