"""Grasps on the first frame for the grasp stage: with task knowledge (a region of the object), or on the whole mask.

:func:`hinted_grasps` (the pour can's handle, :class:`~rigvid.skills.task.GraspHint`): the
sampler runs on the mask pixels whose points fall in the hint's box of the object frame
(through the tracker's frame-0 pose), with the table plane from around the whole object;
grasps whose centre lies in the box and whose approach is from above are kept, most
top-down first. :func:`frame0_grasps` (no task knowledge): the CPU antipodal sampler within
the mask boundary, or AnyGrasp on the whole scene cloud steered to the mask; best score first.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from rigvid.drivers.frames import invert
from rigvid.skills.adapters import GraspChoice, anygrasp_sampler
from rigvid.skills.grasp_sampler import GraspCandidate, GraspError, fit_plane_ransac, grasps_from_rgbd
from rigvid.skills.rgbd import back_project, back_project_pixels, valid_depth
from rigvid.skills.task import GraspHint


def table_plane(depth0: np.ndarray, mask: np.ndarray, K: np.ndarray, rng: np.random.Generator):
    """The table around the whole object (RANSAC on the depth outside its dilated mask, within 15 cm)."""
    obj = back_project(np.where(mask, depth0, 0.0), K, stride=2)
    outside = back_project(depth0, K, mask=~ndimage.binary_dilation(mask, iterations=10), stride=2)
    centroid = obj.mean(axis=0)
    radius = float(np.max(np.linalg.norm(obj - centroid, axis=1)))
    plane, _ = fit_plane_ransac(outside[np.linalg.norm(outside - centroid, axis=1) < radius + 0.15], rng)
    return plane


def hinted_grasps(hint: GraspHint, T_cam_obj0: np.ndarray, depth0: np.ndarray, mask: np.ndarray, K: np.ndarray,
                  seed: int) -> tuple[list[np.ndarray], dict]:
    """(T_cam_ee of the grasps in the hint's region, most top-down first; info); empty when the sampler has none there.

    The sampler runs on the region's pixels (through the tracker's frame-0 pose); the table
    plane comes from around the whole object.
    """
    lo, hi = hint.region_obj
    v, u = np.nonzero(mask & (depth0 > 0))
    P = back_project(np.where(mask, depth0, 0.0), K)
    P_obj = (P - T_cam_obj0[:3, 3]) @ T_cam_obj0[:3, :3]
    inside = np.all((P_obj >= lo) & (P_obj <= hi), axis=1)
    region = np.zeros_like(mask)
    region[v[inside], u[inside]] = True
    region = ndimage.binary_dilation(region, iterations=2) & mask
    if region.sum() < 20:
        return [], {"reason": f"only {int(region.sum())} {hint.name} pixels in view"}
    rng = np.random.default_rng(seed)
    try:
        cands, _ = grasps_from_rgbd(depth0, region, K, rng, table=table_plane(depth0, mask, K, rng), config=hint.config)
    except GraspError as exc:
        return [], {"reason": str(exc)}
    margin = np.array([0.01, 0.01, 0.01])
    good = []
    for c in cands:
        o = invert(T_cam_obj0) @ c.T_cam_ee
        centre = 0.5 * (c.contacts[0] + c.contacts[1])
        c_obj = (centre - T_cam_obj0[:3, 3]) @ T_cam_obj0[:3, :3]
        if np.all(c_obj >= lo - margin) and np.all(c_obj <= hi + margin) and o[2, 2] < -0.7:
            good.append(c)
    if not good:
        return [], {"reason": f"{len(cands)} candidates, none on the {hint.name} from above"}
    good.sort(key=lambda c: (round(-(invert(T_cam_obj0) @ c.T_cam_ee)[2, 2], 2), c.score), reverse=True)
    best = good[0]
    return [c.T_cam_ee for c in good], {"candidates": len(cands), f"on_{hint.name}": len(good), "score": best.score,
                                        "approach_cos": best.approach_cos, "width_m": best.width_m}


def frame0_grasps(choice: GraspChoice, rgb: np.ndarray, depth0: np.ndarray, mask: np.ndarray, K: np.ndarray,
                  seed: int) -> tuple[list[GraspCandidate], dict]:
    """Grasp candidates (camera frame, best first) on the masked object of frame 0, with no task knowledge.

    ``--grasp sampler``: the CPU antipodal sampler within the mask boundary; ``anygrasp``:
    AnyGrasp on the scene cloud, its highest-scoring grasps within a boundary around the mask.
    """
    rng = np.random.default_rng(seed)
    if choice.grasp == "anygrasp":
        v, u = np.nonzero(valid_depth(depth0))  # the whole scene cloud: AnyGrasp checks collisions on it
        points = back_project_pixels(u, v, depth0[v, u], K)
        cands = anygrasp_sampler(choice).sample(points, rgb[v, u], mask=mask[v, u], table=table_plane(depth0, mask, K, rng))
        return cands, {"sampler": "AnyGrasp", "candidates": len(cands)}
    cands, _ = grasps_from_rgbd(depth0, mask, K, rng)
    return cands, {"sampler": "CPU antipodal sampler", "candidates": len(cands)}
