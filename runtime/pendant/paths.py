"""Where the pendant keeps its files: the data directory, each robot's socket, waypoints and server log.

The data directory is ``$RIGVID_HOME`` when set (tests point it at a temporary folder), else
``~/.local/share/rigvid``. One server per robot name, so every file is keyed by the robot's name.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

from rigvid.drivers.errors import RigvidError

HOME_ENV = "RIGVID_HOME"
#: sun_path of a Unix-domain socket holds 108 bytes including the terminating NUL (Linux).
MAX_SOCKET_PATH = 107
_SAFE = re.compile(r"[^A-Za-z0-9_.-]")


def data_dir() -> Path:
    env = os.environ.get(HOME_ENV)
    return Path(env).expanduser() if env else Path.home() / ".local" / "share" / "rigvid"


def _key(robot: str) -> str:
    return _SAFE.sub("_", robot)


def socket_path(robot: str) -> Path:
    path = data_dir() / "run" / f"{_key(robot)}.sock"
    if len(os.fsencode(path)) > MAX_SOCKET_PATH:
        raise RigvidError(f"socket path {path} is longer than {MAX_SOCKET_PATH} bytes; set {HOME_ENV} to a shorter folder")
    return path


def waypoint_file(robot: str) -> Path:
    return data_dir() / "waypoints" / f"{_key(robot)}.json"


def server_log(robot: str) -> Path:
    return data_dir() / "logs" / f"serve-{_key(robot)}.log"


def job_dir(robot: str) -> Path:
    """Run folders of demo jobs started from the pendant."""
    return data_dir() / "jobs" / _key(robot)
