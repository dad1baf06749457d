"""The deviation monitor: thresholds, the consecutive-frame rule, hysteresis, the last matching plan time."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rigvid.drivers.errors import ValidationError
from rigvid.drivers.frames import make_T
from rigvid.runtime.deviation import DeviationMonitor, DeviationThresholds

PLAN = make_T(t=(0.5, 0.0, 0.2))


def _off(dx: float = 0.0, deg: float = 0.0) -> np.ndarray:
    return make_T(Rotation.from_euler("z", deg, degrees=True).as_matrix(), PLAN[:3, 3] + [dx, 0.0, 0.0])


def _feed(monitor, offsets, t0=0.0):
    """Feed frames (dx, deg) at 30 Hz, plan time = frame time; returns the indices that detected."""
    hits = []
    for k, (dx, deg) in enumerate(offsets):
        t = t0 + k / 30.0
        if monitor.update(t, t, _off(dx, deg), PLAN):
            hits.append(k)
    return hits


def test_below_the_thresholds_nothing_happens():
    m = DeviationMonitor()
    assert _feed(m, [(0.029, 0.0), (0.0, 19.9), (0.029, 19.9)] * 5) == []
    assert not m.deviating


def test_one_frame_over_is_noise_two_are_a_deviation():
    m = DeviationMonitor()
    assert _feed(m, [(0, 0), (0.05, 0), (0, 0), (0, 25), (0, 0)]) == []
    m = DeviationMonitor()
    assert _feed(m, [(0, 0), (0.031, 0), (0.031, 0), (0.031, 0)]) == [2]  # the rising edge only
    m = DeviationMonitor()
    assert _feed(m, [(0, 0), (0, 21), (0, 21)]) == [2]  # rotation alone
    assert m.detections == 1 and m.deviating


def test_hysteresis_between_the_clear_and_trigger_thresholds():
    m = DeviationMonitor(DeviationThresholds(trigger_m=0.03, clear_m=0.015, min_frames=2))
    frames = [(0.04, 0), (0.04, 0), (0.025, 0), (0.02, 0), (0.025, 0), (0.01, 0), (0.025, 0), (0.01, 0), (0.01, 0),
              (0.04, 0), (0.04, 0)]
    hits = _feed(m, frames)
    # in the band (15-30 mm) the deviation stays; it clears after two frames under 15 mm; then it can trigger again
    assert hits == [1, 10]
    assert m.detections == 2


def test_the_last_matching_plan_time_is_the_last_frame_within_the_clear_thresholds():
    m = DeviationMonitor()
    m.restart(0.0)
    _feed(m, [(0.0, 0)] * 10 + [(0.02, 0), (0.04, 0), (0.05, 0)])
    assert m.deviating
    assert m.last_matched_plan_time == pytest.approx(9 / 30.0)  # frame 9; frame 10 (20 mm) did not match


def test_position_is_compared_at_the_reference_point():
    # a 10 deg turn about the origin moves a point 0.2 m away by 35 mm: a deviation there, not at the origin
    far = DeviationMonitor(reference_obj=(0.2, 0.0, 0.0))
    near = DeviationMonitor()
    frames = [(0.0, 10.0)] * 3
    assert _feed(far, frames) == [1]
    assert _feed(near, frames) == []


@pytest.mark.parametrize("kwargs, match", [
    ({"trigger_m": -0.01}, "trigger_m"),
    ({"clear_rad": float("nan")}, "clear_rad"),
    ({"clear_m": 0.05}, "must not exceed"),
    ({"min_frames": 0}, "min_frames"),
])
def test_nonsense_thresholds_are_refused(kwargs, match):
    with pytest.raises(ValidationError, match=match):
        DeviationThresholds(**kwargs)
