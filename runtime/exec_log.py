"""The execution log: every run's ticks, events, supervisor decisions and faults in one MCAP file.

Format: MCAP (https://mcap.dev) with JSON-encoded messages and a JSON schema per
channel, so Foxglove, the ``mcap`` CLI and the ``mcap`` Python library open it
without anything from rigvid. Channels::

    /tick        every control tick: state, plan time, q_ref, q_cmd, q, dq, TCP pose, IK status
    /event       (t, kind, message): transitions, rejections, log health
    /supervisor  (t, check, value, limit, reaction): the safety supervisor's interventions
    /fault       (t, reason)
    /object      (t, name, pose T_base_obj, confidence): the live tracker's estimates

Message log times are the control clock (monotonic seconds, in nanoseconds);
wall-clock time appears only in the metadata records (``robot``, ``config``,
``versions``, ``command_line``, ``run`` and, on a clean close, ``log_close``).

Real time: the control loop (the single producer of ticks) only copies numbers
into a preallocated ring buffer (:meth:`ExecutionLog.record_tick`, O(1), no
lock, no I/O, no formatting); rare records go on a deque. A writer thread
drains both every ``flush_period_s``, encodes JSON and ends the MCAP chunk in
progress with a file flush, so the file on disk is readable up to the last
drain. A crash or ``kill -9`` loses at most one flush period plus the drain in
progress; :func:`read_log` reads such a file (no summary, no footer, maybe half
a chunk at the end) and says how much it recovered. If the writer falls behind
and the ring fills, ticks are dropped and counted (an ``/event`` of kind
``log_overflow``), never waited for.

The ring's index scheme is single-producer/single-consumer: the producer alone
writes ``_head`` (after the row), the writer alone writes ``_tail`` (after
copying rows out). It relies on CPython's GIL to order those stores. The
writer also shares the GIL with the loop: it encodes 16 ticks at a time and
sleeps 50 us between, so a waking loop never waits long for the interpreter.
"""
from __future__ import annotations

import collections
import getpass
import importlib.metadata
import json
import math
import os
import platform
import re
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, NamedTuple, Sequence

import numpy as np
from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from rigvid.drivers.errors import RigvidError

#: Version of the channel layout below, written in the ``run`` metadata record.
SCHEMA_VERSION = "1"
TOPIC_TICK = "/tick"
TOPIC_EVENT = "/event"
TOPIC_SUPERVISOR = "/supervisor"
TOPIC_FAULT = "/fault"
TOPIC_OBJECT = "/object"
#: Executive states that are stops (rigvid.runtime.executive.State values).
STOP_STATES = ("protective_stop", "fault", "estop")
#: Supervisor reactions (lower case) that let a command through unchanged: not interventions.
PASS_REACTIONS = ("none", "pass", "ok")
#: Chunk compressions: zstd makes JSON ticks about 3.5 times smaller for ~0.1 ms per 50 ms chunk.
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
#: Event kind the writer uses when the ring overflowed.
OVERFLOW_EVENT = "log_overflow"

#: The writer encodes this many ticks, then sleeps _GIL_YIELD_S so a control loop waiting for the
#: GIL gets it: the writer then holds the GIL for well under a millisecond at a time.
_GIL_SLICE_TICKS = 16
_GIL_YIELD_S = 50e-6
_NS_PER_S = 1_000_000_000
_MAX_U32 = 0xFFFFFFFF
#: A transition event and the first tick in the new state are this close in time (s).
_MATCH_WINDOW_S = 0.5
_OVERFLOW_COUNT = re.compile(r"^(\d+) ticks dropped")
_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"))


# ---------------------------------------------------------------------------- schemas
def _num(description: str) -> dict:
    return {"type": "number", "description": description}


def _vector(description: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "description": description}


def _pose(description: str) -> dict:
    """The layout of foxglove.Pose: position (m) and orientation quaternion (x, y, z, w)."""
    xyz = {k: {"type": "number"} for k in "xyz"}
    return {
        "type": "object",
        "description": description,
        "properties": {
            "position": {"type": "object", "properties": xyz, "required": list("xyz")},
            "orientation": {"type": "object", "properties": {**xyz, "w": {"type": "number"}}, "required": list("xyzw")},
        },
        "required": ["position", "orientation"],
    }


def _schema(title: str, properties: dict) -> dict:
    return {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": title,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


_T = _num("control clock time (s, monotonic)")
#: One JSON schema per topic (non-finite numbers are written as null).
SCHEMAS: dict[str, dict] = {
    TOPIC_TICK: _schema(
        "rigvid.Tick",
        {
            "t": _T,
            "state": {"type": "string", "description": "executive state"},
            "plan_time": _num("time along the plan being executed (s)"),
            "q_ref": _vector("reference joint positions (rad)"),
            "q_cmd": _vector("commanded joint positions (rad)"),
            "q": _vector("measured joint positions (rad)"),
            "dq": _vector("measured joint velocities (rad/s)"),
            "tcp": _pose("measured tool pose T_base_ee (m; quaternion x, y, z, w)"),
            "ik_status": {"type": "integer", "description": "IK servo result code"},
            "ik_status_name": {"type": "string"},
        },
    ),
    TOPIC_EVENT: _schema("rigvid.Event", {"t": _T, "kind": {"type": "string"}, "message": {"type": "string"}}),
    TOPIC_SUPERVISOR: _schema(
        "rigvid.SupervisorDecision",
        {
            "t": _T,
            "check": {"type": "string", "description": "the supervisor check that acted"},
            "value": _num("the checked quantity (SI units of the check)"),
            "limit": _num("its limit (same units)"),
            "reaction": {"type": "string", "description": "what the supervisor did"},
            "message": {"type": "string"},
        },
    ),
    TOPIC_FAULT: _schema("rigvid.Fault", {"t": _T, "reason": {"type": "string"}}),
    TOPIC_OBJECT: _schema(
        "rigvid.ObjectPose",
        {
            "t": _T,
            "name": {"type": "string", "description": "tracked object"},
            "pose": _pose("tracked object pose T_base_obj (m; quaternion x, y, z, w)"),
            "confidence": _num("tracker confidence in [0, 1]"),
        },
    ),
}
_RARE_FIELDS: dict[str, tuple[str, ...]] = {
    TOPIC_EVENT: ("kind", "message"),
    TOPIC_SUPERVISOR: ("check", "value", "limit", "reaction", "message"),
    TOPIC_FAULT: ("reason",),
}


def _pose_json(p: Sequence[float | None]) -> dict:
    """[x, y, z, qx, qy, qz, qw] as a foxglove.Pose-shaped object."""
    return {"position": {"x": p[0], "y": p[1], "z": p[2]}, "orientation": {"x": p[3], "y": p[4], "z": p[5], "w": p[6]}}


def _pose_list(d: Mapping) -> list[float]:
    """The inverse of :func:`_pose_json` (null values become NaN)."""
    pos, rot = d["position"], d["orientation"]
    return [_f(pos["x"]), _f(pos["y"]), _f(pos["z"]), _f(rot["x"]), _f(rot["y"]), _f(rot["z"]), _f(rot["w"])]


def _f(v: float | None) -> float:
    return float("nan") if v is None else float(v)


def _finite_or_none(values: Iterable[float]) -> list[float | None]:
    return [v if math.isfinite(v) else None for v in values]


def _ns(t: float) -> int:
    """Seconds to MCAP nanoseconds (MCAP times are unsigned; a non-finite time becomes 0)."""
    return max(0, int(round(t * _NS_PER_S))) if math.isfinite(t) else 0


# ---------------------------------------------------------------------------- the tick ring
@dataclass(frozen=True)
class _TickLayout:
    """Column layout of one ring row: t, plan_time, state code, IK code, q_ref, q_cmd, q, dq, tcp pose (7)."""

    dof: int

    @property
    def width(self) -> int:
        return 4 + 4 * self.dof + 7

    def joint_block(self, k: int) -> slice:
        """Columns of the k-th joint vector (0 q_ref, 1 q_cmd, 2 q, 3 dq)."""
        return slice(4 + k * self.dof, 4 + (k + 1) * self.dof)

    @property
    def tcp(self) -> slice:
        return slice(4 + 4 * self.dof, self.width)


class _TickEncoder:
    """Ring rows to /tick JSON text.

    Finite rows (the common case) go through one %-template: ``t`` and
    ``plan_time`` exactly (shortest repr), joint and pose values to 12
    significant digits (1e-11 rad for |q| < 2 pi), about three times faster
    than json-encoding a dict. Rows with a NaN or inf take the json path and
    write those values as null.
    """

    def __init__(self, layout: _TickLayout):
        self.layout = layout
        vec = "[" + ",".join(["%.12g"] * layout.dof) + "]"
        self._template = (
            '{"t":%r,"plan_time":%r,"state":%s,"ik_status":%d,"ik_status_name":%s,'
            f'"q_ref":{vec},"q_cmd":{vec},"q":{vec},"dq":{vec},'
            '"tcp":{"position":{"x":%.12g,"y":%.12g,"z":%.12g},"orientation":{"x":%.12g,"y":%.12g,"z":%.12g,"w":%.12g}}}'
        )
        self._quoted: dict[str, str] = {}

    def encode(self, row: list[float], finite: bool, state: str, ik_name: str) -> str:
        if finite:
            return self._template % (row[0], row[1], self._quote(state), row[3], self._quote(ik_name), *row[4:])
        row = _finite_or_none(row)
        lay = self.layout
        msg = {
            "t": row[0],
            "plan_time": row[1],
            "state": state,
            "ik_status": int(row[3]),
            "ik_status_name": ik_name,
            "q_ref": row[lay.joint_block(0)],
            "q_cmd": row[lay.joint_block(1)],
            "q": row[lay.joint_block(2)],
            "dq": row[lay.joint_block(3)],
            "tcp": _pose_json(row[lay.tcp]),
        }
        return _ENCODER.encode(msg)

    def _quote(self, text: str) -> str:
        quoted = self._quoted.get(text)
        if quoted is None:
            quoted = self._quoted[text] = json.dumps(text)
        return quoted


@dataclass
class LogStats:
    """Counters of a running log (read from any thread; exact once closed)."""

    ticks_recorded: int = 0  # calls to record_tick: written + dropped (+ those still in the ring)
    ticks_written: int = 0
    dropped_ticks: int = 0
    messages_written: int = 0
    bytes_written: int = 0
    flushes: int = 0
    #: Total time the writer thread spent draining, encoding and writing (s).
    writer_busy_s: float = 0.0
    #: Longest single drain (s): how stale the file can be beyond the flush period.
    max_drain_s: float = 0.0


# ---------------------------------------------------------------------------- the writer
class ExecutionLog:
    """An MCAP execution log being written; see the module docstring for the threading model.

    ``robot`` is the robot's name, ``metadata`` anything worth keeping about the
    run (configuration, plan and calibration files...; values that are not
    strings are stored as JSON). ``joint_names`` fixes the arm's joint count for
    the preallocated ring of ``capacity`` ticks. Use as a context manager or
    call :meth:`close`; a log never closed is still readable up to its last flush.
    Every ``flush_period_s`` the writer ends one MCAP chunk (compressed with
    ``compression``) and flushes the file (to the OS: a process crash loses
    nothing flushed; ``fsync=True`` also forces it to the disk, against power loss).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        robot: str,
        metadata: Mapping[str, Any],
        *,
        joint_names: Sequence[str],
        capacity: int = 4096,
        flush_period_s: float = 0.05,
        compression: str = "zstd",
        fsync: bool = False,
    ):
        if capacity < 2 or capacity & (capacity - 1):
            raise RigvidError(f"execution log capacity {capacity} is not a power of two >= 2")
        if not 0.0 < flush_period_s <= 1.0:
            raise RigvidError(f"execution log flush period {flush_period_s} s outside (0, 1]")
        if compression not in COMPRESSIONS:
            raise RigvidError(f"execution log compression {compression!r} is not one of {', '.join(COMPRESSIONS)}")
        self.path = Path(path)
        self.robot = robot
        self.joint_names = tuple(joint_names)
        self.flush_period_s = flush_period_s
        self._fsync = fsync
        self._layout = _TickLayout(len(self.joint_names))
        self._encoder = _TickEncoder(self._layout)
        lay = self._layout
        self._q_ref, self._q_cmd, self._q, self._dq = (lay.joint_block(k) for k in range(4))
        self._tcp = lay.tcp
        # ---- shared with the producer (the control loop)
        self._ring = np.zeros((capacity, lay.width))
        self._mask = capacity - 1
        self._head = 0  # written only by the producer
        self._tail = 0  # written only by the writer thread
        self._dropped = 0  # written only by the producer
        self._state_codes: dict[Any, int] = {}
        self._state_names: list[str] = []
        self._ik_names: dict[int, str] = {}
        self._rare: collections.deque = collections.deque()
        self._closed = False
        self._accepting = True  # rare records are queued (False once closed or writing failed)
        # ---- writer side
        self.stats = LogStats()
        self._dropped_reported = 0
        self._last_t = 0.0
        self._error: BaseException | None = None
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("wb")
        except OSError as exc:
            raise RigvidError(f"cannot create execution log {self.path}: {exc.strerror or exc}") from exc
        # Chunks end at every drain (Writer.flush); chunk_size only caps one drain's chunk.
        self._writer = Writer(self._file, compression=COMPRESSIONS[compression], chunk_size=1 << 20)
        try:
            self._channels = self._start_file(metadata, capacity, compression)
        except OSError as exc:
            self._file.close()
            raise RigvidError(f"cannot write execution log {self.path}: {exc.strerror or exc}") from exc
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rigvid-exec-log", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ hot path (control loop)
    def record_tick(self, t, state, plan_time, q_ref, q_cmd, q, dq, tcp_pose7, ik_status) -> None:
        """Copy one tick into the ring: O(1), no lock, no I/O; a full ring drops the tick (counted).

        Only one thread (the control loop) may call this, and not after :meth:`close`
        has begun (such ticks are lost uncounted). Units: t, plan_time (s);
        q_ref, q_cmd, q (rad); dq (rad/s); tcp_pose7 = [x, y, z, qx, qy, qz, qw] (m).
        ``state`` is the executive's State (or its value) and ``ik_status`` an IKStatus or int.
        """
        h = self._head
        if h - self._tail > self._mask:
            self._dropped += 1
            return
        code = self._state_codes.get(state)
        if code is None:
            code = self._new_state_code(state)
        ik = int(ik_status)
        if ik not in self._ik_names:
            self._ik_names[ik] = str(getattr(ik_status, "name", ik))
        row = self._ring[h & self._mask]
        row[0] = t
        row[1] = plan_time
        row[2] = code
        row[3] = ik
        row[self._q_ref] = q_ref
        row[self._q_cmd] = q_cmd
        row[self._q] = q
        row[self._dq] = dq
        row[self._tcp] = tcp_pose7
        self._head = h + 1  # publish: the row is complete

    def _new_state_code(self, state) -> int:
        """First sight of a state object: give it a code (rare; the name is published before the row)."""
        name = str(getattr(state, "value", state))
        if name not in self._state_names:
            self._state_names.append(name)
        code = self._state_names.index(name)
        self._state_codes[state] = code
        return code

    # ------------------------------------------------------------------ rare records (any thread)
    def record_event(self, t: float, kind: str, message: str) -> None:
        """An executive event (transition, rejection, note) at control time ``t`` (s)."""
        if self._accepting:
            self._rare.append((TOPIC_EVENT, float(t), (str(kind), str(message))))

    def record_supervisor(self, t: float, check: str, value: float, limit: float, reaction: str, message: str = "") -> None:
        """A supervisor decision: ``check`` measured ``value`` against ``limit`` (SI units) and did ``reaction``.

        ``reaction`` is free text, e.g. a safety Verdict's name ("clamped", "stop", "fault"); "ok",
        "pass" and "none" (any case) count as letting the command through, not as interventions.
        """
        if self._accepting:
            self._rare.append((TOPIC_SUPERVISOR, float(t), (str(check), float(value), float(limit), str(reaction), str(message))))

    def record_fault(self, t: float, reason: str) -> None:
        """A fault (driver failure, e-stop cause...) at control time ``t`` (s)."""
        if self._accepting:
            self._rare.append((TOPIC_FAULT, float(t), (str(reason),)))

    def record_object(self, t: float, pose7: Sequence[float], confidence: float, name: str = "object") -> None:
        """A tracked object's pose T_base_obj = [x, y, z, qx, qy, qz, qw] (m) with the tracker's confidence."""
        if self._accepting:
            self._rare.append((TOPIC_OBJECT, float(t), (str(name), [float(v) for v in pose7], float(confidence))))

    # ------------------------------------------------------------------ lifecycle
    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Stop the writer, write what is left, the closing record, the summary and footer; idempotent.

        Raises RigvidError if writing failed at any point (the file is then readable up to the failure).
        """
        if self._closed:
            return
        self._closed = True
        self._accepting = False
        self._stop.set()
        self._thread.join()
        try:
            if self._error is None:
                self._writer.add_metadata("log_close", self._close_record())
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
        except OSError as exc:
            self._error = exc
        finally:
            self._file.close()
        if self._error is not None:
            raise RigvidError(f"execution log {self.path}: writing failed: {self._error}")

    def __enter__(self) -> ExecutionLog:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # ------------------------------------------------------------------ writer thread
    def _start_file(self, metadata: Mapping[str, Any], capacity: int, compression: str) -> dict[str, int]:
        """Header, schemas, channels and metadata records, flushed so even an instant crash leaves a valid start."""
        w = self._writer
        w.start(profile="", library=f"rigvid {_version('rigvid')}, mcap-python {_version('mcap')}")
        channels = {}
        for topic, schema in SCHEMAS.items():
            sid = w.register_schema(name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode())
            channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        records = _metadata_records(self.robot, self.joint_names, metadata, self.flush_period_s, capacity)
        records["run"]["compression"] = compression
        for name, record in records.items():
            w.add_metadata(name, record)
        w.flush()
        return channels

    def _run(self) -> None:
        """Drain every flush period until closed, then once more."""
        from rigvid.drivers.realtime import keep_off_control_cpu

        try:
            keep_off_control_cpu()  # pid 0: this thread only
        except OSError as exc:
            self.record_event(0.0, "log_writer", f"the log writer may share the control CPU: {exc}")
        next_wake = time.monotonic() + self.flush_period_s
        try:
            while True:
                stopping = self._stop.wait(max(0.0, next_wake - time.monotonic()))
                self._drain()
                if stopping:
                    return
                # Fixed rate; after a slow drain, drain once more at once, then back on schedule.
                next_wake = max(next_wake + self.flush_period_s, time.monotonic())
        except OSError as exc:  # disk full, file gone...: stop writing; the producer is never affected
            self._error = exc
            self._accepting = False

    def _drain(self) -> None:
        """Write everything recorded since the last drain and end the chunk (one drain = one chunk)."""
        start = time.perf_counter()
        rare = [self._rare.popleft() for _ in range(len(self._rare))]
        block, first = self._take_ticks()
        n_messages = len(rare) + len(block)
        for topic, t, values in rare:
            self._write(topic, t, self._rare_json(topic, t, values))
        self._write_ticks(block, first)
        n_messages += self._report_overflow()
        if n_messages:
            self._writer.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
            self.stats.flushes += 1
        busy = time.perf_counter() - start
        s = self.stats
        s.dropped_ticks = self._dropped
        s.ticks_recorded = self._head + s.dropped_ticks
        s.messages_written += n_messages
        s.bytes_written = self._file.tell()
        s.writer_busy_s += busy
        s.max_drain_s = max(s.max_drain_s, busy)

    def _take_ticks(self) -> tuple[np.ndarray, int]:
        """Copy the published rows out of the ring, then free them; returns (rows, index of the first)."""
        tail, head = self._tail, self._head
        n = head - tail
        if n == 0:
            return self._ring[:0], tail
        i0, cap = tail & self._mask, self._mask + 1
        if i0 + n <= cap:
            block = self._ring[i0:i0 + n].copy()
        else:
            block = np.concatenate((self._ring[i0:], self._ring[: i0 + n - cap]))
        self._tail = head  # free the slots only after the copy
        return block, tail

    def _write_ticks(self, block: np.ndarray, first: int) -> None:
        if not len(block):
            return
        names, ik_names, encode = self._state_names, self._ik_names, self._encoder.encode
        finite = np.isfinite(block).all(axis=1).tolist()
        channel = self._channels[TOPIC_TICK]
        for k, row in enumerate(block.tolist()):
            if k and k % _GIL_SLICE_TICKS == 0:
                time.sleep(_GIL_YIELD_S)  # let a waiting control loop take the GIL
            ik = int(row[3])
            text = encode(row, finite[k], names[int(row[2])], ik_names.get(ik, str(ik)))
            ns = _ns(row[0])
            self._writer.add_message(channel, log_time=ns, data=text.encode(), publish_time=ns, sequence=(first + k) & _MAX_U32)
        self.stats.ticks_written += len(block)
        self._last_t = float(block[-1, 0])

    def _rare_json(self, topic: str, t: float, values: tuple) -> str:
        if topic == TOPIC_OBJECT:
            name, pose, confidence = values
            msg = {"t": t, "name": name, "pose": _pose_json(_finite_or_none(pose)), "confidence": _finite_or_none([confidence])[0]}
        else:
            msg = {"t": t, **dict(zip(_RARE_FIELDS[topic], values))}
            for key in ("value", "limit"):
                if key in msg:
                    msg[key] = _finite_or_none([msg[key]])[0]
        return _ENCODER.encode(msg)

    def _write(self, topic: str, t: float, text: str) -> None:
        ns = _ns(t)
        self._writer.add_message(self._channels[topic], log_time=ns, data=text.encode(), publish_time=ns)

    def _report_overflow(self) -> int:
        """An event for ticks dropped since the last drain; returns the number of messages written."""
        dropped = self._dropped
        new = dropped - self._dropped_reported
        if new <= 0:
            return 0
        self._dropped_reported = dropped
        message = f"{new} ticks dropped: the log writer fell behind ({dropped} in total)"
        self._write(TOPIC_EVENT, self._last_t, _ENCODER.encode({"t": self._last_t, "kind": OVERFLOW_EVENT, "message": message}))
        return 1

    def _close_record(self) -> dict[str, str]:
        s = self.stats
        return {
            "ticks_recorded": str(self._head + self._dropped),
            "ticks_written": str(s.ticks_written),
            "dropped_ticks": str(self._dropped),
            "messages_written": str(s.messages_written),
            "wall_clock_end_utc": _utc_now(),
        }


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _as_text(value: Any) -> str:
    return value if isinstance(value, str) else json.dumps(value, default=str, sort_keys=True)


def _metadata_records(robot: str, joint_names: Sequence[str], metadata: Mapping[str, Any], flush_period_s: float, capacity: int) -> dict[str, dict[str, str]]:
    """The MCAP metadata records written at the start of every log (string to string maps)."""
    return {
        "robot": {"name": robot, "dof": str(len(joint_names)), "joint_names": json.dumps(list(joint_names))},
        "config": {str(k): _as_text(v) for k, v in metadata.items()},
        "versions": {
            "rigvid": _version("rigvid"),
            "mcap": _version("mcap"),
            "numpy": np.__version__,
            "python": platform.python_version(),
            "platform": platform.platform(),
        },
        "command_line": {"argv": json.dumps(sys.argv), "executable": sys.executable, "cwd": os.getcwd()},
        "run": {
            "schema_version": SCHEMA_VERSION,
            "wall_clock_start_utc": _utc_now(),
            "monotonic_start_s": repr(time.monotonic()),
            "host": socket.gethostname(),
            "user": _user(),
            "pid": str(os.getpid()),
            "flush_period_s": repr(flush_period_s),
            "ring_capacity": str(capacity),
        },
    }


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


# ---------------------------------------------------------------------------- reading
class Event(NamedTuple):
    t: float
    kind: str
    message: str


class SupervisorDecision(NamedTuple):
    t: float
    check: str
    value: float
    limit: float
    reaction: str
    message: str = ""


class Fault(NamedTuple):
    t: float
    reason: str


class ObjectPose(NamedTuple):
    t: float
    name: str
    pose: tuple[float, ...]  # T_base_obj as [x, y, z, qx, qy, qz, qw] (m)
    confidence: float


@dataclass(frozen=True)
class Ticks:
    """Every recovered tick as arrays (N rows; joint arrays N x dof; NaN where the log has null)."""

    t: np.ndarray
    state: np.ndarray  # str
    plan_time: np.ndarray
    q_ref: np.ndarray
    q_cmd: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tcp_pose: np.ndarray  # N x 7: x, y, z, qx, qy, qz, qw
    ik_status: np.ndarray  # int
    sequence: np.ndarray  # int: tick number (gaps are dropped ticks)

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class Recovery:
    """How much of the file was read: all of it for a cleanly closed log, a prefix after a crash."""

    file_bytes: int
    bytes_recovered: int  # end of the last complete record
    messages: int
    undecodable_messages: int
    closed_cleanly: bool  # the footer was reached
    note: str  # why reading stopped early ("" for a clean log)

    @property
    def truncated(self) -> bool:
        return not self.closed_cleanly


@dataclass(frozen=True)
class LogContents:
    path: Path
    ticks: Ticks
    events: list[Event]
    supervisor: list[SupervisorDecision]
    faults: list[Fault]
    objects: list[ObjectPose]
    metadata: dict[str, dict[str, str]]
    recovery: Recovery

    @property
    def robot(self) -> str:
        return self.metadata.get("robot", {}).get("name", "")

    @property
    def closed_cleanly(self) -> bool:
        return self.recovery.closed_cleanly


@dataclass
class _Accumulator:
    """What a scan of a log file has decoded so far."""

    ticks: list[dict] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    supervisor: list[SupervisorDecision] = field(default_factory=list)
    faults: list[Fault] = field(default_factory=list)
    objects: list[ObjectPose] = field(default_factory=list)
    sequences: list[int] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: dict[int, str] = field(default_factory=dict)
    messages: int = 0
    undecodable: int = 0
    end: int = 0  # file offset after the last complete record
    closed: bool = False  # the footer was read

    def scan(self, f, size: int) -> None:
        """Read records in file order until the footer; raises where the file stops being valid MCAP."""
        reader = StreamReader(f, validate_crcs=True, record_size_limit=max(size, 1))
        for record in reader.records:
            self.end = f.tell()
            if isinstance(record, Channel):
                self.topics[record.id] = record.topic
            elif isinstance(record, Message):
                self.messages += 1
                self.add(self.topics.get(record.channel_id, ""), record)
            elif isinstance(record, Metadata):
                self.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Footer):
                self.closed = True

    def add(self, topic: str, msg: Message) -> None:
        try:
            d = json.loads(msg.data)
            if topic == TOPIC_TICK:
                self.ticks.append(d)
                self.sequences.append(msg.sequence)
            elif topic == TOPIC_EVENT:
                self.events.append(Event(float(d["t"]), d["kind"], d["message"]))
            elif topic == TOPIC_SUPERVISOR:
                self.supervisor.append(SupervisorDecision(float(d["t"]), d["check"], _f(d["value"]), _f(d["limit"]), d["reaction"], d.get("message", "")))
            elif topic == TOPIC_FAULT:
                self.faults.append(Fault(float(d["t"]), d["reason"]))
            elif topic == TOPIC_OBJECT:
                self.objects.append(ObjectPose(float(d["t"]), d["name"], tuple(_pose_list(d["pose"])), _f(d["confidence"])))
        except (ValueError, KeyError, TypeError):
            self.undecodable += 1

    def tick_arrays(self, dof: int) -> Ticks:
        rows = self.ticks

        def col(key: str) -> np.ndarray:
            return np.array([_f(r[key]) for r in rows], dtype=float)

        def joints(key: str) -> np.ndarray:
            return np.array([r[key] for r in rows], dtype=float).reshape(len(rows), dof)

        return Ticks(
            t=col("t"),
            state=np.array([r["state"] for r in rows], dtype=str),
            plan_time=col("plan_time"),
            q_ref=joints("q_ref"),
            q_cmd=joints("q_cmd"),
            q=joints("q"),
            dq=joints("dq"),
            tcp_pose=np.array([_pose_list(r["tcp"]) for r in rows], dtype=float).reshape(len(rows), 7),
            ik_status=np.array([int(r["ik_status"]) for r in rows], dtype=int),
            sequence=np.array(self.sequences, dtype=int),
        )


def read_log(path: str | os.PathLike) -> LogContents:
    """Read an execution log, also one cut short by a crash (no summary, footer or last chunk).

    Reads records in file order and stops at the first incomplete or corrupt
    one; :attr:`LogContents.recovery` says how far it got. Raises RigvidError
    for a missing, unreadable or non-MCAP file.
    """
    p = Path(path)
    acc = _Accumulator()
    try:
        f = p.open("rb")
    except OSError as exc:
        raise RigvidError(f"cannot read log {p}: {exc.strerror or exc}") from exc
    with f:
        size = os.fstat(f.fileno()).st_size
        try:
            acc.scan(f, size)
            stop = None
        except (McapError, ValueError, struct.error) as exc:  # McapError covers InvalidMagic and EndOfFile
            if acc.end == 0:
                raise RigvidError(f"{p} is not an MCAP file ({_not_mcap_reason(exc)})") from exc
            stop = exc
    metadata = acc.metadata
    dof = int(metadata.get("robot", {}).get("dof", len(acc.ticks[0]["q"]) if acc.ticks else 0))
    recovery = Recovery(size, size if acc.closed else acc.end, acc.messages, acc.undecodable, acc.closed, _stop_note(acc, size, stop))
    return LogContents(p, acc.tick_arrays(dof), acc.events, acc.supervisor, acc.faults, acc.objects, metadata, recovery)


def _not_mcap_reason(exc: Exception) -> str:
    if isinstance(exc, InvalidMagic):
        return "it does not start with the MCAP magic bytes"
    if isinstance(exc, (EndOfFile, struct.error)):
        return "empty or too short"
    return str(exc)


def _stop_note(acc: _Accumulator, size: int, stop: Exception | None) -> str:
    """Why reading ended before a footer ("" for a cleanly closed log)."""
    if acc.closed:
        return ""  # at most the end magic after the footer is missing
    if stop is None or (isinstance(stop, (EndOfFile, struct.error)) and acc.end == size):
        return "no footer: the log was not closed (crash, kill, or still being written)"
    if isinstance(stop, (EndOfFile, struct.error)):
        return f"no footer, the last {size - acc.end} bytes are a partial record (the writer was stopped mid-write)"
    return f"corrupt record after byte {acc.end}: {stop}"


# ---------------------------------------------------------------------------- summary
def summarise(contents: LogContents) -> dict:
    """What happened in a run, as a JSON-ready dict; times are seconds since the log's first record (``t0_s``)."""
    ticks = contents.ticks
    times = [ticks.t[:1], ticks.t[-1:], np.array([r.t for r in (*contents.events, *contents.faults, *contents.supervisor)])]
    all_t = np.concatenate(times) if any(len(a) for a in times) else np.zeros(1)
    t0, t1 = float(np.min(all_t)), float(np.max(all_t))
    rel = lambda t: round(float(t) - t0, 6)  # noqa: E731
    rec = contents.recovery
    return {
        "path": str(contents.path),
        "robot": contents.robot,
        "closed_cleanly": rec.closed_cleanly,
        "recovered_bytes": rec.bytes_recovered,
        "file_bytes": rec.file_bytes,
        "note": rec.note,
        "t0_s": t0,
        "duration_s": round(t1 - t0, 6),
        "ticks": len(ticks),
        "tick_rate_hz": round((len(ticks) - 1) / float(ticks.t[-1] - ticks.t[0]), 3) if len(ticks) > 1 and ticks.t[-1] > ticks.t[0] else 0.0,
        "dropped_ticks": _dropped_ticks(contents),
        "states": [{"state": s, "first_t": rel(t)} for s, t in _first_entries(ticks)],
        "faults": [{"t": rel(f.t), "reason": f.reason} for f in contents.faults],
        "stops": [{"t": rel(t), "state": s, "reason": reason} for t, s, reason in _stops(contents)],
        "supervisor_interventions": _interventions(contents.supervisor),
        "events": len(contents.events),
        "objects": len(contents.objects),
    }


def _first_entries(ticks: Ticks) -> list[tuple[str, float]]:
    """Each state visited, in order of first entry, with that time."""
    seen: dict[str, float] = {}
    for i in _state_changes(ticks):
        seen.setdefault(str(ticks.state[i]), float(ticks.t[i]))
    return list(seen.items())


def _state_changes(ticks: Ticks) -> np.ndarray:
    """Indices of ticks whose state differs from the previous tick's (and the first tick)."""
    if not len(ticks):
        return np.zeros(0, dtype=int)
    return np.concatenate(([0], np.nonzero(ticks.state[1:] != ticks.state[:-1])[0] + 1))


def _stops(contents: LogContents) -> list[tuple[float, str, str]]:
    """Entries into a stop state (t, state, reason).

    From the ticks, each with the reason of the executive's nearest transition
    event into that state; plus transition events into a stop the ticks do not
    show (e.g. the tick stream ended first).
    """
    ticks = contents.ticks
    into = [(e.t, e.kind.rsplit("->", 1)[1], e.message) for e in contents.events if "->" in e.kind]
    into = [(t, state, message) for t, state, message in into if state in STOP_STATES]
    stops = []
    for i in _state_changes(ticks):
        state, t = str(ticks.state[i]), float(ticks.t[i])
        if state in STOP_STATES:
            near = [(abs(te - t), m) for te, s, m in into if s == state and abs(te - t) <= _MATCH_WINDOW_S]
            stops.append((t, state, min(near)[1] if near else ""))
    for te, state, message in into:
        if not any(s == state and abs(te - t) <= _MATCH_WINDOW_S for t, s, _ in stops):
            stops.append((te, state, message))
    return sorted(stops)


def _interventions(decisions: Iterable[SupervisorDecision]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for d in decisions:
        if d.reaction.lower() not in PASS_REACTIONS:
            counts[d.check] = counts.get(d.check, 0) + 1
    return dict(sorted(counts.items()))


def _dropped_ticks(contents: LogContents) -> int:
    """From the closing record of a clean log, else from the writer's overflow events."""
    closing = contents.metadata.get("log_close", {})
    if "dropped_ticks" in closing:
        return int(closing["dropped_ticks"])
    total = 0
    for e in contents.events:
        m = _OVERFLOW_COUNT.match(e.message) if e.kind == OVERFLOW_EVENT else None
        total += int(m.group(1)) if m else 0
    return total
