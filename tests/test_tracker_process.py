"""The real-time tracker process: it finds and follows the object, a dead or failing child is a plain error
at once, and nothing is left behind."""
from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import time
from types import SimpleNamespace

import numpy as np
import pytest

from rigvid.drivers.descriptions.xarm7 import xarm7
from rigvid.drivers.errors import RigvidError
from rigvid.drivers.frames import look_at, make_T, pose_error
from rigvid.runtime.live_tracking import TrackerProcess, TrackerSpec
from rigvid.sim_backends.robots import robot_from_scene
from rigvid.sim_backends.scene import CameraSpec, ObjectSpec, SceneSpec

HALF = (0.06, 0.04, 0.05)  # the box's half extents (m): asymmetric, so its pose is well defined
BOX_AT = (0.05, 0.1, 0.4)


def box_mesh(half) -> tuple[np.ndarray, np.ndarray]:
    """A box's 8 corners and 12 outward-facing triangles."""
    V = np.array([[sx * half[0], sy * half[1], sz * half[2]] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    F = []
    for axis in range(3):
        for side in (0, 1):
            quad = [i for i in range(8) if (i >> (2 - axis)) & 1 == side]  # the 4 corners on this face
            a, b, c, d = quad
            tri = [(a, b, d), (a, d, c)]
            for t in tri:  # orient each triangle so its normal points out of the box
                n = np.cross(V[t[1]] - V[t[0]], V[t[2]] - V[t[0]])
                F.append(t if np.dot(n, V[t[0]]) > 0 else t[::-1])
    return V, np.array(F, dtype=np.int32)


def _scene() -> SceneSpec:
    cam = CameraSpec("test", look_at(eye=(0.35, -0.5, 0.7), target=BOX_AT), width=320, height=180, fy=187.0)
    return SceneSpec(arms=[], objects=[ObjectSpec.box("box", HALF, BOX_AT, free=False)], cameras=[cam], table=None)


@pytest.fixture
def setup():
    robot = robot_from_scene("b", _scene(), realtime=True)
    camera = robot.cameras["test"]
    V, F = box_mesh(HALF)
    # no arm in the scene: its world frame is the "base"; the tracker's arm model only predicts a held object
    spec = TrackerSpec(V, F, camera.intrinsics.K, camera.T_world_cam, xarm7())
    executive = SimpleNamespace(status=SimpleNamespace(plan_time=0.0, q=np.zeros(7)))
    yield executive, camera, spec
    robot.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_the_tracker_process_finds_the_object_and_streams_observations(setup):
    executive, camera, spec = setup
    truth = make_T(t=BOX_AT)
    guess = truth @ make_T(t=(0.01, -0.008, 0.006))
    with TrackerProcess(executive, camera, spec) as frames:
        pid = frames._proc.pid
        first = frames.register(guess)
        assert first.valid, first.reason
        assert pose_error(truth, first.T_base_obj)[0] < 0.004
        seen, t_end = [], time.monotonic() + 20.0
        while len(seen) < 5 and time.monotonic() < t_end:
            obs = frames.next(timeout_s=1.0)
            if obs is not None:
                seen.append(obs)
        assert frames.error is None
        assert len(seen) == 5 and all(o.valid for o in seen)
        assert all(pose_error(truth, o.T_base_obj)[0] < 0.004 for o in seen)
        assert np.all(np.diff([o.t for o in seen]) > 0)  # time-stamped at capture, in order
        assert frames.stats()["frames"] >= 6
    deadline = time.monotonic() + 5.0
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid)


def test_a_tracker_process_that_died_is_a_plain_error_at_once(setup):
    executive, camera, spec = setup
    with TrackerProcess(executive, camera, spec) as frames:
        assert frames.register(make_T(t=BOX_AT)).valid
        os.kill(frames._proc.pid, signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(RigvidError, match=r"tracker process is gone \(killed by signal 9\)"):
            frames.register(make_T(t=BOX_AT))
        assert time.monotonic() - t0 < 5.0  # not the register timeout (30 s)


def test_a_tracker_that_cannot_be_built_is_refused_with_its_reason(setup):
    executive, camera, spec = setup
    bad = dataclasses.replace(spec, triangles=np.zeros((0, 3), np.int32))
    with pytest.raises(RigvidError, match="tracker process did not start: .*"):
        TrackerProcess(executive, camera, bad)


def test_a_script_without_a_main_guard_can_start_a_tracker_process(tmp_path):
    # multiprocessing's spawn would re-run such a script in the child, which refuses to start a process of its own.
    script = tmp_path / "unguarded.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_tracker_process import BOX_AT, _scene, box_mesh, HALF
        from types import SimpleNamespace
        import numpy as np
        from rigvid.drivers.descriptions.xarm7 import xarm7
        from rigvid.drivers.frames import make_T
        from rigvid.runtime.live_tracking import TrackerProcess, TrackerSpec
        from rigvid.sim_backends.robots import robot_from_scene
        robot = robot_from_scene("b", _scene(), realtime=True)
        camera = robot.cameras["test"]
        spec = TrackerSpec(*box_mesh(HALF), camera.intrinsics.K, camera.T_world_cam, xarm7())
        ex = SimpleNamespace(status=SimpleNamespace(plan_time=0.0, q=np.zeros(7)))
        with TrackerProcess(ex, camera, spec) as frames:
            print("valid", frames.register(make_T(t=BOX_AT)).valid)
        robot.close()
    """))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["valid", "True"]
    assert "leaked" not in out.stderr  # the child does not claim (and unlink) the parent's shared memory
