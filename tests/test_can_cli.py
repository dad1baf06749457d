"""``sim-can-arm`` end to end from the command line, and ``rigvid sim can-bus``."""
from __future__ import annotations

import argparse
import json
import threading
import time

import can
import numpy as np
import pinocchio as pin
import pytest

from rigvid.drivers import can_mit
from rigvid.drivers.descriptions.aloha import vx300s
from rigvid.drivers.frames import make_T
from rigvid.runtime.cli import main
from rigvid.runtime.trajectory.plan import GripperStep, PathStep, Plan, write_plan
from rigvid.sim_backends import can_bus_cli


def _vx300s_plan() -> Plan:
    """From home: the tool 4 cm sideways and 3 cm down, close the jaws to 3 cm, and back (about 5 s)."""
    d = vx300s()
    model = d.pinocchio_model
    data = model.createData()
    pin.framesForwardKinematics(model, data, d.home_q)
    T0 = data.oMf[model.getFrameId(d.tcp_frame)].homogeneous
    t = np.linspace(0.0, 2.0, 101)
    s = 10 * (t / 2) ** 3 - 15 * (t / 2) ** 4 + 6 * (t / 2) ** 5  # quintic: at rest at both ends
    out = np.array([make_T(T0[:3, :3], T0[:3, 3] + si * np.array([0.0, 0.04, -0.03])) for si in s])
    return Plan(robot=d.name, tcp_frame=d.tcp_frame, q_start=d.home_q.copy(),
                steps=(PathStep("out", t, out), GripperStep("close", "close", 0.03, None, 0.5),
                       PathStep("back", t, out[::-1].copy())),
                T_obj_ee=np.eye(4), T_base_cam=np.eye(4))


def test_rigvid_run_a_plan_on_sim_can_arm(tmp_path, capsys):
    plan = write_plan(_vx300s_plan(), tmp_path / "plan.json")
    # real time with the emulator in this process on shared CI cores: tolerate a longer run of misses (still counted)
    code = main(["run", str(plan), "--robot", "sim-can-arm", "--miss-limit", "25", "--json", "--log", str(tmp_path / "run.mcap")])
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0, report
    assert report["ok"] and report["state"] == "idle", report
    assert report["tracking"]["rms_pos_err_mm"] < 5.0, report["tracking"]
    assert (tmp_path / "run.mcap").stat().st_size > 0


def test_rigvid_bench_loop_on_sim_can_arm(capsys):
    assert main(["bench", "loop", "--robot", "sim-can-arm", "--seconds", "2", "--neighbour", "none", "--json"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["robot"] == "sim-can-arm" and result["rate_hz"] == 50.0
    assert result["ticks"] >= 90  # 2 s at 50 Hz, a few lost to stalls at most
    assert result["deadline_miss_ratio"] < 0.2, result


def _args(**overrides) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    can_bus_cli.add_arguments(parser)
    return parser.parse_args([f"--{k.replace('_', '-')}={v}" for k, v in overrides.items()])


def test_sim_can_bus_serves_a_python_can_client(capsys):
    stop = threading.Event()
    codes = []
    server = threading.Thread(target=lambda: codes.append(can_bus_cli.serve(
        _args(interface="virtual", channel="test-sim-can-bus"), stop)))
    server.start()
    client = can.Bus(interface="virtual", channel="test-sim-can-bus")
    try:
        deadline = time.monotonic() + 10.0
        while "virtual test-sim-can-bus" not in capsys.readouterr().out and time.monotonic() < deadline:
            time.sleep(0.05)  # the first line says the emulator is up
        client.send(can.Message(arbitration_id=0x01, data=can_mit.special_frame(can_mit.Special.ENABLE), is_extended_id=False))
        reply = client.recv(1.0)
        assert reply is not None and reply.arbitration_id == 0x11  # the waist's master id
        assert can_mit.unpack_reply(reply.data, can_mit.MODELS["DM-J4340"]).error == can_mit.ErrorCode.ENABLED
    finally:
        client.shutdown()
        stop.set()
        server.join(5.0)
    assert codes == [0]


@pytest.mark.parametrize("overrides, message", [
    ({"faults": "meteor=1"}, "unknown fault 'meteor'"),
    ({"interface": "no-such-interface"}, "cannot open CAN channel 'vcan0' on interface 'no-such-interface'"),
])
def test_sim_can_bus_refuses_bad_options_in_one_line(overrides, message, capsys):
    assert can_bus_cli.serve(_args(**overrides), threading.Event()) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    ([], "can-arm needs its actuator config: --can-config FILE"),
    (["--can-config", "missing.yaml"], "CAN arm config missing.yaml: no such file"),
    (["--can-config", str(can_bus_cli.ROBOTS["sim-can-arm"]), "--can-channel", "rigvid-test-none"],
     "cannot open CAN channel 'rigvid-test-none' on interface 'socketcan'"),
])
def test_the_hardware_entry_refuses_before_anything_moves(extra, message, capsys):
    assert main(["home", "--robot", "can-arm", *extra]) != 0
    assert message in capsys.readouterr().err
