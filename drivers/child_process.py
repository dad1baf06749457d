"""A worker in a Python process of its own, on the other end of a socket pair.

A plain subprocess rather than multiprocessing's spawn: the child does not re-import the
caller's main module (a script without a ``__main__`` guard can start one), and the
parent holds no end of the child's socket, so a child that dies is an end of input at
once rather than a silent wait. It starts off the control CPU. Messages are
multiprocessing's :class:`~multiprocessing.connection.Connection` (pickles and raw bytes).
"""
from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
from multiprocessing.connection import Connection

from rigvid.drivers.realtime import starting_off_control_cpu

_BOOT = "import sys; from multiprocessing.connection import Connection; from {module} import {function}; " \
        "{function}(Connection(int(sys.argv[1])))"


class ChildProcess:
    """``function(conn)`` of ``module`` run in a new interpreter; :attr:`conn` is this end."""

    def __init__(self, module: str, function: str):
        ours, theirs = socket.socketpair()
        for end in (ours, theirs):  # not the default timeout a library may have set (the xArm SDK sets 1 s)
            end.setblocking(True)
        with theirs, starting_off_control_cpu():
            self._proc = subprocess.Popen([sys.executable, "-c", _BOOT.format(module=module, function=function),
                                           str(theirs.fileno())], pass_fds=[theirs.fileno()])
        self.conn = Connection(ours.detach())

    @property
    def pid(self) -> int:
        return self._proc.pid

    def alive(self) -> bool:
        return self._proc.poll() is None

    def exit_status(self, wait_s: float = 1.0) -> str:
        """How the child ended, in words (after up to ``wait_s`` for it to end)."""
        try:
            code = self._proc.wait(wait_s)
        except subprocess.TimeoutExpired:
            return "still running"
        return f"killed by signal {-code}" if code < 0 else f"exit code {code}"

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close our end (the child sees the end of its input and exits); kill it if it does not."""
        with contextlib.suppress(OSError):
            self.conn.close()
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(1.0)
