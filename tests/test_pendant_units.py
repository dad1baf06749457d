"""Pendant pieces without a robot: the waypoint file, the teach-speed cap of jobs, fault advice, the protocol."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rigvid.drivers.errors import ValidationError
from rigvid.runtime.pendant.advice import explain
from rigvid.runtime.pendant.jobs import TEACH_MARGIN, job_speed
from rigvid.runtime.pendant.protocol import decode, encode
from rigvid.runtime.pendant.waypoints import WaypointStore


def test_waypoints_persist_rename_and_delete(tmp_path):
    path = tmp_path / "w.json"
    store = WaypointStore(path, "sim-xarm7", 7)
    store.save("a", np.arange(7) * 0.1, np.eye(4))
    store.save("b", np.ones(7), np.eye(4))
    store.rename("a", "c")
    again = WaypointStore(path, "sim-xarm7", 7)
    assert [w.name for w in again.list()] == ["c", "b"]  # order kept through a rename
    np.testing.assert_allclose(again.get("c").q, np.arange(7) * 0.1)
    again.delete("b")
    assert [w.name for w in WaypointStore(path, "sim-xarm7", 7).list()] == ["c"]


@pytest.mark.parametrize("name, q, message", [
    ("home", np.zeros(7), "reserved"), ("bad name", np.zeros(7), "letters"), ("ok", np.zeros(6), "7 finite"),
    ("ok", np.r_[np.zeros(6), np.nan], "7 finite"),
])
def test_bad_waypoints_are_refused_and_nothing_is_written(tmp_path, name, q, message):
    store = WaypointStore(tmp_path / "w.json", "sim-xarm7", 7)
    with pytest.raises(ValidationError, match=message):
        store.save(name, q, np.eye(4))
    assert not (tmp_path / "w.json").exists()


def test_a_waypoint_file_of_another_robot_or_garbage_is_refused(tmp_path):
    path = tmp_path / "w.json"
    WaypointStore(path, "sim-aloha", 6).save("a", np.zeros(6), np.eye(4))
    with pytest.raises(ValidationError, match="sim-aloha"):
        WaypointStore(path, "sim-xarm7", 7)
    path.write_text("{not json")
    with pytest.raises(ValidationError, match="not a readable"):
        WaypointStore(path, "sim-xarm7", 7)


def test_jobs_are_capped_to_the_teach_speed():
    assert job_speed(1.0, peak_speed=0.5, teach_speed=0.25) == pytest.approx(TEACH_MARGIN * 0.5)
    assert job_speed(0.3, peak_speed=0.1, teach_speed=0.25) == 0.3  # already slow enough: the operator's override


def test_stops_are_explained_with_a_next_step():
    e = explain("protective_stop", "supervisor: TCP at [0.9, 0, 0.2] m would leave the workspace")
    assert "workspace" in e["what"] and e["next"].startswith("reset, then jog back")
    assert explain("estop", "e-stop: pendant")["next"].startswith("make the cell safe")
    assert explain("idle", "move done") is None


def test_protocol_lines_round_trip_and_refuse_non_json():
    line = encode({"id": 1, "cmd": "jog", "axis": "j1"})
    assert line.endswith(b"\n") and decode(line.strip()) == json.loads(line)
    with pytest.raises(Exception, match="JSON"):
        decode(b"{nope")
    with pytest.raises(ValueError):
        encode({"x": float("nan")})
