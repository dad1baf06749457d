"""Where a simulated camera renders: on a thread of its own, or in a process of its own.

MuJoCo's offscreen rendering here is Mesa's llvmpipe: the GPU is the CPU. A render on a
thread of the control process (even without the interpreter lock) spreads over every core
and delays the control loop's wake-ups; a real camera images on its own hardware and costs
the controller nothing. :class:`ProcessRenderer` comes closest: a child process with a
single llvmpipe thread at lower priority renders the world's kinematic state and sends
the images back. :class:`ThreadRenderer` keeps everything in this process (cheaper to start; fine
when simulation time is the clock and nothing runs in real time).

Both take a :class:`KinematicState` and return ``(rgb, depth)``; depth is MuJoCo's z-depth
in metres.
"""
from __future__ import annotations

import concurrent.futures
import contextlib
import faulthandler
import os
import threading
import weakref
from dataclasses import dataclass
from multiprocessing.connection import Connection

import mujoco
import numpy as np

from rigvid.drivers.errors import RigvidError
from rigvid.drivers.child_process import ChildProcess

#: How long the child may take to start (spawn, import MuJoCo, create the GL context) and to render.
START_TIMEOUT_S = 60.0
RENDER_TIMEOUT_S = 10.0
#: The render process's niceness: below everything else, as a camera's imaging never competes with the loop.
RENDER_NICENESS = 10


@dataclass(frozen=True)
class KinematicState:
    """What rendering needs from the world: joint positions and mocap bodies."""

    qpos: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = self.qpos, self.mocap_pos, self.mocap_quat
        mujoco.mj_kinematics(model, data)
        mujoco.mj_camlight(model, data)  # camera poses are not part of mj_kinematics


def _render(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str, color: bool, rgb_out: np.ndarray, depth_out: np.ndarray) -> None:
    if color:
        renderer.disable_depth_rendering()
        renderer.update_scene(data, camera=camera)
        renderer.render(out=rgb_out)
    renderer.enable_depth_rendering()
    renderer.update_scene(data, camera=camera)
    renderer.render(out=depth_out)
    renderer.disable_depth_rendering()


class ThreadRenderer:
    """Renders on one thread of this process (an OpenGL context belongs to one thread)."""

    def __init__(self, model: mujoco.MjModel, camera: str, height: int, width: int):
        self.model, self.camera, self.shape = model, camera, (height, width)
        self._slot = _RendererSlot(model, height, width)
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"rigvid-camera-{camera}")
        self._finalizer = weakref.finalize(self, _release_on_thread, self._pool, self._slot)

    def render(self, state: KinematicState, color: bool) -> tuple[np.ndarray, np.ndarray]:
        return self._pool.submit(self._render, state, color).result()

    def close(self) -> None:
        self._finalizer()

    def _render(self, state: KinematicState, color: bool):
        data = self._slot.data
        state.apply(self.model, data)
        rgb = (np.empty if color else np.zeros)((*self.shape, 3), np.uint8)  # depth only: no colour
        depth = np.empty(self.shape, np.float32)
        _render(self._slot.renderer, data, self.camera, color, rgb, depth)
        return rgb, depth


class _RendererSlot:
    """The renderer and its MjData, created and closed on the render thread only."""

    def __init__(self, model, height: int, width: int):
        self._args = (model, height, width)
        self._renderer: mujoco.Renderer | None = None
        self.data = mujoco.MjData(model)

    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            model, height, width = self._args
            self._renderer = mujoco.Renderer(model, height=height, width=width)
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def _release_on_thread(pool: concurrent.futures.ThreadPoolExecutor, slot: _RendererSlot) -> None:
    """Close the renderer on its own thread, then let the thread go (at interpreter exit: nothing to do)."""
    with contextlib.suppress(RuntimeError, concurrent.futures.TimeoutError):
        pool.submit(slot.close).result(timeout=5.0)
    pool.shutdown(wait=False)


class ProcessRenderer:
    """Renders in a child process, started on the first render."""

    def __init__(self, model: mujoco.MjModel, camera: str, height: int, width: int):
        self.model, self.camera, self.shape = model, camera, (height, width)
        self._lock = threading.Lock()
        self._children: list[_Child] = []  # none until the first render, then one
        self._finalizer = weakref.finalize(self, _stop_all, self._children)

    def render(self, state: KinematicState, color: bool) -> tuple[np.ndarray, np.ndarray]:
        with self._lock:
            if not self._finalizer.alive:
                raise RigvidError(f"camera {self.camera!r}: its render process is closed")
            if not self._children:
                self._children.append(_Child(self.model, self.camera, self.shape))
            return self._children[0].render(state, color)

    def close(self) -> None:
        with self._lock:
            self._finalizer()


def _stop_all(children: list) -> None:
    for child in children:
        child.stop()


class _Child:
    """One render process; images come back as raw bytes."""

    def __init__(self, model: mujoco.MjModel, camera: str, shape: tuple[int, int]):
        self.shape = shape
        self._proc = ChildProcess(__name__, "_render_main")
        self._conn = self._proc.conn
        try:
            self._conn.send((camera, shape))
            self._conn.send_bytes(_model_bytes(model))
            self._reply(START_TIMEOUT_S, "start")
        except (RigvidError, OSError) as exc:
            self.stop()
            raise RigvidError(f"camera {camera!r}: {exc}") from exc

    def render(self, state: KinematicState, color: bool) -> tuple[np.ndarray, np.ndarray]:
        rgb = (np.empty if color else np.zeros)((*self.shape, 3), np.uint8)
        depth = np.empty(self.shape, np.float32)
        try:
            self._conn.send((state, color))
            self._reply(RENDER_TIMEOUT_S, "render")
            for image in (rgb, depth) if color else (depth,):
                self._conn.recv_bytes_into(memoryview(image).cast("B"))
        except (EOFError, OSError) as exc:
            raise RigvidError(f"the render process is gone ({exc})") from exc
        return rgb, depth

    def _reply(self, timeout_s: float, what: str) -> None:
        try:
            if not self._conn.poll(timeout_s):
                raise RigvidError(f"the render process did not {what} within {timeout_s:.0f} s")
            reply = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise RigvidError(f"the render process is gone ({self._proc.exit_status()})") from exc
        if reply[0] != "ok":
            raise RigvidError(f"the render process failed: {reply[1]}")

    def stop(self) -> None:
        self._proc.stop()


def _model_bytes(model: mujoco.MjModel) -> np.ndarray:
    """The model as MuJoCo's binary file: ten times quicker to write than a pickle, which holds
    the interpreter lock (and so the control loop) for its whole run."""
    buffer = np.empty(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer


def _render_main(conn: Connection) -> None:
    """The render process (started off the control CPU): one llvmpipe thread, at low priority."""
    faulthandler.enable()  # a crash in the GL driver leaves a traceback on stderr
    os.environ.setdefault("LP_NUM_THREADS", "1")  # read by Mesa when the GL context is created, below
    with contextlib.suppress(OSError):
        os.nice(RENDER_NICENESS)
    try:
        camera, (h, w) = conn.recv()
        model = mujoco.MjModel.from_binary_path("model.mjb", {"model.mjb": conn.recv_bytes()})
        rgb, depth = np.empty((h, w, 3), np.uint8), np.empty((h, w), np.float32)
        data = mujoco.MjData(model)
        renderer = mujoco.Renderer(model, height=h, width=w)
    except EOFError:
        return
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ok",))
    try:
        while True:
            try:
                state, color = conn.recv()
            except (EOFError, OSError):
                return
            try:
                state.apply(model, data)
                _render(renderer, data, camera, color, rgb, depth)
            except Exception as exc:  # noqa: BLE001 - the parent raises it
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
                continue
            conn.send(("ok",))
            for image in (rgb, depth) if color else (depth,):
                conn.send_bytes(memoryview(image).cast("B"))  # flat: send_bytes counts a view's first axis only
    finally:
        renderer.close()
