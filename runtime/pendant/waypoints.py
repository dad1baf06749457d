"""Named joint configurations of one robot, kept in a JSON file (``rigvid.waypoints`` v1).

The server is the file's only writer (paths.waypoint_file); every change is written atomically, so
a crash never leaves half a file. A waypoint stores the joints (rad), which is what ``goto`` moves
to, and the tool pose they gave, T_base_tcp, for people and scripts to read. ``home`` is reserved:
it always means the robot description's home configuration.
"""
from __future__ import annotations

import json
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rigvid.drivers.errors import ValidationError
from rigvid.runtime.trajectory.files import write_text_atomic

FORMAT_NAME = "rigvid.waypoints"
FORMAT_VERSION = 1
RESERVED = ("home",)
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,39}$")


@dataclass(frozen=True)
class Waypoint:
    name: str
    q: np.ndarray  # rad, one per joint
    T_base_tcp: np.ndarray  # 4x4, m
    saved_at: str  # UTC, ISO 8601 (metadata only)

    def to_dict(self) -> dict:
        return {"name": self.name, "q": [float(v) for v in self.q], "T_base_tcp": np.round(self.T_base_tcp, 9).tolist(),
                "saved_at": self.saved_at}


def check_name(name: str) -> str:
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValidationError(f"waypoint name {name!r}: 1-40 letters, digits, '_', '-' or '.', starting with a letter or digit")
    if name.lower() in RESERVED:
        raise ValidationError(f"waypoint name {name!r} is reserved (it always means the robot's home configuration)")
    return name


class WaypointStore:
    """The waypoints of ``robot`` (a registered robot name) with ``dof`` joints, in ``path``."""

    def __init__(self, path: Path, robot: str, dof: int):
        self.path, self.robot, self.dof = Path(path), robot, dof
        self._points: dict[str, Waypoint] = self._read() if self.path.exists() else {}

    def list(self) -> list[Waypoint]:
        return list(self._points.values())

    def get(self, name: str) -> Waypoint:
        if name not in self._points:
            known = ", ".join(self._points) or "none saved yet"
            raise ValidationError(f"no waypoint {name!r} for {self.robot} (known: {known})")
        return self._points[name]

    def save(self, name: str, q: np.ndarray, T_base_tcp: np.ndarray) -> Waypoint:
        """Add or overwrite ``name``."""
        check_name(name)
        q = np.asarray(q, dtype=float)
        if q.shape != (self.dof,) or not np.all(np.isfinite(q)):
            raise ValidationError(f"waypoint {name!r}: q must be {self.dof} finite joint angles")
        wp = Waypoint(name, q.copy(), np.asarray(T_base_tcp, float).copy(), time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        self._points[name] = wp
        self._write()
        return wp

    def rename(self, old: str, new: str) -> Waypoint:
        wp = self.get(old)
        check_name(new)
        if new in self._points and new != old:
            raise ValidationError(f"waypoint {new!r} already exists; delete it first")
        self._points = {(new if k == old else k): (Waypoint(new, wp.q, wp.T_base_tcp, wp.saved_at) if k == old else v)
                        for k, v in self._points.items()}
        self._write()
        return self._points[new]

    def delete(self, name: str) -> Waypoint:
        wp = self.get(name)
        del self._points[name]
        self._write()
        return wp

    def _write(self) -> None:
        doc = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "robot": self.robot,
               "waypoints": [wp.to_dict() for wp in self._points.values()]}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.path, json.dumps(doc, indent=2) + "\n")

    def _read(self) -> dict[str, Waypoint]:
        where = str(self.path)
        try:
            doc = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValidationError(f"{where}: not a readable waypoint file ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME or doc.get("version") != FORMAT_VERSION:
            raise ValidationError(f"{where}: not a {FORMAT_NAME} v{FORMAT_VERSION} file")
        if doc.get("robot") != self.robot:
            raise ValidationError(f"{where}: waypoints of {doc.get('robot')!r}, not {self.robot!r}")
        points = {}
        for i, w in enumerate(doc.get("waypoints", [])):
            try:
                name = check_name(w["name"])
                q = np.asarray(w["q"], dtype=float)
                T = np.asarray(w["T_base_tcp"], dtype=float)
            except (KeyError, TypeError, ValueError) as exc:
                raise ValidationError(f"{where}: waypoint {i} is malformed ({exc})") from None
            if q.shape != (self.dof,) or not np.all(np.isfinite(q)) or T.shape != (4, 4):
                raise ValidationError(f"{where}: waypoint {name!r} needs {self.dof} finite joint angles and a 4x4 T_base_tcp")
            points[name] = Waypoint(name, q, T, str(w.get("saved_at", "")))
        return points
