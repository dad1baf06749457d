"""``rigvid serve``: the process that owns one robot's executive and serves pendants and scripts.

Threads: the executive's loop (real time, its own CPU when there are several), the jogger (50 Hz),
the status publisher (20 Hz), the socket's accept loop, and one reader per client (plus a sender
per subscribed client). None of them can hold the loop up beyond the GIL's switch interval: a
client that stops reading is disconnected after ``SEND_TIMEOUT_S``, and it only ever gets the newest
status, never a backlog. A client that disconnects stops its own jog (dead man).

The executive runs in manual (teach) mode: the supervisor limits every motion's tool speed to the
manual speed of the safety configuration (<= 0.25 m/s), and the jogger and jobs pace themselves
below it. Everything heavy (plan validation, the demo's front end) runs in child processes.
"""
from __future__ import annotations

import contextlib
import math
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np

from rigvid.drivers.errors import RigvidError, ValidationError
from rigvid.runtime.pendant import paths
from rigvid.runtime.pendant.jog import Jogger
from rigvid.runtime.pendant.jobs import Job
from rigvid.runtime.pendant.protocol import MAX_LINE, Client, ServerUnavailable, decode, encode
from rigvid.runtime.pendant.status import StatusBuilder
from rigvid.runtime.pendant.waypoints import RESERVED, WaypointStore

STATUS_PERIOD_S = 0.05
SLOW_STATUS_PERIOD_S = 0.5
SEND_TIMEOUT_S = 2.0
MAX_STEP_S = 5.0


class Connection:
    """One client: serialised writes with a timeout; a stuck client is dropped, never waited for."""

    def __init__(self, sock: socket.socket, server: "PendantServer"):
        self.sock, self.server = sock, server
        self.sock.settimeout(SEND_TIMEOUT_S)
        self._lock = threading.Lock()
        self.open = True
        self.period_s: float | None = None

    def send(self, data: bytes) -> bool:
        with self._lock:
            if not self.open:
                return False
            try:
                self.sock.sendall(data)
                return True
            except OSError:  # timeout or gone
                self.close()
                return False

    def close(self) -> None:
        self.open = False
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()


class PendantServer:
    def __init__(self, robot_name: str, robot, arm_key: str, ex, socket_path: Path):
        self.robot_name, self.robot, self.arm_key, self.ex = robot_name, robot, arm_key, ex
        self.socket_path = Path(socket_path)
        self.description = ex.description
        self.teach_speed = float(ex.supervisor.safety.manual_speed)
        self.gripper = robot.grippers.get(arm_key)
        self.override = 0.25  # the operator's speed override; teach pendants start slow
        self.jogger = Jogger(ex, self.teach_speed)
        self.jogger.override = self.override
        self.waypoints = WaypointStore(paths.waypoint_file(robot_name), robot_name, self.description.dof)
        self.job: Job | None = None
        self.status = StatusBuilder(robot_name, arm_key, ex, self.gripper, self.teach_speed, self._freedrive())
        self.stopped = threading.Event()
        self._snapshot = b""
        self._snapshot_cond = threading.Condition()
        self._listener: socket.socket | None = None
        self._threads: list[threading.Thread] = []
        ex.set_speed(self.override)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._listener = bind(self.socket_path)
        self.jogger.start()
        self.status.refresh_slow()
        self._publish()
        for target, name in ((self._accept_loop, "rigvid-serve-accept"), (self._status_loop, "rigvid-serve-status")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def serve_forever(self) -> None:
        try:
            while not self.stopped.wait(0.2):
                pass
        finally:
            self.close()

    def close(self) -> None:
        self.stopped.set()
        if self.job is not None and not self.job.finished:
            self.job.abort()
        self.jogger.stop()
        self.jogger.shutdown()
        if self._listener is not None:
            with contextlib.suppress(OSError):
                self._listener.close()
            with contextlib.suppress(FileNotFoundError):
                self.socket_path.unlink()
            self._listener = None
        with self._snapshot_cond:
            self._snapshot_cond.notify_all()

    # ------------------------------------------------------------------ status
    def _status_loop(self) -> None:
        slow_t = time.monotonic()
        while not self.stopped.is_set():
            time.sleep(STATUS_PERIOD_S)
            if time.monotonic() - slow_t >= SLOW_STATUS_PERIOD_S:
                slow_t = time.monotonic()
                self.status.refresh_slow()
            self._publish()

    def _publish(self) -> None:
        data = encode({"status": self.snapshot()})
        with self._snapshot_cond:
            self._snapshot = data
            self._snapshot_cond.notify_all()

    def snapshot(self) -> dict:
        jog = self.jogger.active
        return self.status.build({
            "pendant_speed_override": self.override,
            "jog": None if jog is None else {"axis": jog.axis, "direction": jog.direction, "frame": jog.frame},
            "job": None if self.job is None else self.job.to_dict(),
            "waypoints": [wp.name for wp in self.waypoints.list()],
            "server": {"pid": os.getpid(), "socket": str(self.socket_path)},
        })

    def _sender(self, conn: Connection) -> None:
        last = None
        while conn.open and not self.stopped.is_set():
            with self._snapshot_cond:
                self._snapshot_cond.wait_for(lambda: self._snapshot is not last or self.stopped.is_set() or not conn.open, timeout=1.0)
                data = self._snapshot
            if data is not last and not conn.send(data):
                break
            last = data
            time.sleep(conn.period_s or STATUS_PERIOD_S)

    # ------------------------------------------------------------------ connections
    def _accept_loop(self) -> None:
        while not self.stopped.is_set():
            try:
                sock, _ = self._listener.accept()
            except OSError:
                return
            conn = Connection(sock, self)
            threading.Thread(target=self._serve_client, args=(conn,), name="rigvid-serve-client", daemon=True).start()

    def _serve_client(self, conn: Connection) -> None:
        buf = b""
        try:
            while conn.open:
                try:
                    chunk = conn.sock.recv(65536)
                except TimeoutError:  # the socket's timeout is for sends; an idle client is fine
                    continue
                if not chunk:
                    break
                buf += chunk
                if len(buf) > MAX_LINE and b"\n" not in buf:
                    break
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    if line.strip():
                        conn.send(encode(self.handle(line, conn)))
        except OSError:
            pass
        finally:
            self.jogger.stop(owner=conn)  # dead man: a vanished client's jog ends now
            conn.close()

    def handle(self, line: bytes, conn: Connection | None = None) -> dict:
        rid = None
        try:
            msg = decode(line)
            rid = msg.pop("id", None)
            cmd = msg.pop("cmd", None)
            handler = getattr(self, f"cmd_{cmd}", None) if isinstance(cmd, str) else None
            if handler is None:
                raise RigvidError(f"unknown command {cmd!r}; known: {', '.join(sorted(self.commands()))}")
            return {"id": rid, "ok": True, "result": handler(conn, **msg) or {}}
        except TypeError as exc:
            return {"id": rid, "ok": False, "error": f"bad arguments: {exc}"}
        except RigvidError as exc:
            return {"id": rid, "ok": False, "error": str(exc)}

    @classmethod
    def commands(cls) -> list[str]:
        return [name[4:] for name in dir(cls) if name.startswith("cmd_")]

    # ------------------------------------------------------------------ commands
    def cmd_status(self, conn) -> dict:
        return self.snapshot()

    def cmd_subscribe(self, conn, period_s: float = STATUS_PERIOD_S) -> dict:
        period_s = _number(period_s, "period_s", 0.02, 5.0)
        if conn is None:
            raise RigvidError("subscribe needs a connection")
        first = conn.period_s is None
        conn.period_s = period_s
        if first:
            threading.Thread(target=self._sender, args=(conn,), name="rigvid-serve-sender", daemon=True).start()
        return {"period_s": period_s}

    def cmd_jog(self, conn, axis: str, direction: float = 1.0, frame: str = "base", lease_s: float = 0.25) -> dict:
        self._no_job("jog")
        req = self.jogger.parse(axis, direction, frame)
        self.jogger.hold_to_run(req, conn, _number(lease_s, "lease_s", 1e-3, 10.0))
        return {"axis": req.axis, "frame": req.frame, "lease_s": lease_s}

    def cmd_jog_step(self, conn, axis: str, distance: float, frame: str = "base") -> dict:
        self._no_job("jog")
        distance = _number(distance, "distance", -1.0, 1.0)
        req = self.jogger.parse(axis, 1.0 if distance >= 0 else -1.0, frame)
        self.jogger.step(req, abs(distance))
        return {"axis": req.axis, "frame": req.frame, "distance": distance}

    def cmd_jog_stop(self, conn) -> dict:
        self.jogger.stop()
        return {}

    def cmd_speed(self, conn, percent: float) -> dict:
        percent = _number(percent, "percent", 0.0, 100.0)
        self.override = max(percent / 100.0, 0.01)  # the executive's smallest override; 0 % is "creep"
        self.jogger.override = self.override
        if self.job is not None and not self.job.finished:
            self.job.set_override(self.override)
        elif self.jogger.active is None:
            self.ex.set_speed(self.override)
        return {"speed_override": self.override}

    def cmd_home(self, conn) -> dict:
        return self._goto("home", self.description.home_q)

    def cmd_waypoint_goto(self, conn, name: str) -> dict:
        q = self.description.home_q if name in RESERVED else self.waypoints.get(name).q
        return self._goto(name, q)

    def cmd_waypoint_save(self, conn, name: str) -> dict:
        st = self.ex.status
        if not st.at_rest:
            raise RigvidError("the arm is moving; save a waypoint when it stands still")
        return self.waypoints.save(name, st.q, self.status.tool_pose(st.q)).to_dict()

    def cmd_waypoint_list(self, conn) -> dict:
        return {"robot": self.robot_name, "file": str(self.waypoints.path), "waypoints": [wp.to_dict() for wp in self.waypoints.list()]}

    def cmd_waypoint_rename(self, conn, old: str, new: str) -> dict:
        return self.waypoints.rename(old, new).to_dict()

    def cmd_waypoint_delete(self, conn, name: str) -> dict:
        return self.waypoints.delete(name).to_dict()

    def cmd_estop(self, conn, reason: str = "e-stop") -> dict:
        self.ex.estop(f"e-stop: {str(reason)[:200]}")
        self.jogger.stop()
        if self.job is not None and not self.job.finished:
            self.job.abort()
        return {}

    def cmd_reset(self, conn) -> dict:
        st = self.ex.status
        if st.state.value not in ("estop", "protective_stop", "fault"):
            raise RigvidError(f"nothing to reset: the arm is {st.state.value}")
        self.ex.reset()
        return {}

    def cmd_pause(self, conn) -> dict:
        self.job.pause() if self._job_active() else self.ex.pause()
        return {}

    def cmd_resume(self, conn) -> dict:
        self.job.resume() if self._job_active() else self.ex.resume()
        return {}

    def cmd_step(self, conn, seconds: float = 0.5) -> dict:
        seconds = _number(seconds, "seconds", 1e-3, MAX_STEP_S)
        if self.ex.status.state.value != "paused":
            raise RigvidError("step works while paused; pause first")
        self.ex.step(seconds)
        return {"seconds": seconds}

    def cmd_abort(self, conn) -> dict:
        self.job.abort() if self._job_active() else self.ex.abort()
        return {}

    def cmd_job_start(self, conn, plan: str | None = None, demo: bool = False) -> dict:
        if self._job_active():
            raise RigvidError(f"job {self.job.name!r} is {self.job.state}; abort it first")
        st = self.ex.status
        if st.state.value != "idle" or st.activity is not None or self.jogger.active is not None:
            raise RigvidError(f"cannot start a job while {st.state.value}" + (f" ({st.activity})" if st.activity else ""))
        if (plan is None) == (not demo):
            raise RigvidError("job start: give a plan file or demo, not both")
        work = paths.job_dir(self.robot_name)
        job = Job("demo" if demo else Path(plan).name, self.ex, self.gripper, self.robot_name, self.arm_key,
                  self.override, self.teach_speed, work)
        if demo:
            job.start_demo()
        else:
            plan_path = Path(plan).expanduser().resolve()
            if not plan_path.is_file():
                raise ValidationError(f"plan {plan}: no such file")
            job.start_plan(plan_path)
        self.job = job
        return job.to_dict()

    def cmd_job_status(self, conn) -> dict:
        return {} if self.job is None else self.job.to_dict()

    def cmd_freedrive(self, conn, on: bool = True) -> dict:
        raise RigvidError(f"freedrive is unavailable: {self.status.freedrive['why']}")

    def cmd_shutdown(self, conn) -> dict:
        threading.Timer(0.1, self.stopped.set).start()  # answer first, then stop
        return {}

    # ------------------------------------------------------------------ helpers
    def _goto(self, name: str, q: np.ndarray) -> dict:
        self._no_job(f"go to {name}")
        st = self.ex.status
        if st.state.value != "idle" or st.activity is not None or self.jogger.active is not None:
            raise RigvidError(f"cannot go to {name} while {st.state.value}" + (f" ({st.activity})" if st.activity else ""))
        self.ex.set_speed(self.override)
        self.ex.move_joints(q)  # raises, moving nothing, for a target outside the limits
        return {"target": name, "q": [float(v) for v in q]}

    def _job_active(self) -> bool:
        return self.job is not None and not self.job.finished

    def _no_job(self, what: str) -> None:
        if self._job_active():
            raise RigvidError(f"cannot {what} while job {self.job.name!r} is {self.job.state}; pause or abort it")

    def _freedrive(self) -> dict:
        arm = self.robot.arms[self.arm_key]
        if callable(getattr(arm, "set_freedrive", None)):
            return {"available": True, "why": ""}
        return {"available": False, "why": f"the {type(arm).__name__} driver has no freedrive (hand-guiding) mode"}


def _number(value, name: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not lo <= value <= hi:
        raise ValidationError(f"{name} = {value!r} must be a number in [{lo}, {hi}]")
    return float(value)


def bind(path: Path) -> socket.socket:
    """Listen on ``path``; a stale socket file (no server behind it) is replaced, a live one refused."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists():
        try:
            Client(path, timeout_s=1.0).close()
        except ServerUnavailable:
            path.unlink()
        else:
            raise RigvidError(f"a rigvid server already runs on {path}; use it, or stop it with `rigvid serve --stop`")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(None)  # not the default timeout the xArm SDK sets (1 s), after which accept() would give up
    sock.bind(str(path))
    os.chmod(path, 0o600)  # only this user may move the robot
    sock.listen(16)
    return sock


def serve(robot_name: str, arm: str | None = None, socket_path: Path | None = None, miss_limit: int | None = None,
          ready=None, **robot_options) -> None:
    """Open the robot, run its executive in real time in manual mode and serve clients until told to stop."""
    import signal

    from rigvid.runtime.executive import ExecutiveConfig
    from rigvid.runtime.session import executive_session

    path = Path(socket_path) if socket_path is not None else paths.socket_path(robot_name)
    if path.exists():  # refuse before opening the robot: another process owns it
        with contextlib.suppress(ServerUnavailable):
            Client(path, timeout_s=1.0).close()
            raise RigvidError(f"a rigvid server already runs for {robot_name} on {path}")
    defaults = ExecutiveConfig()
    config = ExecutiveConfig(manual=True, max_consecutive_misses=miss_limit or defaults.max_consecutive_misses, pause_gc=False)
    with executive_session(robot_name, realtime=True, arm=arm, config=config, **robot_options) as (robot, ex):
        key = arm or next(iter(robot.arms))
        server = PendantServer(robot_name, robot, key, ex, path)
        server.start()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, lambda *_: server.stopped.set())
        if ready is not None:
            ready(server)
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            server.close()
        # A last controlled stop before the session closes the robot.
        ex.abort()
        time.sleep(0.3)
