"""The executive: the one fixed-rate loop that owns an arm.

Every period it reads the arm's state, takes commands from a non-blocking
channel, computes the next joint-position command for the current activity, has
the safety supervisor check it and writes it. Deadlines are absolute (t0 + k *
period from the robot's clock), so the loop does not drift; a late tick is
counted as a deadline miss, never hidden. Everyone else (CLI, planner, tracker,
pendant) only puts commands on the channel and reads the published
:class:`Status`.

Activities and states::

    IDLE ──move_joints──▶ MOVING ──(done)──▶ IDLE
    IDLE ──execute──────▶ EXECUTING ──(end of path, settled)──▶ IDLE
    IDLE ──execute(backtrack=True)──▶ BACKTRACKING (a path like any other, shown as a recovery) ──▶ IDLE
    IDLE ──stream───────▶ MOVING (toward streamed targets; stale stream ▶ HOLDING)
    MOVING/EXECUTING ──pause──▶ PAUSED ──resume──▶ MOVING/EXECUTING
    PAUSED ──step(s)──▶ MOVING/EXECUTING for s seconds ──▶ PAUSED
    MOVING/EXECUTING/PAUSED/HOLDING ──abort──▶ IDLE (after a controlled stop)
    MOVING/EXECUTING ──hold / stale tracker──▶ HOLDING ──resume / fresh data──▶ MOVING/EXECUTING
    any ──protective_stop / supervisor / watchdog──▶ PROTECTIVE_STOP (category 2) ──reset──▶ IDLE
    any ──estop──▶ ESTOP (category 1: fastest stop within limits, then drives off) ──reset──▶ IDLE
    any ──driver error / non-finite command──▶ FAULT (arm stopped, nothing sent) ──reset──▶ IDLE

IDLE, PAUSED, HOLDING and a completed PROTECTIVE_STOP hold position. Controlled
stops are ruckig stop trajectories: in joint space for joint moves and e-stops,
on the path parameter for Cartesian execution (the tool stops on its path).

Watchdogs: a frozen driver timestamp, or a run of consecutive deadline misses,
starts a protective stop; a stale stream of targets holds; a stale tracker holds
a closed-loop execution until fresh poses arrive.
"""
from __future__ import annotations

import collections
import enum
import gc
import queue
import sys
import threading
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from rigvid.drivers.description import RobotDescription
from rigvid.drivers.errors import RigvidError
from rigvid.drivers.hal import Arm, Clock
from rigvid.runtime.ik import IKConfig, IKServo, IKStatus
from rigvid.runtime.loop_stats import LoopStats
from rigvid.runtime.motion import MIN_SPEED_SCALE, JointMotion, MotionResult, PathTimer
from rigvid.runtime.safety import SupervisedArm, Supervisor, Verdict
from rigvid.runtime.safety_config import SafetyConfig, load_safety_config
from rigvid.runtime.trajectory.path import PosePath


class State(str, enum.Enum):
    IDLE = "idle"
    MOVING = "moving"
    EXECUTING = "executing"
    BACKTRACKING = "backtracking"
    PAUSED = "paused"
    HOLDING = "holding"
    PROTECTIVE_STOP = "protective_stop"
    FAULT = "fault"
    ESTOP = "estop"


_STOPS = (State.PROTECTIVE_STOP, State.FAULT, State.ESTOP)
_MOTION = (State.MOVING, State.EXECUTING, State.BACKTRACKING)
#: The interpreter's thread switch interval while a loop runs (s).
SWITCH_INTERVAL_S = 0.0005


@dataclass(frozen=True)
class ExecutiveConfig:
    rate_hz: float | None = None  # default: the arm's control rate
    ik: IKConfig = field(default_factory=IKConfig)
    #: Manual (teach) mode: the supervisor limits TCP speed to the safety config's manual speed.
    manual: bool = False
    #: No automatic garbage collection while the loop thread runs (see _pause_gc): for a run of a
    #: plan. A server that runs for hours keeps it, so cyclic garbage cannot pile up.
    pause_gc: bool = True
    #: Time for the path speed to ramp between 0 and full (s): pauses, resumes and stops along the path.
    path_ramp_s: float = 0.25
    #: A path must start within this distance of the current tool pose (m, rad).
    path_start_tolerance: tuple[float, float] = (0.005, np.radians(3.0))
    #: End of a path: settled when the commanded pose is this close and joints this slow (m, rad, rad/s).
    settle_tolerance: tuple[float, float, float] = (1e-4, 1e-3, 0.01)
    settle_timeout_s: float = 2.0
    #: Joint speed (rad/s) below which an arm counts as at rest.
    rest_speed: float = 0.005
    #: Watchdogs.
    stale_state_ticks: int = 5  # driver timestamp frozen this many ticks -> protective stop
    max_consecutive_misses: int = 5  # deadline misses in a row -> protective stop
    stream_timeout_s: float = 0.1  # no fresh streamed target -> hold
    tracker_timeout_s: float = 0.3  # no fresh tracked pose in closed loop -> hold
    realtime_priority: int = 80
    #: CPU for the loop thread; default: the last CPU when there are several (see realtime.py).
    cpu: int | None = None


@dataclass(frozen=True)
class Status:
    """A snapshot the loop publishes every tick; safe to read from any thread."""

    state: State
    activity: str | None
    at_rest: bool
    t: float
    q: np.ndarray
    dq: np.ndarray
    q_cmd: np.ndarray
    plan_time: float
    plan_duration: float
    speed: float
    ik_status: IKStatus
    condition: float
    message: str


@dataclass
class TrackingError:
    """Running statistics of measured tool pose vs reference during path execution."""

    n: int = 0
    sum_sq_pos: float = 0.0
    sum_sq_rot: float = 0.0
    max_pos: float = 0.0
    max_rot: float = 0.0

    def add(self, pos: float, rot: float) -> None:
        self.n += 1
        self.sum_sq_pos += pos * pos
        self.sum_sq_rot += rot * rot
        self.max_pos = max(self.max_pos, pos)
        self.max_rot = max(self.max_rot, rot)

    def merge(self, other: "TrackingError") -> None:
        self.n += other.n
        self.sum_sq_pos += other.sum_sq_pos
        self.sum_sq_rot += other.sum_sq_rot
        self.max_pos = max(self.max_pos, other.max_pos)
        self.max_rot = max(self.max_rot, other.max_rot)

    def summary(self) -> dict:
        n = max(self.n, 1)
        return {
            "rms_pos_err_mm": round(float(np.sqrt(self.sum_sq_pos / n)) * 1e3, 3),
            "max_pos_err_mm": round(self.max_pos * 1e3, 3),
            "rms_rot_err_deg": round(float(np.degrees(np.sqrt(self.sum_sq_rot / n))), 3),
            "max_rot_err_deg": round(float(np.degrees(self.max_rot)), 3),
            "samples": self.n,
        }


_gc_pauses = 0
_gc_lock = threading.Lock()


def _pause_gc() -> None:
    """No automatic garbage collection while a real-time loop runs in this process.

    A collection holds the interpreter lock from start to end; measured during closed-loop
    runs here, young-generation passes took up to 40 ms when the collecting thread was
    preempted mid-pass, and the control thread waited out every one (watchdog stops). Reference
    counting still frees everything acyclic; cycles wait for :func:`_resume_gc`. What exists
    now (models, libraries) lives as long as the loop: frozen, no pass ever scans it again.
    """
    global _gc_pauses
    with _gc_lock:
        if _gc_pauses == 0:
            gc.collect()
            gc.freeze()
            gc.disable()
        _gc_pauses += 1


def _resume_gc() -> None:
    global _gc_pauses
    with _gc_lock:
        _gc_pauses -= 1
        if _gc_pauses == 0:
            gc.unfreeze()
            gc.enable()


class Executive:
    def __init__(
        self,
        arm: Arm,
        clock: Clock,
        description: RobotDescription,
        config: ExecutiveConfig = ExecutiveConfig(),
        safety: SafetyConfig | None = None,
        log=None,
    ):
        self.clock, self.description, self.config = clock, description, config
        self.rate_hz = config.rate_hz or arm.control_rate_hz
        self.period = 1.0 / self.rate_hz
        if not isinstance(arm, SupervisedArm):  # the loop never talks to an unsupervised driver
            safety = safety or load_safety_config(description)
            arm = SupervisedArm(arm, Supervisor(description, safety, self.period, manual=config.manual))
        self.arm = arm
        self.supervisor = arm.supervisor
        self.log = log
        limits = arm.limits  # the robot's limits narrowed by the safety configuration
        self.limits = limits
        self.model = description.pinocchio_model
        self._fk_data = self.model.createData()
        self._tcp_id = self.model.getFrameId(description.tcp_frame)
        self.ik = IKServo(self.model, description.tcp_frame, limits, self.period, config.ik)
        self.motion = JointMotion(limits, self.period)
        self.timer = PathTimer(self.period, config.path_ramp_s)
        self.stats = LoopStats(self.period)
        self.tracking = TrackingError()
        self.events: collections.deque = collections.deque(maxlen=256)
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._running = False
        self._tick_hook = None  # tests and fault injection: a callable run inside each tick
        # loop state
        n = limits.dof
        self.state = State.IDLE
        self.activity: str | None = None  # "move", "path", "stream" or "estop" while in progress
        self._aborting = False
        self._step_until: float | None = None
        self.q, self.dq = np.zeros(n), np.zeros(n)
        self.q_cmd, self.q_hold = np.zeros(n), np.zeros(n)
        self._q_cmd_prev, self._dq_cmd, self._ddq_cmd, self._q_ref = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
        self.speed = 1.0  # operator's override
        self._path: PosePath | None = None
        self._path_state = State.EXECUTING  # or BACKTRACKING: the state of the current path while it moves
        self._settle_t = 0.0
        self._q_posture = description.home_q.copy()
        self._ik_status = IKStatus.OK
        self._message = ""
        self._target = pin.SE3.Identity()
        self._ref = pin.SE3.Identity()
        self._last_state_t: float | None = None
        self._frozen_ticks = 0
        self._stream_t = -np.inf
        self._require_tracker = False
        self._tracker_t = -np.inf
        self._deadline = 0.0
        self._started = False
        self.commands_sent = 0
        self._corrupted = False
        self.status: Status | None = None
        self._sync_to_arm()

    # ------------------------------------------------------------------ client API (any thread)
    def move_joints(self, q_target) -> None:
        q_target = np.asarray(q_target, dtype=float)
        self._check_joint_target(q_target)
        self._commands.put(("move", q_target))

    def execute(self, path: PosePath, require_tracker: bool = False, backtrack: bool = False) -> None:
        """Follow a tool path; with ``require_tracker`` the path holds whenever tracked poses go stale.

        ``backtrack`` marks a recovery move back along an executed path: the state is then
        BACKTRACKING instead of EXECUTING; everything else is the same.
        """
        if abs(path.dt - self.period) > 1e-9:
            raise RigvidError(f"path sampled every {path.dt * 1e3:.3f} ms, the loop runs every {self.period * 1e3:.3f} ms")
        self._commands.put(("path", (path, require_tracker, backtrack)))

    def stream(self, q_target) -> None:
        """Stream a joint target (jogging, teleoperation); it must be refreshed within stream_timeout_s."""
        q_target = np.asarray(q_target, dtype=float)
        self._check_joint_target(q_target)
        self._commands.put(("stream", q_target))

    def tracker_update(self, t: float) -> None:
        """A fresh tracked object pose arrived (closed-loop watchdog heartbeat), at clock time t."""
        self._commands.put(("tracker", float(t)))

    def object_observed(self, t: float, pose7, confidence: float, valid: bool) -> None:
        """A tracked object pose T_base_obj = [x, y, z, qx, qy, qz, qw] captured at clock time t: logged;
        a valid one is also the closed loop's heartbeat."""
        self._commands.put(("object", (float(t), [float(v) for v in pose7], float(confidence), bool(valid))))

    def pause(self) -> None:
        self._commands.put(("pause", None))

    def resume(self) -> None:
        self._commands.put(("resume", None))

    def step(self, seconds: float) -> None:
        self._commands.put(("step", float(seconds)))

    def abort(self) -> None:
        self._commands.put(("abort", None))

    def hold(self) -> None:
        self._commands.put(("hold", None))

    def set_speed(self, scale: float) -> None:
        if not 0.0 < scale <= 1.0:
            raise RigvidError(f"speed override {scale} outside (0, 1]")
        self._commands.put(("speed", float(scale)))

    def protective_stop(self, reason: str) -> None:
        self._commands.put(("protective_stop", reason))

    def estop(self, reason: str = "e-stop") -> None:
        self._commands.put(("estop", reason))

    def reset(self) -> None:
        self._commands.put(("reset", None))

    # ------------------------------------------------------------------ running the loop
    def start(self) -> None:
        """Run the loop in its own thread (real-time priority when the OS allows)."""
        if self._thread is not None:
            raise RigvidError("executive already running")
        self._running = True
        self._gc_paused = self.config.pause_gc
        if self._gc_paused:
            _pause_gc()
        else:  # what exists now lives as long as the loop: no full pass scans it again
            gc.collect()
            gc.freeze()
        # A thread that wakes up waits for the interpreter lock until the running thread yields it, by
        # default every 5 ms: longer than a 4 ms period. Ask busy threads (a live tracker) to yield sooner.
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, SWITCH_INTERVAL_S))
        self._thread = threading.Thread(target=self._thread_main, name="rigvid-executive", daemon=True)
        self._thread.start()

    def shutdown(self, timeout: float = 2.0) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout)
            self._thread = None
            if self._gc_paused:
                _resume_gc()
            else:
                gc.unfreeze()
            sys.setswitchinterval(self._switch_interval)

    def _thread_main(self) -> None:
        from rigvid.drivers.realtime import control_cpu, make_current_thread_realtime

        cpu = self.config.cpu if self.config.cpu is not None else control_cpu()
        for note in make_current_thread_realtime(self.config.realtime_priority, cpu):
            self._event("realtime", note)
        self.run(lambda: not self._running)

    def run(self, until, timeout_s: float | None = None) -> bool:
        """Run ticks on the calling thread until ``until()`` is true; False on timeout.

        With a timeout T, the ticks run are those whose deadlines fall in (now, now + T] of the
        robot's clock, so ``run(lambda: False, timeout_s=period)`` runs exactly one tick.
        """
        self._ensure_started()
        t_end = None if timeout_s is None else self.clock.now() + timeout_s
        while not until():
            if t_end is not None and self._deadline > t_end + 1e-9:
                return False
            self._cycle()
        return True

    def idle(self) -> bool:
        """No command waiting and no activity: the last one ended (IDLE or a stop state)."""
        return self._commands.empty() and self.activity is None and self.state not in _MOTION

    def wait_idle(self, timeout_s: float) -> bool:
        """Lockstep helper: run until the current activity ends (IDLE or a stop state)."""
        return self.run(self.idle, timeout_s)

    def _sync_to_arm(self) -> None:
        """Start from where the arm is: hold its measured position (the arm must be connected)."""
        state = self.arm.read_state()
        self.q[:], self.dq[:] = state.q, state.dq
        self.q_cmd[:] = state.q
        self.q_hold[:] = state.q
        self._q_cmd_prev[:] = state.q
        self._dq_cmd[:] = 0.0
        self._ddq_cmd[:] = 0.0
        self.arm.resync()
        self._publish()

    def _ensure_started(self) -> None:
        if not self._started:
            self._deadline = self.clock.now() + self.period
            self._started = True

    def _cycle(self) -> None:
        """Wait for the next absolute deadline, then tick; overruns count as misses."""
        self.clock.sleep_until(self._deadline)
        self.stats.record_wake(self.clock.now(), self._deadline)
        self.tick()
        self._deadline += self.period
        late = self.clock.now() - self._deadline
        if late > 0.0:
            missed = int(late // self.period) + 1
            self.stats.record_miss(missed)
            self._deadline += (missed - 1) * self.period  # skip the periods already gone, keep the phase
            if self.stats.consecutive_misses >= self.config.max_consecutive_misses:
                self._protective(f"watchdog: {self.stats.consecutive_misses} consecutive deadline misses (limit {self.config.max_consecutive_misses})")
        else:
            self.stats.record_on_time()

    # ------------------------------------------------------------------ one tick
    def tick(self) -> None:
        if self._tick_hook is not None:
            self._tick_hook(self)
        stopped = self.state == State.FAULT or (self.state == State.ESTOP and self.activity is None)
        try:
            state = self.arm.read_state()
        except Exception as exc:  # a driver failure must stop the arm, not the program
            if not stopped:
                self._fault(f"reading the arm failed: {exc}")
            else:
                self._drain_commands()
                self._publish()
            return
        self.q[:], self.dq[:] = state.q, state.dq
        if stopped:  # keep reporting the arm, never command it
            self._drain_commands()
            self._publish()
            return
        self._watch_state_clock(state.t)
        self._drain_commands()
        if self.state == State.FAULT or (self.state == State.ESTOP and self.activity is None):
            self._publish()
            return
        self._check_step()
        self._watch_stream_and_tracker()
        if self.activity in ("move", "stream", "estop"):
            self._tick_move()
        elif self.activity == "path":
            self._tick_path()
        else:
            self.q_cmd[:] = self.q_hold
        if self.state == State.ESTOP and self.activity is None:
            self._publish()  # the e-stop has just brought the arm to rest: no further commands
            return
        self._write()
        self._publish()

    def corrupt_reference(self) -> None:
        """Fault injection (simulation): from now on the activity's commands are NaN, as from a corrupted reference."""
        self._corrupted = True

    def _write(self) -> None:
        if self._corrupted:
            self.q_cmd[:] = np.nan
        self._q_ref[:] = self.q_cmd  # what the activity asked for, before the supervisor
        try:
            verdict = self.arm.write_position(self.q_cmd, self.clock.now())
        except Exception as exc:
            self._fault(f"commanding the arm failed: {exc}")
            return
        if verdict != Verdict.FAULT:
            self.commands_sent += 1
        if verdict != Verdict.OK:
            d = self.supervisor.last
            if self.log is not None:
                self.log.record_supervisor(d.t, d.check, d.value, d.limit, "clamp" if verdict == Verdict.CLAMPED else "stop", d.message)
            if verdict == Verdict.FAULT:
                self._fault(f"supervisor: {d.message}")
                return
            if verdict == Verdict.STOP:
                self._protective(f"supervisor: {d.message}")
            self._resync_to_sent()
        np.subtract(self.q_cmd, self._q_cmd_prev, out=self._ddq_cmd)
        self._ddq_cmd /= self.period
        self._ddq_cmd -= self._dq_cmd
        self._ddq_cmd /= self.period
        np.subtract(self.q_cmd, self._q_cmd_prev, out=self._dq_cmd)
        self._dq_cmd /= self.period
        self._q_cmd_prev[:] = self.q_cmd
        if self.log is not None:
            self.log.record_tick(self.clock.now(), self.state.value, self.timer.tau, self._q_ref, self.q_cmd, self.q, self.dq, self._tcp7(), int(self._ik_status))

    def _resync_to_sent(self) -> None:
        """The arm got the supervisor's command, not the activity's: continue from what was sent."""
        sent = self.supervisor.q_safe
        dq = (sent - self._q_cmd_prev) / self.period
        self.q_cmd[:] = sent
        if self.activity in ("move", "stream", "estop"):
            zero = np.zeros_like(sent)
            if self.motion.stopping:
                self.motion.stop(sent, dq, zero)
            else:
                self.motion.start(sent, dq, zero, self.motion.target)
        elif self.activity == "path":
            self.ik.dq_prev[:] = sent - self._q_cmd_prev

    def _tcp7(self) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self._fk_data, self.q)
        T = self._fk_data.oMf[self._tcp_id]
        return np.r_[T.translation, pin.Quaternion(T.rotation).coeffs()]

    def _tick_move(self) -> None:
        m = self.motion
        res = m.update()
        self.q_cmd[:] = m.q
        if res == MotionResult.ERROR:
            self._protective(f"joint motion failed to plan from q={np.round(m.q, 4).tolist()}")
            return
        if res == MotionResult.FINISHED:
            self.q_hold[:] = m.q
            if self.activity == "estop":
                self._estop_at_rest()
            elif m.stopping:
                self._came_to_rest()
            elif self.activity == "move":
                self._finish(f"move done, at {np.round(m.q, 4).tolist()}")

    def _tick_path(self) -> None:
        cfg, path, timer = self.config, self._path, self.timer
        moving = self.state == self._path_state
        want = self.speed if moving else 0.0
        if want != timer.target:
            timer.set_rate(want)
        timer.update()
        tau = min(timer.tau, path.duration)
        # Look one tick ahead: the command written now is reached by the arm one period later.
        path.at(tau + timer.sigma * self.period, self._target)
        self._ik_status = self.ik.step(self.q_cmd, self._target, self._q_posture)
        self.q_cmd += self.ik.dq
        self._record_tracking(path, tau)
        if timer.sigma <= 1e-9 and not moving:
            if np.max(np.abs(self.ik.dq)) < cfg.rest_speed * self.period:
                self.q_hold[:] = self.q_cmd
                self._came_to_rest()
            return
        if tau >= path.duration and moving:
            self._settle_t += self.period
            dpos, drot = self._tool_error(self.q_cmd, self._target)
            pos_tol, rot_tol, v_tol = cfg.settle_tolerance
            settled = dpos < pos_tol and drot < rot_tol and np.max(np.abs(self.dq)) < v_tol
            if settled or self._settle_t >= cfg.settle_timeout_s:
                self.q_hold[:] = self.q_cmd
                self._finish(f"path done{'' if settled else ' (settle timeout)'}: {self.tracking.summary()}")

    def _record_tracking(self, path: PosePath, tau: float) -> None:
        if self.state != self._path_state:
            return
        # The state measured now answers to the command of the previous tick, which aimed at the
        # reference for this instant (one tick of lookahead): compare at the same time.
        ref = path.at(tau, self._ref)
        dpos, drot = self._tool_error(self.q, ref)
        self.tracking.add(dpos, drot)

    def _tool_error(self, q: np.ndarray, T_ref: pin.SE3) -> tuple[float, float]:
        pin.framesForwardKinematics(self.model, self._fk_data, q)
        T = self._fk_data.oMf[self._tcp_id]
        return float(np.linalg.norm(T.translation - T_ref.translation)), float(np.linalg.norm(pin.log3(T.rotation.T @ T_ref.rotation)))

    def tool_pose(self, q: np.ndarray | None = None) -> np.ndarray:
        """T_base_tcp at q (default: the measured configuration)."""
        pin.framesForwardKinematics(self.model, self._fk_data, self.q if q is None else q)
        return self._fk_data.oMf[self._tcp_id].homogeneous.copy()

    # ------------------------------------------------------------------ watchdogs
    def _watch_state_clock(self, t: float) -> None:
        if self._last_state_t is not None and t <= self._last_state_t:
            self._frozen_ticks += 1
            if self._frozen_ticks == self.config.stale_state_ticks:
                self._protective(f"watchdog: driver state is stale (timestamp frozen at {t:.3f} s for {self._frozen_ticks} ticks)")
        else:
            self._frozen_ticks = 0
        self._last_state_t = t

    def _watch_stream_and_tracker(self) -> None:
        now = self.clock.now()
        if self.activity == "stream" and self.state == State.MOVING and now - self._stream_t > self.config.stream_timeout_s:
            self.motion.stop()
            self._transition(State.HOLDING, f"watchdog: no fresh target for {now - self._stream_t:.2f} s; holding")
        if self._require_tracker and self.activity == "path":
            stale = now - self._tracker_t > self.config.tracker_timeout_s
            if stale and self.state == self._path_state:
                self._transition(State.HOLDING, f"watchdog: tracked object pose is stale ({now - self._tracker_t:.2f} s old); holding")
            elif not stale and self.state == State.HOLDING and self._message.startswith("watchdog: tracked"):
                self._continue_activity("tracker fresh again: resuming")

    # ------------------------------------------------------------------ commands
    def _drain_commands(self) -> None:
        while True:
            try:
                kind, arg = self._commands.get_nowait()
            except queue.Empty:
                return
            getattr(self, f"_on_{kind}")(arg)

    def _on_move(self, q_target: np.ndarray) -> None:
        if not self._accepting("move"):
            return
        self.motion.set_speed(self.speed)
        self.motion.start(self.q_cmd, np.zeros_like(self.q_cmd), np.zeros_like(self.q_cmd), q_target)
        self.activity = "move"
        self._transition(State.MOVING, f"move to {np.round(q_target, 4).tolist()}")

    def _on_stream(self, q_target: np.ndarray) -> None:
        self._stream_t = self.clock.now()
        if self.activity == "stream" and self.state in (State.MOVING, State.HOLDING):
            self.motion.retarget(q_target)
            if self.state == State.HOLDING:
                self._transition(State.MOVING, "stream resumed")
            return
        if not self._accepting("stream targets"):
            return
        self.motion.set_speed(self.speed)
        self.motion.start(self.q_cmd, np.zeros_like(self.q_cmd), np.zeros_like(self.q_cmd), q_target)
        self.activity = "stream"
        self._transition(State.MOVING, "streaming targets")

    def _on_path(self, arg) -> None:
        path, require_tracker, backtrack = arg
        if not self._accepting("execute a path"):
            return
        dpos, drot = self._tool_error(self.q_cmd, pin.SE3(path.R[0], path.p[0]))
        tol_pos, tol_rot = self.config.path_start_tolerance
        if dpos > tol_pos or drot > tol_rot:
            self._reject(f"path starts {dpos * 1e3:.1f} mm / {np.degrees(drot):.1f} deg from the current tool pose; move there first")
            return
        self._path, self._settle_t = path, 0.0
        self.timer.reset(0.0)
        self._q_posture = self.q_cmd.copy()
        self._require_tracker = require_tracker
        self._tracker_t = self.clock.now()  # the tracker gets one timeout to report
        self.ik.reset()
        self.tracking = TrackingError()
        self.activity = "path"
        self._path_state = State.BACKTRACKING if backtrack else State.EXECUTING
        what = "backtrack along" if backtrack else "execute"
        self._transition(self._path_state, f"{what} a {path.duration:.2f} s path")

    def _on_tracker(self, t: float) -> None:
        self._tracker_t = max(self._tracker_t, t)

    def _on_object(self, arg) -> None:
        t, pose7, confidence, valid = arg
        if valid:
            self._tracker_t = max(self._tracker_t, t)
        if self.log is not None:
            self.log.record_object(t, pose7, confidence if valid else 0.0)

    def _on_pause(self, _) -> None:
        if self.state in _MOTION or (self.state == State.HOLDING and self.activity is not None):
            self._begin_stop()
            self._transition(State.PAUSED, "paused")

    def _on_hold(self, _) -> None:
        if self.state in _MOTION:
            self._begin_stop()
            self._transition(State.HOLDING, "holding")

    def _on_resume(self, _) -> None:
        if self.state in (State.PAUSED, State.HOLDING) and self.activity in ("move", "path"):
            self._step_until = None
            self._continue_activity("resumed")

    def _on_step(self, seconds: float) -> None:
        if self.state == State.PAUSED and self.activity in ("move", "path"):
            self._step_until = (self.timer.tau if self.activity == "path" else self.clock.now()) + seconds
            self._continue_activity(f"step {seconds:.3f} s")

    def _on_abort(self, _) -> None:
        if self.activity is None or self.state in _STOPS:
            return
        self._aborting = True
        if self.state in _MOTION:
            self._begin_stop()
        if self.state in (State.PAUSED, State.HOLDING) and self._at_rest():
            self._came_to_rest()
        else:
            self._transition(State.PAUSED, "aborting: stopping")

    def _on_speed(self, scale: float) -> None:
        self.speed = max(scale, MIN_SPEED_SCALE)
        if self.activity in ("move", "stream") and not self.motion.stopping:
            self.motion.set_speed(self.speed)
        self._event("speed", f"speed override {self.speed:.0%}")

    def _on_protective_stop(self, reason: str) -> None:
        self._protective(reason)

    def _on_estop(self, reason: str) -> None:
        """Category 1: the fastest stop the limits allow from the commanded state, then the drives are stopped."""
        if self.state in (State.ESTOP, State.FAULT):
            return
        self.supervisor.stopping = True
        self.motion.set_speed(1.0)
        self.motion.stop(self.q_cmd, self._dq_cmd, np.clip(self._ddq_cmd, -self.limits.a_max, self.limits.a_max))
        self.activity, self._path, self._aborting = "estop", None, False
        self._transition(State.ESTOP, reason)

    def _estop_at_rest(self) -> None:
        try:
            self.arm.stop()
            self.arm.disable()
        except Exception as exc:  # noqa: BLE001 - report and stay stopped
            self._event("estop", f"driver stop failed during e-stop: {exc}")
        self.activity = None
        self._event("estop", "at rest; drives stopped")

    def _on_reset(self, _) -> None:
        if self.state not in _STOPS:
            return
        if self.state == State.ESTOP and self.activity is not None:
            self._reject("reset refused: the e-stop is still braking")
            return
        try:
            if self.state in (State.FAULT, State.ESTOP):
                self.arm.connect()
                self.arm.enable()
            fresh = self.arm.read_state()
        except Exception as exc:
            self._fault(f"reset failed: {exc}")
            return
        self.q[:], self.dq[:] = fresh.q, fresh.dq
        if np.max(np.abs(fresh.dq)) > 10 * self.config.rest_speed:
            self._reject("reset refused: the arm is still moving")
            return
        self.activity, self._path, self._aborting = None, None, False
        self.supervisor.stopping = False
        self._frozen_ticks = 0
        self._sync_to_arm()
        self._transition(State.IDLE, "reset: holding the measured position")

    # ------------------------------------------------------------------ helpers
    def _accepting(self, what: str) -> bool:
        if self.state == State.IDLE and self.activity is None:
            return True
        self._reject(f"cannot {what} while {self.state.value}" + (f" ({self.activity})" if self.activity else ""))
        return False

    def _continue_activity(self, note: str) -> None:
        if self.activity == "move":
            self.motion.set_speed(self.speed)
            self.motion.retarget(self.motion.target)
            self._transition(State.MOVING, note)
        else:
            self._settle_t = 0.0
            self._transition(self._path_state, note)

    def _begin_stop(self) -> None:
        if self.activity in ("move", "stream"):
            self.motion.stop()
        # paths: _tick_path brings the path rate to zero whenever the state is not EXECUTING

    def _check_step(self) -> None:
        """End a step once it has run its length: stop and pause again."""
        if self._step_until is None or self.state not in _MOTION:
            return
        now = self.timer.tau if self.activity == "path" else self.clock.now()
        if now >= self._step_until:
            self._step_until = None
            self._begin_stop()
            self._transition(State.PAUSED, "step done")

    def _at_rest(self) -> bool:
        return bool(np.max(np.abs(self.dq)) < self.config.rest_speed)

    def _came_to_rest(self) -> None:
        """A controlled stop has completed: finish an abort, end a protective stop's activity; pauses keep theirs."""
        if self._aborting:
            self._aborting = False
            self.activity, self._path = None, None
            self._transition(State.IDLE, "aborted: holding")
        elif self.state == State.PROTECTIVE_STOP:
            self.activity, self._path = None, None
            self._event("protective_stop", "at rest; holding until reset")

    def _finish(self, message: str) -> None:
        self.activity, self._path = None, None
        self._transition(State.IDLE, message)

    def _protective(self, reason: str) -> None:
        if self.state in _STOPS:
            return
        self.supervisor.stopping = True
        if self.activity is not None:
            self._begin_stop()
        self._aborting = False
        self._transition(State.PROTECTIVE_STOP, reason)
        if self.log is not None:
            self.log.record_fault(self.clock.now(), f"protective stop: {reason}")

    def _fault(self, reason: str) -> None:
        try:
            self.arm.stop()
        except Exception:  # noqa: BLE001 - the arm may be gone; the fault is already being reported
            pass
        self.activity, self._path = None, None
        self._transition(State.FAULT, reason)
        if self.log is not None:
            self.log.record_fault(self.clock.now(), reason)
        self._publish()

    def _check_joint_target(self, q: np.ndarray) -> None:
        lim = self.limits
        if q.shape != (lim.dof,):
            raise RigvidError(f"joint target has {q.size} values, {self.description.name} has {lim.dof} joints")
        if not np.all(np.isfinite(q)):
            raise RigvidError("joint target contains non-finite values")
        bad = np.nonzero((q < lim.q_min) | (q > lim.q_max))[0]
        if bad.size:
            i = int(bad[0])
            raise RigvidError(f"joint {lim.names[i]} target {q[i]:.4f} rad outside [{lim.q_min[i]:.4f}, {lim.q_max[i]:.4f}] (safety margin included)")

    def _reject(self, message: str) -> None:
        self._message = message
        self._event("rejected", message)

    def _transition(self, new: State, message: str) -> None:
        self._event(f"{self.state.value}->{new.value}", message)
        self.state = new
        self._message = message

    def _event(self, kind: str, message: str) -> None:
        t = self.clock.now()
        self.events.append((t, kind, message))
        if self.log is not None:
            self.log.record_event(t, kind, message)

    def _publish(self) -> None:
        self.status = Status(
            state=self.state,
            activity=self.activity,
            at_rest=self._at_rest(),
            t=self.clock.now(),
            q=self.q.copy(),
            dq=self.dq.copy(),
            q_cmd=self.q_cmd.copy(),
            plan_time=self.timer.tau if self._path is not None else 0.0,
            plan_duration=self._path.duration if self._path is not None else 0.0,
            speed=self.speed,
            ik_status=self._ik_status,
            condition=self.ik.condition,
            message=self._message,
        )
