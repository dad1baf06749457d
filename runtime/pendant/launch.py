"""Finding a robot's server, or starting one in the background for a pendant."""
from __future__ import annotations

import os
import subprocess
import sys
import time

from rigvid.drivers.errors import RigvidError
from rigvid.runtime.pendant import paths
from rigvid.runtime.pendant.protocol import Client, ServerUnavailable

#: Opening a robot and compiling its IK kernels takes a few seconds on a slow machine.
START_TIMEOUT_S = 90.0


def connect(robot: str) -> Client:
    """A client of the running server for ``robot``; a clear error when there is none."""
    path = paths.socket_path(robot)
    try:
        return Client(path)
    except ServerUnavailable:
        raise ServerUnavailable(f"no rigvid server for {robot} (socket {path}); start one with `rigvid serve --robot {robot}` "
                                f"or `rigvid pendant --robot {robot}`") from None


def start_server(robot: str, extra_args: list[str] = (), timeout_s: float = START_TIMEOUT_S) -> subprocess.Popen:
    """Start ``rigvid serve`` for ``robot`` in its own session (it outlives a crashed pendant); wait until it answers."""
    log_path = paths.server_log(robot)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "rigvid.runtime.cli", "serve", "--robot", robot, *extra_args]
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log, start_new_session=True, env=os.environ.copy())
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            lines = log_path.read_text(errors="replace").strip().splitlines()
            raise RigvidError(f"the server for {robot} exited ({lines[-1] if lines else f'code {proc.returncode}'}); log: {log_path}")
        try:
            Client(paths.socket_path(robot), timeout_s=1.0).close()
            return proc
        except ServerUnavailable:
            time.sleep(0.2)
    proc.terminate()
    raise RigvidError(f"the server for {robot} did not answer within {timeout_s:.0f} s; log: {log_path}")
