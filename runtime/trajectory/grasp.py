"""The grasp file: where the tool holds the object, and how the gripper closes.

JSON with the key ``T_obj_ee`` (4x4 nested list, metres: the TCP pose in the object
frame while grasped) and optionally ``approach_m`` (pre-grasp distance back along the
gripper's approach axis: the TCP's z on the xArm, x on the ViperX), ``open_width_m``,
``close_width_m`` and ``force_n`` for the gripper, and ``metadata``. Retargeting composes
it with the object's poses: T_base_ee(t) = T_base_obj(t) · T_obj_ee.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rigvid.drivers.errors import ValidationError
from rigvid.drivers.frames import check_rigid
from rigvid.runtime.trajectory.files import read_json


@dataclass(frozen=True)
class Grasp:
    T_obj_ee: np.ndarray
    approach_m: float = 0.10
    open_width_m: float | None = None  # default: the gripper's widest
    close_width_m: float = 0.0
    force_n: float | None = None  # default: the gripper's strongest
    metadata: dict = field(default_factory=dict)


def read_grasp(path: str | Path) -> Grasp:
    return grasp_from_dict(read_json(path, "grasp file"), str(path))


def grasp_from_dict(data, source: str) -> Grasp:
    if not isinstance(data, dict) or "T_obj_ee" not in data:
        raise ValidationError(f"grasp file {source}: needs the key T_obj_ee (4x4, metres)")
    T = check_rigid(data["T_obj_ee"], name=f"grasp file {source}: T_obj_ee")
    if np.linalg.norm(T[:3, 3]) > 1.0:
        raise ValidationError(
            f"grasp file {source}: T_obj_ee puts the tool {np.linalg.norm(T[:3, 3]):.3g} m from the object "
            "(more than 1 m; millimetres instead of metres?)"
        )

    def number(key, default, lo, hi):
        v = data.get(key, default)
        if v is None:
            return None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= v <= hi:
            raise ValidationError(f"grasp file {source}: {key} = {v!r} must be a number in [{lo}, {hi}]")
        return float(v)

    return Grasp(
        T_obj_ee=T,
        approach_m=number("approach_m", 0.10, 0.0, 0.5),
        open_width_m=number("open_width_m", None, 0.0, 0.3),
        close_width_m=number("close_width_m", 0.0, 0.0, 0.3),
        force_n=number("force_n", None, 0.0, 500.0),
        metadata=dict(data.get("metadata", {})),
    )


def write_grasp(path: str | Path, grasp: Grasp) -> Path:
    path = Path(path)
    doc = {"T_obj_ee": grasp.T_obj_ee.tolist(), "approach_m": grasp.approach_m, "close_width_m": grasp.close_width_m}
    if grasp.open_width_m is not None:
        doc["open_width_m"] = grasp.open_width_m
    if grasp.force_n is not None:
        doc["force_n"] = grasp.force_n
    if grasp.metadata:
        doc["metadata"] = grasp.metadata
    path.write_text(json.dumps(doc, indent=2))
    return path


def retarget(T_base_cam: np.ndarray, T_cam_obj: np.ndarray, T_obj_ee: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_base_obj, T_base_ee) per frame: T_base_obj = T_base_cam T_cam_obj and T_base_ee = T_base_obj T_obj_ee."""
    T_base_obj = np.einsum("ij,njk->nik", T_base_cam, T_cam_obj)
    return T_base_obj, np.einsum("nij,jk->nik", T_base_obj, T_obj_ee)
