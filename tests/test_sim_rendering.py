"""A real-time sim camera renders in a process of its own: the same images, clear errors, nothing left behind."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from rigvid.drivers.errors import RigvidError
from rigvid.drivers.frames import look_at
from rigvid.drivers.realtime import control_cpu, process_on_control_cpu, starting_off_control_cpu
from rigvid.sim_backends.rendering import ProcessRenderer, ThreadRenderer
from rigvid.sim_backends.robots import robot_from_scene
from rigvid.sim_backends.scene import CameraSpec, GeomSpec, ObjectSpec, SceneSpec


def _scene(free_ball: bool = False) -> SceneSpec:
    cam = CameraSpec("test", look_at(eye=(0.0, -1.0, 0.4), target=(0.0, 0.0, 0.4)), width=320, height=180, fy=187.0)
    box = ObjectSpec.box("target", (0.1, 0.05, 0.1), (0.0, 0.2, 0.4), free=False)
    ball = ObjectSpec("ball", [GeomSpec("sphere", (0.05,))], pos=(0.15, 0.0, 0.35), free=free_ball)
    return SceneSpec(arms=[], objects=[box, ball], cameras=[cam], table=None)


@pytest.fixture
def robots():
    lockstep, realtime = robot_from_scene("a", _scene()), robot_from_scene("b", _scene(), realtime=True)
    yield lockstep, realtime
    lockstep.close()
    realtime.close()


def _render_pid(camera) -> int:
    return camera._renderer._children[0]._proc.pid


def test_the_render_process_gives_the_images_of_the_in_process_renderer():
    world = robot_from_scene("a", _scene(free_ball=True)).backend  # lockstep: it stays where it is put
    spec = world.index.cameras["test"]
    thread, process = (R(world.model, "test", spec.height, spec.width) for R in (ThreadRenderer, ProcessRenderer))
    try:
        seen = []
        for dz in (0.0, 0.15):  # the child renders the state it is sent, not the one it started with
            T = world.object_pose("ball")
            T[:3, 3] += (0.0, 0.0, dz)
            world.set_object_pose("ball", T)
            state = world.kinematic_state()
            (rgb_a, depth_a), (rgb_b, depth_b) = thread.render(state, True), process.render(state, True)
            assert np.array_equal(depth_a, depth_b) and np.array_equal(rgb_a, rgb_b)
            assert (depth_b > 0).any() and rgb_b.any()
            seen.append(depth_b)
        assert not np.array_equal(*seen)
        rgb, depth = process.render(state, False)
        assert np.array_equal(depth, seen[-1]) and not rgb.any()  # depth only: one render, no colour
    finally:
        thread.close()
        process.close()


def test_real_time_robots_render_in_a_child_process(robots):
    lockstep, realtime = robots
    a, b = lockstep.cameras["test"].read(), realtime.cameras["test"].read()
    assert np.array_equal(a.depth, b.depth) and (b.depth == 0).any()  # the background has no reading
    assert isinstance(realtime.cameras["test"]._renderer, ProcessRenderer)
    assert isinstance(lockstep.cameras["test"]._renderer, ThreadRenderer)


@pytest.mark.skipif(control_cpu() is None, reason="one CPU: there is no control CPU to keep off")
def test_worker_processes_start_off_the_control_cpu_and_the_control_process_can_keep_to_it(robots):
    before = os.sched_getaffinity(0)
    camera = robots[1].cameras["test"]
    camera.read()
    assert control_cpu() not in os.sched_getaffinity(_render_pid(camera))
    assert os.sched_getaffinity(0) == before
    with starting_off_control_cpu():
        assert control_cpu() not in os.sched_getaffinity(0)
    assert os.sched_getaffinity(0) == before
    started = threading.Event()
    worker = threading.Thread(target=started.wait, daemon=True)  # a thread that exists before
    worker.start()
    with process_on_control_cpu():
        assert os.sched_getaffinity(worker.native_id) == os.sched_getaffinity(0) == {control_cpu()}
        with starting_off_control_cpu():  # a worker process started from inside still keeps off it
            assert control_cpu() not in os.sched_getaffinity(0)
    assert os.sched_getaffinity(0) == os.sched_getaffinity(worker.native_id) == before
    started.set()


def test_close_ends_the_render_process_and_later_reads_are_refused(robots):
    camera = robots[1].cameras["test"]
    camera.read()
    pid = _render_pid(camera)
    camera.close()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    with pytest.raises(RigvidError, match="closed"):
        camera.read()


def test_a_render_process_that_died_is_a_plain_error(robots):
    camera = robots[1].cameras["test"]
    camera.read()
    child = camera._renderer._children[0]._proc
    os.kill(child.pid, signal.SIGKILL)
    assert child.exit_status(5.0) == "killed by signal 9"
    with pytest.raises(RigvidError, match="render process is gone"):
        camera.read()


def test_a_script_without_a_main_guard_can_use_a_real_time_camera(tmp_path):
    # multiprocessing's spawn would re-run such a script in the child; the render process never does.
    script = tmp_path / "unguarded.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {os.path.dirname(__file__)!r})
        from test_sim_rendering import _scene
        from rigvid.sim_backends.robots import robot_from_scene
        robot = robot_from_scene("b", _scene(), realtime=True)
        print("seen", int((robot.cameras["test"].read().depth > 0).sum()))
        robot.close()
    """))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("seen") == 1 and int(out.stdout.split()[-1]) > 100


def test_a_default_socket_timeout_set_by_a_library_does_not_break_the_render_process(robots):
    # The xArm SDK calls socket.setdefaulttimeout(1): sockets made after it are non-blocking underneath,
    # and a child given such a socket fails its first wait for a request.
    socket.setdefaulttimeout(1.0)
    try:
        frame = robots[1].cameras["test"].read()
        time.sleep(1.2)  # longer than the timeout, between two frames
        assert np.array_equal(robots[1].cameras["test"].read().depth, frame.depth)
    finally:
        socket.setdefaulttimeout(None)
