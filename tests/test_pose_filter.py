"""The Kalman filter on tracked poses: convergence, following motion and sudden changes, the confidence gate."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigvid.drivers.errors import RigvidError
from rigvid.drivers.frames import make_T, pose_error
from rigvid.runtime.pose_filter import PoseFilter, PoseFilterConfig

DT = 1.0 / 30.0


def _pose(t: float, v=(0.1, 0.0, 0.05), w=(0.0, 0.0, 0.5)) -> np.ndarray:
    """Constant linear (m/s) and angular (rad/s) velocity from a base pose."""
    R0 = Rotation.from_euler("xyz", [0.3, -0.2, 2.9])  # near pi about one axis: no wrap-around trouble
    return make_T((Rotation.from_rotvec(np.asarray(w) * t) * R0).as_matrix(), np.array([0.4, 0.1, 0.2]) + np.asarray(v) * t)


def _noisy(T: np.ndarray, rng, sigma_m=0.001, sigma_rad=np.radians(0.5)) -> np.ndarray:
    dR = Rotation.from_rotvec(rng.normal(scale=sigma_rad, size=3)).as_matrix()
    return make_T(dR @ T[:3, :3], T[:3, 3] + rng.normal(scale=sigma_m, size=3))


def test_filter_follows_constant_motion_with_less_noise_than_the_measurements():
    rng = np.random.default_rng(0)
    f = PoseFilter()
    raw, filt, velocity = [], [], []
    for k in range(120):
        t = k * DT
        z = _noisy(_pose(t), rng)
        assert f.update(t, z, 0.95)
        if k >= 30:
            raw.append(pose_error(_pose(t), z))
            filt.append(pose_error(_pose(t), f.pose))
            velocity.append(f.velocity[0])
    raw, filt = np.array(raw), np.array(filt)
    # tuned for responsiveness (see the next test), so the smoothing is modest but real
    assert filt[:, 0].mean() < 0.95 * raw[:, 0].mean()
    assert filt[:, 1].mean() < 0.8 * raw[:, 1].mean()
    assert np.allclose(np.mean(velocity, axis=0), [0.1, 0.0, 0.05], atol=0.01)  # unbiased (noisy frame to frame)


def test_a_sudden_change_reaches_the_estimate_within_two_frames():
    f = PoseFilter()
    for k in range(30):
        f.update(k * DT, _pose(0.0, v=(0, 0, 0), w=(0, 0, 0)), 1.0)
    jumped = make_T(Rotation.from_euler("y", 30, degrees=True).as_matrix() @ _pose(0.0, (0, 0, 0), (0, 0, 0))[:3, :3],
                    _pose(0.0, (0, 0, 0), (0, 0, 0))[:3, 3] + [0.05, 0.0, 0.0])
    f.update(30 * DT, jumped, 1.0)
    f.update(31 * DT, jumped, 1.0)
    dpos, drot = pose_error(jumped, f.pose)
    assert dpos < 0.01 and drot < np.radians(6.0)  # most of the 5 cm / 30 deg step is through after two frames


def test_the_confidence_gate_keeps_bad_frames_out():
    f = PoseFilter(PoseFilterConfig(min_confidence=0.5))
    T0 = _pose(0.0, (0, 0, 0), (0, 0, 0))
    for k in range(10):
        f.update(k * DT, T0, 0.9)
    far = make_T(T0[:3, :3], T0[:3, 3] + [0.3, 0.0, 0.0])
    assert not f.update(10 * DT, far, 0.2)  # low confidence
    assert not f.update(11 * DT, far, 0.9, ok=False)  # the tracker said lost
    assert pose_error(T0, f.pose)[0] < 1e-3
    assert f.rejected == 2 and f.accepted == 10


def test_coasting_stops_after_the_limit():
    f = PoseFilter(PoseFilterConfig(max_coast_s=0.3))
    for k in range(30):
        f.update(k * DT, _pose(k * DT), 1.0)
    last = f.pose
    f.predict_to(29 * DT + 2.0)  # two seconds without a measurement
    moved = np.linalg.norm(f.pose[:3, 3] - last[:3, 3])
    assert moved < 0.1 * 0.3 + 0.01  # at most the coast limit's worth of motion, not 2 s of it
    assert np.allclose(f.velocity[0], 0.0)
    assert np.linalg.norm(f.predicted(29 * DT + 5.0)[:3, 3] - f.pose[:3, 3]) < 1e-9


def test_time_must_not_run_backwards_and_the_first_measurement_must_pass_the_gate():
    f = PoseFilter()
    assert not f.update(0.0, _pose(0.0), 0.1)
    assert not f.initialised
    with pytest.raises(RigvidError, match="no estimate"):
        _ = f.pose
    f.update(1.0, _pose(0.0), 0.9)
    with pytest.raises(RigvidError, match="backwards"):
        f.update(0.5, _pose(0.0), 0.9)
