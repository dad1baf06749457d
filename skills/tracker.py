"""The CPU default 6D pose tracker: model-based point-to-plane ICP on depth.

Interface (:class:`PoseTracker`, FoundationPose-shaped): ``register(rgb, depth_m, mask, K)``
once on the first frame, then ``track(rgb, depth_m, K)`` per frame; each returns a
:class:`TrackResult` with T_cam_obj (object mesh frame in the camera optical frame,
metres), a confidence score in [0, 1] and ``ok`` (False = lost track).

:class:`IcpTracker` (depth only; the RGB image is accepted and ignored):

*Visible model surface.* Sampling the whole mesh as the ICP model matches back faces to
the observed front and costs millimetres and degrees. Instead the mesh is ray cast
(``open3d.t.geometry.RaycastingScene``) at the predicted pose T over a region of interest
(ROI) around the object's projection, every ``stride``-th pixel: the hits are exactly the
surface the camera can see, with exact face normals. The scene holds the mesh in its own
frame and rays come from ``create_rays_pinhole(K', T, w', h')``, T being the world-to-
camera extrinsic (world = object frame). Two conventions matter:

* Open3D puts pixel centres at i + 0.5, OpenCV (rigvid) at integers. For the ROI grid
  u = u0 + stride i, v = v0 + stride j the rays need K' = [[fx/stride, 0, (cx - u0)/stride + 0.5],
  [0, fy/stride, (cy - v0)/stride + 0.5], [0, 0, 1]].
* The ray directions are R^T K'^-1 [i + 0.5, j + 0.5, 1]^T (unnormalised, unit z in the
  camera), so ``t_hit`` is the z-depth, directly comparable to a depth image, and the hit
  point is o + t_hit d.

*Observed points.* The depth image on the same ROI grid, kept where the pixel lies within
the rendered silhouette dilated by ``dilate_cells`` grid cells and its depth within
``gate_m`` of the rendered depths nearby ([local min - gate, local max + gate]): this drops
the background, the table away from the object and other objects.

*ICP.* Point-to-plane ICP (Open3D legacy ``registration_icp`` with
``TransformationEstimationPointToPlane`` and a Tukey robust kernel), coarse to fine over
``max_correspondence_m``. The roles are swapped: the *observed* points (camera frame) are
the source and the *rendered* points (object frame, with their exact normals) the target,
so the observed cloud needs no normal estimation; the solved transform is T_obj_cam and
T_cam_obj is its inverse. It minimises sum_i rho(n_i . (T_obj_cam p_i - q_i)).

*Prediction.* Constant velocity with translation and rotation decoupled (the object
origin moves at constant velocity, the object spins at a constant rate):
t_pred = t_k + (t_k - t_{k-1}), R_pred = (R_k R_{k-1}^T) R_k.

*Score.* The fraction of the predicted visible surface (the rendered points, moved to the
final pose) whose observed depth agrees within ``inlier_m``; occlusion, a wrong pose or a
lost object lower it. ``ok`` is False when there are fewer than ``min_points`` observed
points, the score is below ``min_score``, the ICP inlier RMSE is above ``max_rmse_m``, or
the correction from the prediction exceeds ``max_step_m`` / ``max_step_rad``. After a lost
frame the tracker predicts from the last good pose with zero velocity, so it re-acquires
the object if it comes back near there; otherwise call ``register`` again.

*Registration.* From the mask and depth: the observed object points (mask eroded, flying
pixels and background dropped), a set of orientation hypotheses (Fibonacci-sphere viewing
directions times in-plane rotations), each placed so its visible surface's centroid falls
on the observed centroid, refined by a short ICP and scored by depth-and-silhouette
agreement (|{rendered and observed in the mask, depths within ``inlier_m``}| over
|{rendered} or {in the mask}|); the best few are refined fully and the best of those wins.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from scipy import ndimage
from scipy.spatial import ConvexHull, QhullError
from scipy.spatial.transform import Rotation

from rigvid.drivers.errors import ValidationError
from rigvid.drivers.frames import invert, make_T, pose_error
from rigvid.skills.o3d import open3d
from rigvid.skills.rgbd import back_project, check_intrinsics, clean_object_depth, project, transform_points


@dataclass(frozen=True)
class TrackResult:
    """One frame's estimate: T_cam_obj (4x4, m), score in [0, 1], ok; diagnostics.

    When ``ok`` is False, T_cam_obj is whatever the failed step produced (the ICP result or
    the prediction) and ``reason`` says why; mark the frame invalid rather than use it.
    """

    T_cam_obj: np.ndarray
    score: float
    ok: bool
    rmse_m: float = float("nan")
    n_points: int = 0
    reason: str = ""


@runtime_checkable
class PoseTracker(Protocol):
    """A 6D object pose tracker (FoundationPose-shaped)."""

    def register(self, rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray) -> TrackResult:
        """Initial pose from the first frame and the object's mask."""
        ...

    def track(self, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> TrackResult:
        """Pose in the next frame, from the previous ones."""
        ...


@dataclass(frozen=True)
class Roi:
    """A pixel grid u = u0 + stride i (i < cols), v = v0 + stride j (j < rows)."""

    u0: int
    v0: int
    cols: int
    rows: int
    stride: int

    def crop(self, image: np.ndarray) -> np.ndarray:
        """The image sampled on the grid, shape (rows, cols)."""
        s = self.stride
        return image[self.v0 : self.v0 + s * self.rows : s, self.u0 : self.u0 + s * self.cols : s]

    def pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) pixel coordinates of the grid, each (rows, cols)."""
        i = self.u0 + self.stride * np.arange(self.cols)
        j = self.v0 + self.stride * np.arange(self.rows)
        return np.meshgrid(i.astype(float), j.astype(float))

    def cells(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Grid (row, col) of the nearest cell to pixel coordinates (N, 2), and which fall inside."""
        c = np.rint((uv[:, 0] - self.u0) / self.stride)
        r = np.rint((uv[:, 1] - self.v0) / self.stride)
        inside = np.isfinite(c) & np.isfinite(r) & (c >= 0) & (c < self.cols) & (r >= 0) & (r < self.rows)
        return np.where(inside, r, 0).astype(int), np.where(inside, c, 0).astype(int), inside


@dataclass(frozen=True)
class VisibleSurface:
    """The model surface seen from a pose over an ROI: object-frame points and normals, z-depth grid."""

    points_obj: np.ndarray  # (M, 3)
    normals_obj: np.ndarray  # (M, 3), unit
    depth: np.ndarray  # (rows, cols) z-depth in metres, inf where the ray misses
    roi: Roi


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64 metres, triangles (F, 3) int32) of an Open3D mesh or a (V, F) pair."""
    if isinstance(mesh, tuple) and len(mesh) == 2:
        V, F = mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "triangles"):
        V, F = mesh.vertices, mesh.triangles
    else:
        raise ValidationError("mesh: expected an open3d TriangleMesh or a (vertices, triangles) pair")
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int32)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(V) < 3 or len(F) < 1:
        raise ValidationError(f"mesh: vertices {V.shape} and triangles {F.shape} must be (V, 3) and (F, 3), non-empty")
    if F.min() < 0 or F.max() >= len(V) or not np.all(np.isfinite(V)):
        raise ValidationError("mesh: triangle indices out of range or non-finite vertices")
    extent = float(np.max(V.max(axis=0) - V.min(axis=0)))
    if extent > 5.0:
        raise ValidationError(f"mesh: {extent:.3g} across; metres expected (millimetres?)")
    return V, F


class MeshRaycaster:
    """Renders the visible surface of one mesh (in its own frame) into a pinhole camera ROI."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray):
        o3d = open3d()
        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
        )
        try:
            hull = vertices[ConvexHull(vertices).vertices]
        except QhullError:  # flat or degenerate mesh: all vertices bound it
            hull = vertices
        #: Points whose projection bounds the object's projection (convex hull vertices).
        self.hull_points = hull
        self.center = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
        self.radius = float(np.max(np.linalg.norm(vertices - self.center, axis=1)))

    def roi(self, K: np.ndarray, T_cam_obj: np.ndarray, shape: tuple[int, int], margin_px: int, stride: int) -> Roi | None:
        """Grid over the bounding box of the projected hull plus a margin, clipped; None if not in view."""
        P = transform_points(T_cam_obj, self.hull_points)
        if np.any(P[:, 2] <= 1e-3):
            return None
        uv, _ = project(P, K)
        h, w = shape
        u0 = int(max(np.floor(uv[:, 0].min()) - margin_px, 0))
        v0 = int(max(np.floor(uv[:, 1].min()) - margin_px, 0))
        u1 = int(min(np.ceil(uv[:, 0].max()) + margin_px, w - 1))
        v1 = int(min(np.ceil(uv[:, 1].max()) + margin_px, h - 1))
        if u1 < u0 or v1 < v0:
            return None
        return Roi(u0, v0, (u1 - u0) // stride + 1, (v1 - v0) // stride + 1, stride)

    def render(self, K: np.ndarray, T_cam_obj: np.ndarray, roi: Roi) -> VisibleSurface:
        """Ray cast the ROI grid at pose T_cam_obj (see the module docstring for the conventions)."""
        o3d = self._o3d
        s = roi.stride
        Kg = np.array(
            [
                [K[0, 0] / s, 0.0, (K[0, 2] - roi.u0) / s + 0.5],
                [0.0, K[1, 1] / s, (K[1, 2] - roi.v0) / s + 0.5],
                [0.0, 0.0, 1.0],
            ]
        )
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(Kg), o3d.core.Tensor(np.asarray(T_cam_obj, dtype=np.float64)), roi.cols, roi.rows
        )
        hit = self._scene.cast_rays(rays)
        t = hit["t_hit"].numpy()
        r = rays.numpy()
        ok = np.isfinite(t)
        points = r[ok][:, :3] + t[ok][:, None] * r[ok][:, 3:]
        normals = hit["primitive_normals"].numpy()[ok]
        return VisibleSurface(points.astype(np.float64), normals.astype(np.float64), t.astype(np.float64), roi)

    def depth_image(self, K: np.ndarray, T_cam_obj: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
        """Full (H, W) z-depth image of the mesh at T_cam_obj (metres, 0 where the ray misses)."""
        depth = self.render(K, T_cam_obj, Roi(0, 0, shape[1], shape[0], 1)).depth
        return np.where(np.isfinite(depth), depth, 0.0)


@dataclass(frozen=True)
class IcpConfig:
    """Tracker parameters (metres, pixels, radians). Defaults tuned for 640x360 at 30 fps."""

    stride: int = 2  # ROI grid spacing, pixels
    roi_margin_px: int = 10
    dilate_cells: int = 3  # silhouette dilation for the observed points, grid cells
    gate_m: float = 0.03  # depth band around the rendered depths
    max_correspondence_m: tuple[float, ...] = (0.015, 0.006)
    max_iterations: tuple[int, ...] = (8, 8)
    robust_k: float = 0.5  # Tukey threshold as a fraction of each stage's correspondence distance
    max_points: int = 2500  # observed points, randomly subsampled beyond this
    inlier_m: float = 0.006  # depth agreement for the score
    min_points: int = 60
    min_score: float = 0.4
    max_rmse_m: float = 0.008
    max_step_m: float = 0.05  # largest accepted ICP correction from the prediction
    max_step_rad: float = np.deg2rad(30.0)
    # registration
    n_views: int = 30
    n_inplane: int = 8
    n_refine: int = 4
    register_stride: int = 3
    register_correspondence_m: tuple[float, ...] = (0.04, 0.02, 0.01, 0.005)
    register_iterations: tuple[int, ...] = (10, 10, 10, 10)
    register_coarse_iterations: tuple[int, ...] = (5, 5)  # short ICP ranking every hypothesis
    seed: int = 0


@dataclass
class _State:
    """Mutable per-sequence tracker state (owned by one IcpTracker): the last two good poses."""

    T_prev: np.ndarray | None = None
    T_curr: np.ndarray | None = None
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))


class IcpTracker:
    """Model-based RGB-D tracker on the CPU (see the module docstring). Implements PoseTracker."""

    def __init__(self, mesh, config: IcpConfig = IcpConfig()):
        V, F = mesh_arrays(mesh)
        self.config = config
        self.raycaster = MeshRaycaster(V, F)
        self._o3d = open3d()
        reg = self._o3d.pipelines.registration
        self._reg = reg
        self._state = _State(rng=np.random.default_rng(config.seed))

    # ------------------------------------------------------------------ public API

    def register(
        self, rgb: np.ndarray, depth_m: np.ndarray, mask: np.ndarray, K: np.ndarray, T_init: np.ndarray | None = None
    ) -> TrackResult:
        """Initial pose from the mask and depth; with ``T_init``, only refine that guess."""
        K = check_intrinsics(K)
        depth_m = np.asarray(depth_m, dtype=float)
        obj_depth = clean_object_depth(depth_m, mask)
        observed = back_project(obj_depth, K, stride=self.config.register_stride)
        if len(observed) < self.config.min_points:
            self.reset()
            return TrackResult(np.eye(4), 0.0, False, n_points=len(observed), reason="too few object depth points")
        observed = self._subsample(observed, 4 * self.config.max_points)
        region = obj_depth > 0
        if T_init is not None:
            candidates = [np.asarray(T_init, dtype=float)]
        else:
            candidates = self._hypotheses(K, depth_m.shape, observed)
        scored = []
        for T in candidates:
            cfg = self.config
            T = self._refine(K, depth_m, observed, T, cfg.register_correspondence_m[:2], cfg.register_coarse_iterations)
            scored.append((self._silhouette_score(K, depth_m, region, T), T))
        scored.sort(key=lambda st: -st[0])
        best_score, best_T = -1.0, np.eye(4)
        for _, T in scored[: self.config.n_refine]:
            T = self._refine(K, depth_m, observed, T, self.config.register_correspondence_m, self.config.register_iterations)
            s = self._silhouette_score(K, depth_m, region, T)
            if s > best_score:
                best_score, best_T = s, T
        ok = best_score >= self.config.min_score
        self._state.T_prev = self._state.T_curr = best_T if ok else None
        return TrackResult(best_T, float(best_score), bool(ok), n_points=len(observed),
                           reason="" if ok else f"registration score {best_score:.2f} below {self.config.min_score}")

    def track(self, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, T_pred: np.ndarray | None = None) -> TrackResult:
        """One ICP step from a prediction: the caller's ``T_pred`` (e.g. an object held by a moving
        robot: where the tool took it), else constant velocity (see the module docstring)."""
        st = self._state
        if st.T_curr is None:
            return TrackResult(np.eye(4), 0.0, False, reason="not registered (or registration failed)")
        cfg = self.config
        depth_m = np.asarray(depth_m, dtype=float)
        if T_pred is None:
            T_pred = predict_constant_velocity(st.T_prev, st.T_curr)
        else:
            T_pred = np.asarray(T_pred, dtype=float)
        roi = self.raycaster.roi(K, T_pred, depth_m.shape, cfg.roi_margin_px, cfg.stride)
        if roi is None:
            return self._lost(T_pred, "object predicted out of view")
        surface = self.raycaster.render(K, T_pred, roi)
        observed = observed_points(depth_m, K, surface, cfg.dilate_cells, cfg.gate_m)
        if len(observed) < cfg.min_points or len(surface.points_obj) < cfg.min_points:
            return self._lost(T_pred, f"too few points (observed {len(observed)}, model {len(surface.points_obj)})")
        observed = self._subsample(observed, cfg.max_points)
        T, rmse = self._icp(observed, surface, T_pred, cfg.max_correspondence_m, cfg.max_iterations)
        score = surface_agreement(depth_m, K, surface, T, cfg.inlier_m)
        dt, dr = pose_error(T_pred, T)
        reason = ""
        if score < cfg.min_score:
            reason = f"score {score:.2f} below {cfg.min_score}"
        elif not rmse <= cfg.max_rmse_m:
            reason = f"ICP RMSE {rmse * 1e3:.1f} mm above {cfg.max_rmse_m * 1e3:.1f} mm"
        elif dt > cfg.max_step_m or dr > cfg.max_step_rad:
            reason = f"ICP jumped {dt * 1e3:.0f} mm / {np.rad2deg(dr):.0f} deg from the prediction"
        if reason:
            return self._lost(T, reason, score, rmse, len(observed))
        st.T_prev, st.T_curr = st.T_curr, T
        return TrackResult(T, float(score), True, float(rmse), len(observed))

    def reset(self) -> None:
        """Forget the sequence (the next call must be ``register``)."""
        self._state = _State(rng=np.random.default_rng(self.config.seed))

    # ------------------------------------------------------------------ internals

    def _lost(self, T: np.ndarray, reason: str, score: float = 0.0, rmse: float = float("nan"), n: int = 0) -> TrackResult:
        """Report a lost frame; keep the last good pose and stop extrapolating (zero velocity)."""
        self._state.T_prev = self._state.T_curr
        return TrackResult(T, float(score), False, float(rmse), int(n), reason)

    def _subsample(self, points: np.ndarray, n: int) -> np.ndarray:
        if len(points) <= n:
            return points
        return points[self._state.rng.choice(len(points), size=n, replace=False)]

    def _icp(
        self, observed_cam: np.ndarray, surface: VisibleSurface, T_cam_obj: np.ndarray,
        distances: tuple[float, ...], iterations: tuple[int, ...],
    ) -> tuple[np.ndarray, float]:
        """Coarse-to-fine point-to-plane ICP of observed points onto the rendered surface; (T_cam_obj, RMSE)."""
        o3d, reg = self._o3d, self._reg
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(observed_cam))
        tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(surface.points_obj))
        tgt.normals = o3d.utility.Vector3dVector(surface.normals_obj)
        T_obj_cam = invert(T_cam_obj)
        rmse = float("inf")
        for dist, iters in zip(distances, iterations):
            method = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=self.config.robust_k * dist))
            res = reg.registration_icp(
                src, tgt, dist, T_obj_cam, method, reg.ICPConvergenceCriteria(1e-6, 1e-6, int(iters))
            )
            if len(res.correspondence_set) < 6:
                break
            T_obj_cam, rmse = np.asarray(res.transformation), float(res.inlier_rmse)
        return invert(T_obj_cam), rmse

    def _refine(
        self, K: np.ndarray, depth_m: np.ndarray, observed: np.ndarray, T: np.ndarray,
        distances: tuple[float, ...], iterations: tuple[int, ...],
    ) -> np.ndarray:
        """Registration refinement: re-render the visible surface before each ICP stage."""
        stride = self.config.register_stride
        for dist, iters in zip(distances, iterations):
            roi = self.raycaster.roi(K, T, depth_m.shape, self.config.roi_margin_px, stride)
            if roi is None:
                return T
            surface = self.raycaster.render(K, T, roi)
            if len(surface.points_obj) < 6:
                return T
            T, _ = self._icp(observed, surface, T, (dist,), (iters,))
        return T

    def _hypotheses(self, K: np.ndarray, shape: tuple[int, int], observed: np.ndarray) -> list[np.ndarray]:
        """Orientation hypotheses placed so the visible model centroid meets the observed centroid."""
        c_obs = observed.mean(axis=0)
        out = []
        for R in rotation_hypotheses(self.config.n_views, self.config.n_inplane):
            # first guess: model centre behind the observed centroid by half the radius along the ray
            t = c_obs + 0.5 * self.raycaster.radius * c_obs / np.linalg.norm(c_obs) - R @ self.raycaster.center
            T = make_T(R, t)
            roi = self.raycaster.roi(K, T, shape, 0, self.config.register_stride * 2)
            if roi is not None:
                surface = self.raycaster.render(K, T, roi)
                if len(surface.points_obj):
                    T[:3, 3] += c_obs - transform_points(T, surface.points_obj).mean(axis=0)
            out.append(T)
        return out

    def _silhouette_score(self, K: np.ndarray, depth_m: np.ndarray, region: np.ndarray, T: np.ndarray) -> float:
        """|rendered & in region & depth within inlier_m| / |rendered | in region| on a grid over both."""
        stride = self.config.register_stride
        v, u = np.nonzero(region)
        roi_r = self.raycaster.roi(K, T, depth_m.shape, self.config.roi_margin_px, stride)
        if roi_r is None:
            return 0.0
        u0 = min(roi_r.u0, int(u.min()))
        v0 = min(roi_r.v0, int(v.min()))
        u1 = max(roi_r.u0 + stride * (roi_r.cols - 1), int(u.max()))
        v1 = max(roi_r.v0 + stride * (roi_r.rows - 1), int(v.max()))
        roi = Roi(u0, v0, (u1 - u0) // stride + 1, (v1 - v0) // stride + 1, stride)
        rendered = self.raycaster.render(K, T, roi).depth
        obs = roi.crop(depth_m)
        inr = roi.crop(region)
        hit = np.isfinite(rendered)
        agree = hit & inr & (np.abs(obs - np.where(hit, rendered, 0.0)) < self.config.inlier_m)
        union = np.count_nonzero(hit | inr)
        return float(np.count_nonzero(agree) / union) if union else 0.0


def predict_constant_velocity(T_prev: np.ndarray | None, T_curr: np.ndarray) -> np.ndarray:
    """t_pred = 2 t_k - t_{k-1}, R_pred = R_k R_{k-1}^T R_k (decoupled constant velocity)."""
    if T_prev is None:
        return T_curr.copy()
    R = T_curr[:3, :3] @ T_prev[:3, :3].T @ T_curr[:3, :3]
    U, _, Vt = np.linalg.svd(R)  # re-orthonormalise against round-off
    return make_T(U @ Vt, 2.0 * T_curr[:3, 3] - T_prev[:3, 3])


def observed_points(
    depth_m: np.ndarray, K: np.ndarray, surface: VisibleSurface, dilate_cells: int, gate_m: float
) -> np.ndarray:
    """Camera-frame points of the ROI grid near the rendered silhouette and its depths (module docstring)."""
    roi = surface.roi
    obs = roi.crop(depth_m)
    rendered = surface.depth
    hit = np.isfinite(rendered)
    size = 2 * dilate_cells + 1
    near = ndimage.minimum_filter(np.where(hit, rendered, np.inf), size=size, mode="constant", cval=np.inf)
    far = ndimage.maximum_filter(np.where(hit, rendered, -np.inf), size=size, mode="constant", cval=-np.inf)
    keep = np.isfinite(near) & (obs > 0) & np.isfinite(obs) & (obs >= near - gate_m) & (obs <= far + gate_m)
    u, v = roi.pixels()
    return np.column_stack(
        [(u[keep] - K[0, 2]) * obs[keep] / K[0, 0], (v[keep] - K[1, 2]) * obs[keep] / K[1, 1], obs[keep]]
    )


def surface_agreement(depth_m: np.ndarray, K: np.ndarray, surface: VisibleSurface, T_cam_obj: np.ndarray, tol_m: float) -> float:
    """Fraction of the rendered surface points, moved to T_cam_obj, whose observed depth is within tol_m."""
    P = transform_points(T_cam_obj, surface.points_obj)
    if len(P) == 0:
        return 0.0
    uv, front = project(P, K)
    r, c, inside = surface.roi.cells(uv)
    obs = surface.roi.crop(depth_m)[r, c]
    agree = inside & front & (obs > 0) & (np.abs(obs - P[:, 2]) < tol_m)
    return float(np.count_nonzero(agree) / len(P))


def rotation_hypotheses(n_views: int, n_inplane: int) -> np.ndarray:
    """(n_views n_inplane, 3, 3) rotations R_cam_obj spread over SO(3).

    Viewing directions a_i (object frame, towards the camera) on a Fibonacci sphere; for
    each, a rotation taking a_i to the camera's -z (the camera sees that side), composed
    with n_inplane rotations about the camera's optical axis.
    """
    if n_views < 1 or n_inplane < 1:
        raise ValidationError(f"rotation hypotheses: n_views {n_views} and n_inplane {n_inplane} must be >= 1")
    k = np.arange(n_views) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / n_views)
    azimuth = np.pi * (1.0 + 5.0**0.5) * k
    dirs = np.column_stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)])
    out = []
    for a in dirs:
        R_align, _ = Rotation.align_vectors([[0.0, 0.0, -1.0]], [a])
        for theta in np.arange(n_inplane) * (2.0 * np.pi / n_inplane):
            out.append(Rotation.from_rotvec([0.0, 0.0, theta]).as_matrix() @ R_align.as_matrix())
    return np.asarray(out)
