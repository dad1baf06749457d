"""The teach pendant, driven headless with Textual's pilot against a real server on sim-xarm7 (real time).

One server process serves the whole module (starting one costs a few seconds); every test begins
by bringing the arm back to idle. The server gets the deadline-miss tolerance the other real-time
tests use on this shared 2-vCPU machine.
"""
from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from rigvid.runtime.pendant import paths
from rigvid.runtime.pendant.launch import connect, start_server

ROBOT = "sim-xarm7"
MISS_LIMIT = "25"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    home = tmp_path_factory.mktemp("pendant")
    mp = pytest.MonkeyPatch()
    mp.setenv(paths.HOME_ENV, str(home))
    proc = start_server(ROBOT, ["--miss-limit", MISS_LIMIT])
    yield home
    with connect(ROBOT) as c:
        c.request("shutdown")
    proc.wait(15)
    mp.undo()


@pytest.fixture
def client(server):
    c = connect(ROBOT)
    c.subscribe(0.05)
    st = c.wait_status(lambda s: True, 5.0)
    if st["state"] in ("estop", "protective_stop", "fault"):
        c.request("reset")
    c.wait_status(lambda s: s["state"] == "idle" and s["activity"] is None and s["jog"] is None, 10.0)
    yield c
    c.close()


def _q(st) -> np.ndarray:
    return np.array([j["q"] for j in st["joints"]])


def _idle(st) -> bool:
    return st["state"] == "idle" and st["activity"] is None and st["jog"] is None


def _pilot(client, script, size=(130, 42)):
    """Run ``script(app, pilot)`` against the pendant app, headless."""
    from rigvid.runtime.pendant.app import PendantApp

    async def main():
        app = PendantApp(client, ROBOT)
        async with app.run_test(size=size) as pilot:
            await pilot.pause(0.3)
            await script(app, pilot)

    asyncio.run(main())


def _cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rigvid.runtime.cli", *args], capture_output=True, text=True, timeout=120)


# ---------------------------------------------------------------------- the pendant, headless
def test_holding_the_jog_key_moves_the_joint_and_releasing_it_stops_the_arm(client):
    q0 = _q(client.status)
    seen = {}

    async def script(app, pilot):
        t_press = time.monotonic()
        for _ in range(10):  # a held key: auto-repeat every 0.1 s renews the lease
            await pilot.press("right")
            await pilot.pause(0.1)
        seen["during"] = client.status["state"]
        t_release = time.monotonic()
        seen["held_s"] = t_release - t_press
        while not _idle(client.status) and time.monotonic() - t_release < 2.0:
            await pilot.pause(0.05)
        seen["stop_s"] = time.monotonic() - t_release

    _pilot(client, script)
    moved = _q(client.status) - q0
    assert seen["during"] == "moving"
    # 25 % of the 0.5 rad/s joint jog speed while held, plus at most the last lease after the release
    speed = 0.25 * 0.5
    assert speed * (seen["held_s"] - 0.3) < moved[0] < speed * (seen["held_s"] + 0.3) and np.abs(moved[1:]).max() < 1e-3
    assert seen["stop_s"] < 1.0  # lease (0.25 s) + a controlled stop


def test_a_step_jog_in_tool_mode_moves_the_tool_by_the_step(client):
    p0 = np.array(client.status["tcp"]["position_m"])

    async def script(app, pilot):
        await pilot.press("m", "m")  # joint -> base -> tool
        await pilot.press("down", "down")  # x -> y -> z
        await pilot.press("s")  # 10 mm steps
        await pilot.press("left")  # tool z points down for this pose: -z moves up
        await pilot.pause(0.3)
        client.wait_status(_idle, 10.0)
        assert "tool" in app.jog_text() and "axis z" in app.jog_text().replace("[b]", "").replace("[/b]", "")

    _pilot(client, script)
    dp = np.array(client.status["tcp"]["position_m"]) - p0
    assert dp[2] == pytest.approx(0.010, abs=0.0015) and np.hypot(dp[0], dp[1]) < 0.0015


def test_save_and_go_to_a_waypoint_from_the_waypoints_screen(client):
    async def script(app, pilot):
        await pilot.press("f2")
        await pilot.click("#wp-name")
        await pilot.press(*"pick")
        await pilot.click("#wp-save")
        await pilot.pause(0.5)
        assert "pick" in client.status["waypoints"]
        client.request("jog_step", axis="j2", distance=0.1)  # move away
        await pilot.pause(0.3)
        client.wait_status(_idle, 10.0)
        table = app.query_one("#wp-table")
        table.move_cursor(row=app._wp_names.index("pick"))
        await pilot.click("#wp-goto")
        await pilot.pause(0.4)
        client.wait_status(_idle, 20.0)

    _pilot(client, script)
    listing = client.request("waypoint_list")
    saved = next(w for w in listing["waypoints"] if w["name"] == "pick")
    assert np.abs(_q(client.status) - np.array(saved["q"])).max() < 2e-3
    assert client.status["message"].startswith("move done")
    assert json.loads(paths.waypoint_file(ROBOT).read_text())["waypoints"][-1]["name"] == "pick"  # persisted


def _test_plan(tmp_path):
    """A 3 s plan from home: the tool 6 cm sideways and back (a real plan file, validated by the server)."""
    from rigvid.drivers import registry
    from rigvid.runtime.trajectory.path import quintic
    from rigvid.runtime.trajectory.plan import Plan, PathStep, write_plan

    desc = registry.entry(ROBOT).load_descriptions()["arm"]
    model = desc.pinocchio_model
    data = model.createData()
    import pinocchio as pin

    pin.framesForwardKinematics(model, data, desc.home_q)
    T0 = data.oMf[model.getFrameId(desc.tcp_frame)].homogeneous
    t = np.arange(0.0, 3.0 + 1e-9, 0.02)
    T = np.repeat(T0[None], len(t), axis=0)
    T[:, 1, 3] += 0.06 * np.array([quintic(s) for s in 1.0 - np.abs(2.0 * t / t[-1] - 1.0)])
    plan = Plan(desc.name, desc.tcp_frame, desc.home_q.copy(), (PathStep("sideways", t, T),), np.eye(4), np.eye(4))
    return write_plan(plan, tmp_path / "plan.json")


def test_a_run_is_paused_resumed_and_e_stopped_from_the_run_screen(client, tmp_path):
    plan = _test_plan(tmp_path)
    log = {}

    async def script(app, pilot):
        await pilot.press("f3")
        await pilot.click("#plan-path")
        await pilot.press(*str(plan))
        await pilot.click("#job-plan")
        await pilot.pause(0.2)
        client.wait_status(lambda s: s["state"] == "executing", 60.0)
        await pilot.click("#job-pause")
        client.wait_status(lambda s: s["state"] == "paused" and s["at_rest"], 5.0)
        await pilot.pause(0.5)  # the path's speed ramps down within path_ramp_s
        log["paused_at"] = client.status["plan_time_s"]
        await pilot.pause(0.5)
        log["still"] = client.status["plan_time_s"]
        await pilot.click("#job-resume")
        client.wait_status(lambda s: s["state"] == "executing" and s["plan_time_s"] > log["still"] + 0.05, 5.0)
        await pilot.press("escape")  # the e-stop key, with the plan-path input on this screen
        log["estop"] = client.wait_status(lambda s: s["state"] == "estop", 3.0)
        await pilot.press("ctrl+r")
        client.wait_status(lambda s: s["state"] == "idle", 5.0)

    _pilot(client, script)
    assert log["still"] == pytest.approx(log["paused_at"], abs=1e-3)  # paused means the plan clock stands still
    assert log["estop"]["fault"]["next"].startswith("make the cell safe")
    assert log["estop"]["job"]["state"] in ("failed", "aborted", "running")
    assert client.wait_status(lambda s: s["job"]["state"] in ("failed", "aborted"), 3.0)


# ---------------------------------------------------------------------- the twins' JSON
def test_twin_commands_print_json_and_refuse_bad_input(client):
    st = json.loads(_cli("status", "--json").stdout)
    assert st["robot"] == ROBOT and len(st["joints"]) == 7 and st["safety"]["teach_speed_m_s"] <= 0.25
    q0 = _q(st)
    out = _cli("jog", "j3", "0.05", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["state"] == "idle" and report["q"][2] - q0[2] == pytest.approx(0.05, abs=2e-3)
    saved = json.loads(_cli("waypoint", "save", "twin_a", "--json").stdout)
    assert saved["name"] == "twin_a" and len(saved["q"]) == 7
    assert json.loads(_cli("waypoint", "rename", "twin_a", "twin_b", "--json").stdout)["name"] == "twin_b"
    names = [w["name"] for w in json.loads(_cli("waypoint", "list", "--json").stdout)["waypoints"]]
    assert "twin_b" in names and "twin_a" not in names
    assert json.loads(_cli("speed", "40", "--json").stdout)["speed_override"] == pytest.approx(0.4)
    before = _q(client.status)
    for bad, message in ((("jog", "j9", "0.1"), "jog axis"), (("jog", "j1", "0.5"), "jog step"),
                         (("speed", "150"), "percent"), (("waypoint", "goto", "nowhere"), "no waypoint"),
                         (("waypoint", "save", "home"), "reserved"), (("reset",), "nothing to reset")):
        res = _cli(*bad)
        assert res.returncode == 1 and message in res.stderr, (bad, res.stderr)
    time.sleep(0.2)
    assert np.abs(_q(client.status) - before).max() < 1e-4  # refused input moved nothing
    assert json.loads(_cli("waypoint", "delete", "twin_b", "--json").stdout)["name"] == "twin_b"
    _cli("speed", "25")


def test_estop_and_reset_twins(client):
    client.request("jog", axis="j1", direction=1.0, lease_s=0.5)
    res = json.loads(_cli("estop", "--json").stdout)
    assert res["command"] == "estop"
    client.wait_status(lambda s: s["state"] == "estop" and s["activity"] is None, 3.0)
    assert json.loads(_cli("reset", "--json").stdout)["command"] == "reset"
    client.wait_status(lambda s: s["state"] == "idle", 3.0)


# ---------------------------------------------------------------------- dead man and teach speed, in the server
def test_cartesian_jog_at_full_override_stays_below_the_teach_speed_and_a_lapsed_lease_stops(client):
    client.request("speed", percent=100.0)
    samples = []
    t_end = time.monotonic() + 0.8
    while time.monotonic() < t_end:
        client.request("jog", axis="y", direction=1.0, lease_s=0.25)
        st = client.status
        samples.append((st["t"], np.array(st["tcp"]["position_m"])))
        time.sleep(0.05)
    t_last = time.monotonic()  # the "key" is released: no more renewals
    st = client.wait_status(_idle, 3.0)
    client.request("speed", percent=25.0)
    stop_s = time.monotonic() - t_last
    t = np.array([s[0] for s in samples])
    p = np.array([s[1] for s in samples])
    # Speeds over windows of >= 0.15 s: a status's time stamp and its measured joints can be a tick
    # apart under load, which over one 50 ms sample alone reads as an 8 % speed error.
    j = np.searchsorted(t, t + 0.15)
    ok = j < len(t)
    v = np.linalg.norm(p[j[ok]] - p[ok], axis=1) / (t[j[ok]] - t[ok])
    assert 0.15 < v.max() <= 0.25 * 1.05  # it ran at teach speed, not faster
    assert stop_s < 1.0 and st["message"].startswith("aborted")


def test_a_disconnected_client_stops_its_jog(client, server):
    other = connect(ROBOT)
    other.request("jog", axis="j1", direction=-1.0, lease_s=0.6)
    client.wait_status(lambda s: s["jog"] is not None, 2.0)
    t0 = time.monotonic()
    other.close()
    client.wait_status(_idle, 3.0)
    assert time.monotonic() - t0 < 0.45  # well before the 0.6 s lease would have run out


def test_only_one_server_per_robot(server):
    res = _cli("serve", "--robot", ROBOT)
    assert res.returncode == 1 and "already runs" in res.stderr
