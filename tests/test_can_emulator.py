"""The CAN actuator emulator seen by a plain python-can client (no rigvid driver): the issue's "done when".

The client speaks MIT mode with hand-built frames; only the field packing comes from
drivers/can_mit.py (its bit layout is pinned by tests/test_can_protocol.py).
"""
from __future__ import annotations

import itertools
import time

import can
import pytest

from rigvid.drivers import can_mit
from rigvid.drivers.can_mit import Command
from rigvid.sim_backends.can_emulator import start_emulator

ELBOW_ID, ELBOW_MASTER = 0x03, 0x13  # drivers/descriptions/can_vx300s.yaml: DM-J4340, zero offset -0.5 rad
J4340 = can_mit.MODELS["DM-J4340"]
ENABLE = b"\xff" * 7 + b"\xfc"
DISABLE = b"\xff" * 7 + b"\xfd"
SET_ZERO = b"\xff" * 7 + b"\xfe"
_channels = itertools.count()


@pytest.fixture
def rig():
    channel = f"test-can-emulator-{next(_channels)}"
    emulator = start_emulator(can.Bus(interface="virtual", channel=channel))
    client = can.Bus(interface="virtual", channel=channel)
    try:
        yield emulator, client
    finally:
        client.shutdown()
        emulator.stop()


def _exchange(client: can.BusABC, can_id: int, data: bytes) -> can_mit.Reply:
    client.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        msg = client.recv(0.5)
        if msg is not None and msg.arbitration_id == ELBOW_MASTER:
            return can_mit.unpack_reply(msg.data, J4340)
    raise AssertionError("no reply from the elbow actuator")


def _command(position: float) -> bytes:
    return can_mit.pack_command(Command(position, 0.0, 120.0, 2.5, 0.0), J4340)


def test_a_plain_client_enables_an_actuator_and_its_replies_follow_the_commands(rig):
    emulator, client = rig
    first = _exchange(client, ELBOW_ID, ENABLE)
    assert first.error == can_mit.ErrorCode.ENABLED and first.can_id_nibble == ELBOW_ID
    assert first.position == pytest.approx(-0.5, abs=0.01)  # mounted with zero_offset_rad -0.5: joint 0 rad
    assert 20 <= first.t_rotor_c <= 60
    start = first.position
    target = start + 0.4
    replies = []
    for k in range(1, 76):  # a 1.5 s ramp at 50 Hz, then hold
        replies.append(_exchange(client, ELBOW_ID, _command(start + 0.4 * min(k / 50, 1.0))))
        time.sleep(0.02)
    positions = [r.position for r in replies]
    assert positions[-1] == pytest.approx(target, abs=0.01), "the shaft ends where it was sent"
    assert positions[25] == pytest.approx(start + 0.2, abs=0.05), "and follows the ramp on the way"
    assert all(b >= a - 0.005 for a, b in zip(positions, positions[1:])), "without going back"
    assert max(r.velocity for r in replies) > 0.1
    q_world, _ = emulator.world.arm_state("arm")
    assert q_world[2] == pytest.approx(0.4, abs=0.01), "the MuJoCo elbow moved by the commanded 0.4 rad"


def test_a_disabled_actuator_answers_but_does_not_move(rig):
    emulator, client = rig
    before = _exchange(client, 0x7FF, can_mit.refresh_frame(ELBOW_ID))
    assert before.error == can_mit.ErrorCode.DISABLED
    for _ in range(20):
        reply = _exchange(client, ELBOW_ID, _command(before.position + 0.5))
        time.sleep(0.01)
    assert reply.error == can_mit.ErrorCode.DISABLED
    assert reply.position == pytest.approx(before.position, abs=0.005)
    _exchange(client, ELBOW_ID, ENABLE)
    _exchange(client, ELBOW_ID, DISABLE)
    assert not emulator.actuator(ELBOW_ID).enabled


def test_set_zero_makes_the_present_angle_zero(rig):
    _, client = rig
    assert _exchange(client, ELBOW_ID, SET_ZERO).position == pytest.approx(0.0, abs=0.001)
    assert _exchange(client, 0x7FF, can_mit.refresh_frame(ELBOW_ID)).position == pytest.approx(0.0, abs=0.001)


def test_an_injected_over_temperature_reports_error_0xc_and_switches_off(rig):
    emulator, client = rig
    _exchange(client, ELBOW_ID, ENABLE)
    emulator.set_faults(f"overtemp={ELBOW_ID}")
    time.sleep(0.05)
    reply = _exchange(client, ELBOW_ID, _command(0.0))
    assert reply.error == can_mit.ErrorCode.ROTOR_OVER_TEMPERATURE and reply.t_rotor_c >= 100
    assert not emulator.actuator(ELBOW_ID).enabled
    assert _exchange(client, ELBOW_ID, ENABLE).error == can_mit.ErrorCode.ROTOR_OVER_TEMPERATURE, "latched"
    assert _exchange(client, ELBOW_ID, b"\xff" * 7 + b"\xfb").error == can_mit.ErrorCode.DISABLED, "cleared"


def test_injected_error_frames_and_bus_off_reach_the_client(rig):
    emulator, client = rig
    emulator.set_faults("errors=2,busoff")
    frames = []
    deadline = time.monotonic() + 1.0
    while len(frames) < 3 and time.monotonic() < deadline:
        msg = client.recv(0.1)
        if msg is not None and msg.is_error_frame:
            frames.append(msg.arbitration_id)
    assert frames == [0x088, 0x088, 0x040]  # bus errors (protocol violation), then bus-off
    client.send(can.Message(arbitration_id=0x7FF, data=can_mit.refresh_frame(ELBOW_ID), is_extended_id=False))
    assert client.recv(0.2) is None, "a bus-off bus is silent"
