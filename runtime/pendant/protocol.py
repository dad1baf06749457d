"""The pendant protocol: JSON lines over a Unix-domain stream socket, and its client.

Every message is one JSON object on one line (UTF-8, ``\\n``-terminated).

* request  ``{"id": 7, "cmd": "jog", ...arguments}``
* response ``{"id": 7, "ok": true, "result": {...}}`` or ``{"id": 7, "ok": false, "error": "one line"}``
* after ``{"cmd": "subscribe", "period_s": 0.1}`` the server also pushes ``{"status": {...}}`` lines on
  that connection, at most one per period and always the newest: a slow reader misses snapshots,
  it never queues them up, and one that stops reading altogether is disconnected.

Units are SI (rad, m, s); commands and status fields are listed in docs/pendant.md.
"""
from __future__ import annotations

import itertools
import json
import socket
import threading
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from pathlib import Path

from rigvid.drivers.errors import RigvidError

#: A line longer than this is refused (a status snapshot is a few kB).
MAX_LINE = 1 << 20


class ServerUnavailable(RigvidError):
    """No server answers on the robot's socket."""


def encode(message: dict) -> bytes:
    return (json.dumps(message, separators=(",", ":"), allow_nan=False) + "\n").encode()


def decode(line: bytes) -> dict:
    try:
        msg = json.loads(line)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RigvidError(f"not a JSON line: {exc}") from None
    if not isinstance(msg, dict):
        raise RigvidError("a message must be a JSON object")
    return msg


class Client:
    """A connection to a pendant server; thread-safe. Responses and status pushes are read by one thread."""

    def __init__(self, path: Path, timeout_s: float = 5.0):
        self.path, self.timeout_s = Path(path), timeout_s
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.settimeout(None)  # not the default timeout the xArm SDK sets (1 s): an idle server is fine
        try:
            self._sock.connect(str(self.path))
        except OSError as exc:
            self._sock.close()
            raise ServerUnavailable(f"no rigvid server at {self.path} ({exc.strerror or exc})") from None
        self._ids = itertools.count(1)
        self._pending: dict[int, Future] = {}
        self._send_lock = threading.Lock()
        self._lock = threading.Lock()
        self.status: dict | None = None  # the newest pushed snapshot
        self.status_event = threading.Event()
        self.closed = False
        self._reader = threading.Thread(target=self._read_loop, name="rigvid-pendant-client", daemon=True)
        self._reader.start()

    def send(self, cmd: str, **args) -> Future:
        """Send a request without waiting; the future resolves to the result or raises the server's error."""
        if self.closed:
            raise ServerUnavailable(f"the connection to {self.path} is closed")
        fut: Future = Future()
        rid = next(self._ids)
        with self._lock:
            self._pending[rid] = fut
        try:
            with self._send_lock:
                self._sock.sendall(encode({"id": rid, "cmd": cmd, **args}))
        except OSError as exc:
            self._fail_all(ServerUnavailable(f"lost the server at {self.path} ({exc.strerror or exc})"))
        return fut

    def request(self, cmd: str, timeout_s: float | None = None, **args) -> dict:
        fut = self.send(cmd, **args)
        try:
            return fut.result(timeout=timeout_s or self.timeout_s)
        except FutureTimeout:
            raise ServerUnavailable(f"the server at {self.path} did not answer {cmd!r} within {timeout_s or self.timeout_s} s") from None

    def subscribe(self, period_s: float = 0.1) -> dict:
        return self.request("subscribe", period_s=period_s)

    def wait_status(self, predicate, timeout_s: float) -> dict:
        """Wait for a pushed status for which ``predicate(status)`` holds (needs :meth:`subscribe`)."""
        import time

        t_end = time.monotonic() + timeout_s
        while True:
            st = self.status
            if st is not None and predicate(st):
                return st
            remaining = t_end - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"status condition not reached in {timeout_s} s (last state {st and st.get('state')})")
            self.status_event.clear()
            self.status_event.wait(min(remaining, 0.1))

    def close(self) -> None:
        self.closed = True
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _read_loop(self) -> None:
        buf = b""
        try:
            while True:
                chunk = self._sock.recv(65536)
                if not chunk:
                    break
                buf += chunk
                if len(buf) > MAX_LINE and b"\n" not in buf:
                    break
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    if line:
                        self._dispatch(decode(line))
        except (OSError, RigvidError):
            pass
        self.closed = True
        self._fail_all(ServerUnavailable(f"the server at {self.path} closed the connection"))

    def _dispatch(self, msg: dict) -> None:
        if "status" in msg:
            self.status = msg["status"]
            self.status_event.set()
            return
        with self._lock:
            fut = self._pending.pop(msg.get("id"), None)
        if fut is None:
            return
        if msg.get("ok"):
            fut.set_result(msg.get("result", {}))
        else:
            fut.set_exception(RigvidError(msg.get("error", "unknown error")))

    def _fail_all(self, exc: Exception) -> None:
        with self._lock:
            pending, self._pending = self._pending, {}
        for fut in pending.values():
            if not fut.done():
                fut.set_exception(exc)
