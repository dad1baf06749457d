"""Time-indexed SE(3) reference paths for the tool, sampled once at the control period.

A :class:`PosePath` holds T_base_tcp at t_k = k dt. Sampling happens before
execution, so the control loop only interpolates between two neighbouring
samples (linear in translation, geodesic in rotation) at a fractional time,
which the speed override and pauses make necessary.

Builders: :func:`linear_path` (straight line plus a constant-axis rotation,
time-optimal and jerk-limited by ruckig on the path parameter) and
:func:`spline_path` (C2 cubic spline in translation, C2 rotation spline, from
time-stamped poses such as a plan's samples).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import ruckig
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline



@dataclass(frozen=True)
class CartesianLimits:
    """TCP speed limits along a path: linear (m/s, m/s^2, m/s^3) and angular (rad/s, rad/s^2, rad/s^3)."""

    v: float = 0.25
    a: float = 1.0
    j: float = 10.0
    w: float = 1.0
    alpha: float = 4.0
    jerk_angular: float = 40.0


class PosePath:
    """Poses T_base_tcp sampled every ``dt`` seconds from t = 0 to ``duration``."""

    def __init__(self, positions: np.ndarray, rotations: np.ndarray, dt: float):
        if len(positions) < 1 or len(positions) != len(rotations):
            raise ValueError("a path needs at least one pose, with as many rotations as positions")
        self.dt = float(dt)
        self.p = np.ascontiguousarray(positions, dtype=float)
        self.R = np.ascontiguousarray(rotations, dtype=float)
        # Rotation increments between samples, in the earlier sample's frame, for geodesic interpolation.
        rel = np.einsum("kji,kjl->kil", self.R[:-1], self.R[1:])
        self._w = Rotation.from_matrix(rel).as_rotvec() if len(rel) else np.zeros((0, 3))
        self._scratch = pin.SE3.Identity()

    @property
    def n(self) -> int:
        return len(self.p)

    @property
    def duration(self) -> float:
        return (self.n - 1) * self.dt

    def pose(self, k: int) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R[k], self.p[k]
        return T

    def at(self, t: float, out: pin.SE3 | None = None) -> pin.SE3:
        """The pose at time t (clamped to the path), written into ``out`` if given (no allocation of SE3)."""
        out = self._scratch if out is None else out
        x = min(max(t / self.dt, 0.0), self.n - 1.0)
        k = min(int(x), self.n - 2) if self.n > 1 else 0
        s = x - k
        if self.n == 1 or s <= 0.0:
            out.rotation, out.translation = self.R[k], self.p[k]
            return out
        out.translation = self.p[k] + s * (self.p[k + 1] - self.p[k])
        out.rotation = self.R[k] @ pin.exp3(s * self._w[k])
        return out

    def speeds(self) -> tuple[np.ndarray, np.ndarray]:
        """Linear (m/s) and angular (rad/s) speed between consecutive samples."""
        v = np.linalg.norm(np.diff(self.p, axis=0), axis=1) / self.dt
        w = np.linalg.norm(self._w, axis=1) / self.dt
        return v, w

    def accelerations(self) -> tuple[np.ndarray, np.ndarray]:
        """Linear (m/s^2) and angular (rad/s^2) acceleration magnitudes, by second differences."""
        if self.n < 3:
            return np.zeros(1), np.zeros(1)
        a = np.linalg.norm(np.diff(self.p, n=2, axis=0), axis=1) / self.dt**2
        alpha = np.linalg.norm(np.diff(self._w, axis=0), axis=1) / self.dt**2
        return a, alpha


def linear_path(T_start: np.ndarray, T_goal: np.ndarray, dt: float, limits: CartesianLimits = CartesianLimits()) -> PosePath:
    """Straight line and constant-axis rotation from T_start to T_goal, jerk-limited in the path parameter."""
    dp = T_goal[:3, 3] - T_start[:3, 3]
    R0 = T_start[:3, :3]
    w = Rotation.from_matrix(R0.T @ T_goal[:3, :3]).as_rotvec()
    length, angle = float(np.linalg.norm(dp)), float(np.linalg.norm(w))
    if length < 1e-9 and angle < 1e-9:
        return PosePath(T_start[None, :3, 3], R0[None], dt)
    # Limits on s in [0, 1]: the tighter of the linear and angular ones.
    def lim(lin, ang):
        return min(lin / length if length > 1e-9 else np.inf, ang / angle if angle > 1e-9 else np.inf)

    inp = ruckig.InputParameter(1)
    inp.current_position, inp.target_position = [0.0], [1.0]
    inp.max_velocity = [lim(limits.v, limits.w)]
    inp.max_acceleration = [lim(limits.a, limits.alpha)]
    inp.max_jerk = [lim(limits.j, limits.jerk_angular)]
    traj = ruckig.Trajectory(1)
    ruckig.Ruckig(1).calculate(inp, traj)
    n = int(np.ceil(traj.duration / dt)) + 1
    s = np.array([traj.at_time(min(k * dt, traj.duration))[0][0] for k in range(n)])
    s[-1] = 1.0
    positions = T_start[:3, 3] + s[:, None] * dp
    rotations = R0 @ Rotation.from_rotvec(s[:, None] * w).as_matrix()
    return PosePath(positions, rotations, dt)


#: Path-parameter limits of a retrace (plan seconds per second, /s, /s^2): at most the plan's own speed.
RETRACE_RATE = (0.6, 1.5, 8.0)


def retrace_path(path: PosePath, t_from: float, t_to: float, dt: float, rate: tuple[float, float, float] = RETRACE_RATE) -> PosePath:
    """Go back (or forward) along ``path`` from plan time t_from to t_to, at rest at both ends.

    The path parameter follows a jerk-limited ruckig profile whose rate never exceeds
    ``rate[0]`` of the plan's own timing, so the retrace stays within the limits the plan
    was validated for (speeds scale with the rate, accelerations with its square plus the
    parameter's own acceleration, both smaller than at rate 1).
    """
    t_from = min(max(t_from, 0.0), path.duration)
    t_to = min(max(t_to, 0.0), path.duration)
    if abs(t_to - t_from) < 1e-9:
        T = path.at(t_from)
        return PosePath(T.translation[None].copy(), T.rotation[None].copy(), dt)
    inp = ruckig.InputParameter(1)
    inp.current_position, inp.target_position = [t_from], [t_to]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [rate[0]], [rate[1]], [rate[2]]
    traj = ruckig.Trajectory(1)
    ruckig.Ruckig(1).calculate(inp, traj)
    n = int(np.ceil(traj.duration / dt)) + 1
    taus = [traj.at_time(min(k * dt, traj.duration))[0][0] for k in range(n)]
    taus[-1] = t_to
    return resample(path, taus, dt)


def resume_path(path: PosePath, t_from: float, dt: float, ramp_s: float = 0.5) -> PosePath:
    """The rest of ``path`` from plan time t_from, starting at rest: the plan's rate eases in from 0 over ramp_s.

    The rate follows the quintic blend (zero rate and acceleration at the start), so the
    path parameter is tau(t) = t_from + ramp_s (2.5 x^4 - 3 x^5 + x^6), x = t / ramp_s,
    during the ramp and advances at the plan's own rate after it.
    """
    t_from = min(max(t_from, 0.0), path.duration)
    taus, t = [], 0.0
    while True:
        x = min(t / ramp_s, 1.0) if ramp_s > 0 else 1.0
        tau = t_from + (ramp_s * (2.5 * x**4 - 3.0 * x**5 + x**6) if x < 1.0 else 0.5 * ramp_s + (t - ramp_s))
        if tau >= path.duration:
            taus.append(path.duration)
            break
        taus.append(tau)
        t += dt
    return resample(path, taus, dt)


def slowed_path(path: PosePath, factor: float) -> PosePath:
    """The same poses, followed ``factor`` (>= 1) times slower: tau(t) = t / factor."""
    if factor < 1.0:
        raise ValueError(f"slow-down factor {factor} must be at least 1")
    n = int(np.ceil(path.duration * factor / path.dt - 1e-9)) + 1
    return resample(path, [min(k * path.dt / factor, path.duration) for k in range(n)], path.dt)


def resample(path: PosePath, taus, dt: float) -> PosePath:
    """The path's poses at plan times ``taus``, as a new path sampled every dt."""
    positions, rotations = np.empty((len(taus), 3)), np.empty((len(taus), 3, 3))
    for k, tau in enumerate(taus):
        T = path.at(tau)  # a shared scratch SE3: copy out at once
        positions[k], rotations[k] = T.translation, T.rotation
    return PosePath(positions, rotations, dt)


def spline_path(times: np.ndarray, poses: np.ndarray, dt: float) -> PosePath:
    """C2 interpolation of time-stamped poses (N x 4 x 4), resampled every dt, at rest at both ends."""
    times = np.asarray(times, dtype=float)
    if len(times) < 2:
        raise ValueError("spline_path needs at least two poses")
    t = np.arange(0.0, times[-1] - times[0] + 1e-12, dt) + times[0]
    if t[-1] < times[-1] - 1e-9:
        t = np.r_[t, times[-1]]
    positions = CubicSpline(times, poses[:, :3, 3], axis=0, bc_type="clamped")(t)
    rotations = RotationSpline(times, Rotation.from_matrix(poses[:, :3, :3]))(t).as_matrix()
    return PosePath(positions, rotations, dt)


def path_from_function(f, duration: float, dt: float) -> PosePath:
    """Sample a pose-valued function of time (returning 4x4) every dt from 0 to duration."""
    n = int(np.round(duration / dt)) + 1
    poses = np.array([f(min(k * dt, duration)) for k in range(n)])
    return PosePath(poses[:, :3, 3], poses[:, :3, :3], dt)


def quintic(s: float) -> float:
    """Smooth 0 -> 1 time scaling with zero velocity and acceleration at both ends (s clamped to [0, 1])."""
    s = min(max(s, 0.0), 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s * s)
