"""Live object tracking during execution: camera frames -> pose tracker -> Kalman filter -> observations.

:class:`LiveTracker` turns one RGB-D frame into an :class:`Observation` of the object in
the robot's base frame (T_base_obj = T_base_cam T_cam_obj), filtered by
:class:`~rigvid.runtime.pose_filter.PoseFilter`. It runs behind one of two frame sources,
which the closed-loop runner uses alike:

* :class:`TrackerProcess` (real time): the tracker lives in a child process, so it never
  competes with the control loop for the interpreter lock (ICP holds it for milliseconds
  at a time); a capture thread here reads the camera at its frame rate (a real-time sim
  camera renders in a process of its own, see sim_backends/rendering.py), hands the frames
  over in shared memory and collects the observations on a non-blocking channel. The loop
  never waits for any of it. Both child processes start off the control CPU.
* :class:`LockstepFrames` (simulation time): advances the executive one camera period,
  then captures and tracks in this process: deterministic, and as fast as the CPU allows.

Both stamp each observation with the capture time and the executive's plan time at
capture, which is what the deviation monitor compares against.
"""
from __future__ import annotations

import contextlib
import dataclasses
import inspect
import queue
import threading
import time
from dataclasses import dataclass
from multiprocessing import resource_tracker, shared_memory

import numpy as np
import pinocchio as pin
from scipy import ndimage

from rigvid.drivers.errors import RigvidError
from rigvid.drivers.frames import invert
from rigvid.drivers.child_process import ChildProcess
from rigvid.runtime.pose_filter import PoseFilter, PoseFilterConfig


@dataclass(frozen=True)
class Observation:
    t: float  # capture time on the robot's clock (s)
    plan_time: float  # the executive's plan time at capture (s)
    T_base_obj: np.ndarray  # filtered estimate
    T_base_obj_raw: np.ndarray  # the tracker's own result for this frame
    confidence: float
    valid: bool  # tracked, and accepted by the filter's confidence gate
    reason: str = ""  # why not valid
    tracker_s: float = 0.0  # time spent tracking this frame (s)
    velocity: tuple = (np.zeros(3), np.zeros(3))  # the filter's (m/s, rad/s) after this frame


class ToolKinematics:
    """T_base_tool(q) with its own pinocchio data, so it is safe off the control thread."""

    def __init__(self, description):
        self.model = description.pinocchio_model
        self.data = self.model.createData()
        self.frame = self.model.getFrameId(description.tcp_frame)

    def __call__(self, q: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return self.data.oMf[self.frame].homogeneous.copy()


class LiveTracker:
    """One object, one camera: register, then track frame by frame (not thread-safe: one caller).

    While the object is ``held``, each frame's prediction is where the tool took it since the
    last good frame (the object assumed rigid in the grasp between two frames): a fast arm
    motion, such as springing back after a push, then cannot outrun the tracker, while a slip
    in the grasp still shows, as the correction ICP makes to that prediction.
    """

    def __init__(self, tracker, K: np.ndarray, T_base_cam: np.ndarray, filter_config: PoseFilterConfig = PoseFilterConfig(),
                 tool: ToolKinematics | None = None):
        self.tracker, self.K = tracker, np.asarray(K, dtype=float)
        self.T_base_cam = np.asarray(T_base_cam, dtype=float)
        self._T_cam_base = invert(self.T_base_cam)
        self.filter = PoseFilter(filter_config)
        self.tool = tool
        # A tracker may take the caller's prediction (IcpTracker does; a FoundationPose-shaped one may not).
        self._takes_prediction = "T_pred" in inspect.signature(tracker.track).parameters
        self.held = False
        self._T_tool_obj: np.ndarray | None = None  # the object in the tool at the last good frame
        self.frames = 0
        self.valid_frames = 0

    @property
    def centre_obj(self) -> np.ndarray:
        """The model's centre in the object frame (where deviations are measured)."""
        return np.asarray(self.tracker.raycaster.center, dtype=float)

    def register(self, frame, T_base_obj_guess: np.ndarray) -> Observation:
        """Register on a frame near a known pose (the plan's object pose at the start, or the filter's prediction)."""
        T_cam_guess = self._T_cam_base @ T_base_obj_guess
        mask = self.tracker.raycaster.depth_image(self.K, T_cam_guess, frame.depth.shape) > 0
        mask = ndimage.binary_dilation(mask, iterations=4)
        t0 = time.perf_counter()
        result = self.tracker.register(frame.rgb, frame.depth, mask, self.K, T_init=T_cam_guess)
        return self._observe(frame.t, 0.0, result, time.perf_counter() - t0)

    def process(self, frame, plan_time: float, q=None) -> Observation:
        """Track one frame; ``q`` (the arm's joints at capture) gives the held object's prediction."""
        t0 = time.perf_counter()
        held = self._held_prediction(q) if self._takes_prediction else None
        if held is None:
            result = self.tracker.track(frame.rgb, frame.depth, self.K)
        else:
            result = self.tracker.track(frame.rgb, frame.depth, self.K, T_pred=self._T_cam_base @ held)
        return self._observe(frame.t, plan_time, result, time.perf_counter() - t0, q)

    def reacquire(self, frame, plan_time: float, q=None) -> Observation:
        """After a loss: register again around the best guess: where the tool holds it, else the filter's prediction."""
        guesses = [g for g in (self._held_prediction(q), self.filter.predicted(frame.t) if self.filter.initialised else None)
                   if g is not None]
        if not guesses:
            return Observation(frame.t, plan_time, np.eye(4), np.eye(4), 0.0, False, "no estimate to re-acquire from")
        best = None
        for guess in guesses:
            obs = self.register(frame, guess)
            if obs.valid or best is None:
                best = obs
            if obs.valid:
                break
        if best.valid and q is not None and self.tool is not None:
            self._T_tool_obj = invert(self.tool(q)) @ best.T_base_obj_raw
        return dataclasses.replace(best, plan_time=float(plan_time))

    def _held_prediction(self, q) -> np.ndarray | None:
        if not self.held or q is None or self.tool is None or self._T_tool_obj is None:
            return None
        return self.tool(q) @ self._T_tool_obj

    def _observe(self, t: float, plan_time: float, result, seconds: float, q=None) -> Observation:
        self.frames += 1
        T_raw = self.T_base_cam @ result.T_cam_obj
        used = self.filter.update(t, T_raw, result.score, result.ok)
        if used:
            self.valid_frames += 1
            if q is not None and self.tool is not None:
                self._T_tool_obj = invert(self.tool(q)) @ T_raw
        reason = result.reason if not result.ok else ("" if used else f"confidence {result.score:.2f} below the gate")
        if not self.filter.initialised:
            return Observation(float(t), float(plan_time), T_raw, T_raw, float(result.score), False, reason, seconds)
        return Observation(float(t), float(plan_time), self.filter.pose, T_raw, float(result.score), bool(used), reason,
                           seconds, self.filter.velocity)


@dataclass(frozen=True)
class TrackerSpec:
    """What builds a LiveTracker, in this process or a child: the object's mesh, camera, calibration, robot."""

    vertices: np.ndarray
    triangles: np.ndarray
    K: np.ndarray
    T_base_cam: np.ndarray
    description: object  # the arm's RobotDescription (for the held object's prediction)
    icp: object = None  # IcpConfig (default: the tracker's)
    filter: PoseFilterConfig = PoseFilterConfig()
    #: The CPU tracker works on depth alone: the camera may skip colour (half the sim's rendering).
    needs_color: bool = False

    def build(self) -> LiveTracker:
        from rigvid.skills.tracker import IcpConfig, IcpTracker

        tracker = IcpTracker((self.vertices, self.triangles), self.icp or IcpConfig())
        return LiveTracker(tracker, self.K, self.T_base_cam, self.filter, ToolKinematics(self.description))


class LockstepFrames:
    """Simulation time: each :meth:`next` runs the executive one camera period, then captures and tracks."""

    def __init__(self, executive, camera, live: LiveTracker, fps: float = 30.0):
        self.ex, self.camera, self.live = executive, camera, live
        self.period = 1.0 / fps
        self.dropped = 0
        self._reacquire = False

    @property
    def centre_obj(self) -> np.ndarray:
        return self.live.centre_obj

    def stats(self) -> dict:
        return {"frames": self.live.frames, "valid_frames": self.live.valid_frames, "dropped": self.dropped}

    def register(self, T_base_obj_guess: np.ndarray) -> Observation:
        return self.live.register(self.camera.read(), T_base_obj_guess)

    def set_held(self, held: bool) -> None:
        self.live.held = held

    def request_reacquire(self) -> None:
        self._reacquire = True

    def next(self, timeout_s: float | None = None) -> Observation | None:
        self.ex.run(lambda: False, timeout_s=self.period)
        frame = self.camera.read()
        status = self.ex.status
        if self._reacquire:
            self._reacquire = False
            return self.live.reacquire(frame, status.plan_time, status.q)
        return self.live.process(frame, status.plan_time, status.q)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: Shared-memory frame slots between the capture thread and the tracker process.
SLOTS = 3


class TrackerProcess:
    """Real time: the LiveTracker in a child process; frames in shared memory; :meth:`next` is non-blocking.

    Start it (it starts the child and builds the tracker there, a few seconds) before the
    control loop runs; :meth:`register` then finds the object, :meth:`start_streaming`
    starts the capture thread.
    """

    def __init__(self, executive, camera, spec: TrackerSpec, fps: float = 30.0, start_timeout_s: float = 120.0):
        self.ex, self.camera, self.period = executive, camera, 1.0 / fps
        self._color = spec.needs_color
        self._centre = 0.5 * (spec.vertices.min(axis=0) + spec.vertices.max(axis=0))
        h, w = camera.intrinsics.height, camera.intrinsics.width
        self._rgb_shm = shared_memory.SharedMemory(create=True, size=SLOTS * h * w * 3)
        self._depth_shm = shared_memory.SharedMemory(create=True, size=SLOTS * h * w * 4)
        self._rgb = np.ndarray((SLOTS, h, w, 3), np.uint8, buffer=self._rgb_shm.buf)
        self._depth = np.ndarray((SLOTS, h, w), np.float32, buffer=self._depth_shm.buf)
        self._proc = ChildProcess(__name__, "_tracker_main")  # a clean interpreter, off the control CPU
        self._conn = self._proc.conn
        self._send_lock = threading.Lock()
        self._free = list(range(SLOTS))
        self._out: queue.Queue = queue.Queue(maxsize=8)
        self._stats = {"frames": 0, "valid_frames": 0}
        self.dropped = 0
        self.error: str | None = None
        self._running = False
        self._thread: threading.Thread | None = None
        self._send((spec, self._rgb_shm.name, self._depth_shm.name, (SLOTS, h, w)))
        reply = self._recv(start_timeout_s)
        if reply[0] != "ready":
            self.close()
            raise RigvidError(f"tracker process did not start: {reply[1]}")

    @property
    def centre_obj(self) -> np.ndarray:
        return self._centre

    def stats(self) -> dict:
        return {**self._stats, "dropped": self.dropped}

    def register(self, T_base_obj_guess: np.ndarray, timeout_s: float = 30.0) -> Observation:
        slot = self._free.pop()
        t, plan_time, q = self._capture(slot)
        self._send(("register", slot, t, plan_time, q, np.asarray(T_base_obj_guess, dtype=float)))
        reply = self._recv(timeout_s)
        self._free.append(slot)
        if reply[0] != "obs":
            raise RigvidError(f"tracker process failed: {reply[1]}")
        self._stats.update(reply[3])
        return reply[2]

    def start_streaming(self) -> None:
        self._running = True
        self._thread = threading.Thread(target=self._capture_loop, name="rigvid-capture", daemon=True)
        self._thread.start()

    def set_held(self, held: bool) -> None:
        self._send(("held", bool(held)))

    def request_reacquire(self) -> None:
        self._send(("reacquire",))

    def next(self, timeout_s: float | None = 0.5) -> Observation | None:
        if self._thread is None:
            self.start_streaming()
        try:
            return self._out.get(timeout=timeout_s)
        except queue.Empty:
            return None

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._proc.alive():
            self._send(("stop",))
        self._proc.stop()
        for shm in (self._rgb_shm, self._depth_shm):
            with contextlib.suppress(FileNotFoundError):
                shm.close()
                shm.unlink()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the capture thread ---------------------------------------------------------------------
    def _capture_loop(self) -> None:
        next_t = time.monotonic()
        try:
            while self._running:
                while self._conn.poll():
                    self._take(self._conn.recv())
                if self._free:
                    slot = self._free.pop()
                    t, plan_time, q = self._capture(slot)
                    self._send(("frame", slot, t, plan_time, q))
                else:
                    self.dropped += 1  # the tracker is behind: skip this frame rather than queue it
                next_t += self.period
                delay = next_t - time.monotonic()
                if delay <= 0:
                    next_t = time.monotonic()
                elif self._conn.poll(delay):
                    continue  # a reply came early: take it, then wait out the rest of the period
        except (EOFError, OSError):
            self.error = self._gone()

    def _capture(self, slot: int):
        frame = self.camera.read(color=self._color)
        status = self.ex.status
        self._rgb[slot] = frame.rgb
        self._depth[slot] = frame.depth
        return frame.t, status.plan_time, status.q

    def _take(self, reply) -> None:
        if reply[0] == "obs":
            self._free.append(reply[1])
            self._stats.update(reply[3])
            try:
                self._out.put_nowait(reply[2])
            except queue.Full:  # the runner lags: the oldest observation goes
                with contextlib.suppress(queue.Empty):
                    self._out.get_nowait()
                self._out.put_nowait(reply[2])
        else:
            self.error = f"the tracker failed: {reply[1]}"

    def _send(self, msg) -> None:
        try:
            with self._send_lock:
                self._conn.send(msg)
        except OSError:  # the reader (a reply's wait, the runner's error check) says so in plain words
            self.error = self._gone()

    def _recv(self, timeout_s: float):
        try:
            if not self._conn.poll(timeout_s):
                return ("error", f"no reply within {timeout_s:.0f} s")
            return self._conn.recv()
        except (EOFError, OSError):
            return ("error", self._gone())

    def _gone(self) -> str:
        return f"the tracker process is gone ({self._proc.exit_status()})"


@dataclass
class _Frame:
    rgb: np.ndarray
    depth: np.ndarray
    t: float


def _tracker_main(conn) -> None:
    """The tracker process: build the LiveTracker, then answer frames until told to stop."""
    try:
        spec, rgb_name, depth_name, shape = conn.recv()
    except (EOFError, OSError):
        return
    try:
        live = spec.build()
        rgb_shm = shared_memory.SharedMemory(name=rgb_name)
        depth_shm = shared_memory.SharedMemory(name=depth_name)
        for shm in (rgb_shm, depth_shm):  # the parent owns them: this process must not unlink them when it ends
            resource_tracker.unregister(shm._name, "shared_memory")  # (before Python 3.13, attaching registers too)
        rgb = np.ndarray((*shape, 3), np.uint8, buffer=rgb_shm.buf)
        depth = np.ndarray(shape, np.float32, buffer=depth_shm.buf)
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which refuses to run
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready",))
    reacquire = False
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "stop":
            return
        if kind == "held":
            live.held = msg[1]
            continue
        if kind == "reacquire":
            reacquire = True
            continue
        slot, t, plan_time, q = msg[1:5]
        frame = _Frame(rgb[slot].copy(), depth[slot].copy(), t)
        try:
            if kind == "register":
                obs = dataclasses.replace(live.register(frame, msg[5]), plan_time=plan_time)
            elif reacquire:
                reacquire = False
                obs = live.reacquire(frame, plan_time, q)
            else:
                obs = live.process(frame, plan_time, q)
        except Exception as exc:  # noqa: BLE001 - the parent aborts the run with this
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
            continue
        conn.send(("obs", slot, obs, {"frames": live.frames, "valid_frames": live.valid_frames}))
