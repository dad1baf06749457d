"""A Kalman filter on a tracked object's 6D pose (filterpy), gated by the tracker's confidence.

State (12): position p (m), linear velocity v (m/s), a rotation vector r (rad) and angular
velocity w (rad/s), with constant-velocity dynamics and white-noise acceleration. The
orientation is R = R_ref exp(r): after every update the estimate is folded into R_ref and r
restarts at zero, so r stays small and the linear filter never meets the rotation
vector's wrap-around (a multiplicative, error-state formulation).

Gating. A measurement the tracker marked lost, or whose confidence is below
``min_confidence``, is not used: the filter only predicts. Accepted measurements get a
noise that grows as confidence falls (sigma / confidence). There is deliberately no
innovation gate: a real, sudden deviation of the object (a push, a twist in the grasp)
must reach the deviation monitor, not be filtered away as an outlier.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from scipy.spatial.transform import Rotation

from rigvid.drivers.errors import RigvidError
from rigvid.drivers.frames import make_T


@dataclass(frozen=True)
class PoseFilterConfig:
    #: Measurement noise at confidence 1 (m, rad): a little above the CPU tracker's live error.
    sigma_position_m: float = 0.002
    sigma_rotation_rad: float = np.radians(1.5)
    #: White-noise acceleration (m/s^2, rad/s^2): large enough that a sudden 5 cm / 30 deg change is
    #: through the estimate within two frames at 30 Hz (so a deviation is not smoothed away), which
    #: leaves modest smoothing (about 10 % less position and 25 % less rotation noise).
    accel_position: float = 4.0
    accel_rotation: float = 15.0
    min_confidence: float = 0.5
    #: Without an accepted measurement for longer than this (s), stop extrapolating: the object is
    #: assumed at rest where last seen, not flying off at its last velocity.
    max_coast_s: float = 0.3


class PoseFilter:
    """Filter T_a_obj measurements (any fixed frame a); :attr:`pose` is the current estimate."""

    def __init__(self, config: PoseFilterConfig = PoseFilterConfig()):
        self.config = config
        self._kf = KalmanFilter(dim_x=12, dim_z=6)
        H = np.zeros((6, 12))
        H[0:3, 0:3] = np.eye(3)
        H[3:6, 6:9] = np.eye(3)
        self._kf.H = H
        self._R_ref = np.eye(3)
        self._t: float | None = None
        self._t_accepted: float | None = None
        self.accepted = 0
        self.rejected = 0

    @property
    def initialised(self) -> bool:
        return self._t is not None

    @property
    def t(self) -> float | None:
        return self._t

    def reset(self, t: float, T_a_obj: np.ndarray) -> None:
        """Start from one pose at rest, with the measurement's uncertainty."""
        c = self.config
        self._kf.x = np.zeros(12)
        self._kf.x[0:3] = T_a_obj[:3, 3]
        self._R_ref = np.array(T_a_obj[:3, :3], dtype=float)
        self._kf.P = np.diag([c.sigma_position_m**2] * 3 + [0.05**2] * 3 + [c.sigma_rotation_rad**2] * 3 + [0.2**2] * 3)
        self._t = self._t_accepted = float(t)

    def predict_to(self, t: float) -> None:
        """Advance the estimate to time t (no measurement); velocities stop once the coast limit passes."""
        if self._t is None:
            raise RigvidError("pose filter: predict before the first measurement")
        dt = float(t) - self._t
        if dt < 0.0:
            raise RigvidError(f"pose filter: time went backwards ({t:.4f} s after {self._t:.4f} s)")
        coast_left = self.config.max_coast_s - (self._t - self._t_accepted)
        if 0.0 < coast_left < dt:
            self._predict(coast_left)
            dt -= coast_left
        if self._t - self._t_accepted >= self.config.max_coast_s - 1e-12:
            self._kf.x[3:6] = 0.0
            self._kf.x[9:12] = 0.0
        self._predict(dt)

    def _predict(self, dt: float) -> None:
        if dt <= 0.0:
            return
        F = np.eye(12)
        F[0:3, 3:6] = dt * np.eye(3)
        F[6:9, 9:12] = dt * np.eye(3)
        self._kf.predict(F=F, Q=self._process_noise(dt))
        self._t += dt

    def update(self, t: float, T_a_obj: np.ndarray, confidence: float, ok: bool = True) -> bool:
        """Fold in one tracker result at time t; returns whether it was used (the gate)."""
        if self._t is None:
            if not ok or confidence < self.config.min_confidence:
                self.rejected += 1
                return False
            self.reset(t, T_a_obj)
            self.accepted += 1
            return True
        self.predict_to(t)
        if not ok or confidence < self.config.min_confidence:
            self.rejected += 1
            return False
        c = self.config
        z = np.r_[T_a_obj[:3, 3], Rotation.from_matrix(self._R_ref.T @ T_a_obj[:3, :3]).as_rotvec()]
        scale = 1.0 / max(confidence, 1e-3)
        R = np.diag([(c.sigma_position_m * scale) ** 2] * 3 + [(c.sigma_rotation_rad * scale) ** 2] * 3)
        self._kf.update(z, R=R)
        self._fold_rotation()
        self._t_accepted = float(t)
        self.accepted += 1
        return True

    @property
    def pose(self) -> np.ndarray:
        """T_a_obj of the current estimate."""
        if self._t is None:
            raise RigvidError("pose filter: no estimate yet")
        x = self._kf.x
        return make_T(self._R_ref @ Rotation.from_rotvec(x[6:9]).as_matrix(), x[0:3].copy())

    @property
    def velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """(linear m/s, angular rad/s, in the frame of the current orientation estimate)."""
        x = self._kf.x
        return x[3:6].copy(), x[9:12].copy()

    def predicted(self, t: float) -> np.ndarray:
        """T_a_obj extrapolated to time t without changing the filter (at most ``max_coast_s`` past the last measurement)."""
        if self._t is None:
            raise RigvidError("pose filter: no estimate yet")
        dt = min(max(float(t) - self._t, 0.0), max(self.config.max_coast_s - (self._t - self._t_accepted), 0.0))
        x = self._kf.x
        R = self._R_ref @ Rotation.from_rotvec(x[6:9] + dt * x[9:12]).as_matrix()
        return make_T(R, x[0:3] + dt * x[3:6])

    def _fold_rotation(self) -> None:
        x = self._kf.x
        self._R_ref = self._R_ref @ Rotation.from_rotvec(x[6:9]).as_matrix()
        x[6:9] = 0.0

    def _process_noise(self, dt: float) -> np.ndarray:
        """Discrete white-noise acceleration on (p, v) and on (r, w), state ordered [x y z x' y' z']."""
        Q = np.zeros((12, 12))
        c = self.config
        Q[0:6, 0:6] = Q_discrete_white_noise(dim=2, dt=dt, var=c.accel_position**2, block_size=3, order_by_dim=False)
        Q[6:12, 6:12] = Q_discrete_white_noise(dim=2, dt=dt, var=c.accel_rotation**2, block_size=3, order_by_dim=False)
        return Q
