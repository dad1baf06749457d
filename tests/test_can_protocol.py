"""MIT-mode frames (drivers/can_mit.py): bit layout, round trips, range errors."""
from __future__ import annotations

import math

import numpy as np
import pytest

from rigvid.drivers import can_mit
from rigvid.drivers.can_mit import Command, Reply, Special
from rigvid.drivers.errors import ValidationError

J4310 = can_mit.MODELS["DM-J4310"]  # +-12.5 rad, +-30 rad/s, +-10 N m


def _step(lo: float, hi: float, bits: int) -> float:
    return (hi - lo) / ((1 << bits) - 1)


def test_command_layout_puts_each_field_in_its_bits():
    # Range ends map to all-zero / all-one fields, so the field boundaries are visible in the bytes.
    lo = Command(-J4310.p_max, -J4310.v_max, 0.0, 0.0, -J4310.t_max)
    assert can_mit.pack_command(lo, J4310) == bytes(8)
    only_position = Command(J4310.p_max, -J4310.v_max, 0.0, 0.0, -J4310.t_max)
    assert can_mit.pack_command(only_position, J4310).hex() == "ffff000000000000"
    only_kp = Command(-J4310.p_max, -J4310.v_max, 500.0, 0.0, -J4310.t_max)
    assert can_mit.pack_command(only_kp, J4310).hex() == "0000000fff000000"
    only_torque = Command(-J4310.p_max, -J4310.v_max, 0.0, 0.0, J4310.t_max)
    assert can_mit.pack_command(only_torque, J4310).hex() == "0000000000000fff"


@pytest.mark.parametrize("name", sorted(can_mit.MODELS))
def test_command_round_trip_within_half_a_step(name):
    m = can_mit.MODELS[name]
    rng = np.random.default_rng(3)
    for _ in range(200):
        cmd = Command(rng.uniform(-m.p_max, m.p_max), rng.uniform(-m.v_max, m.v_max), rng.uniform(*m.kp_range),
                      rng.uniform(*m.kd_range), rng.uniform(-m.t_max, m.t_max))
        back = can_mit.unpack_command(can_mit.pack_command(cmd, m), m)
        assert abs(back.position - cmd.position) <= _step(-m.p_max, m.p_max, 16) / 2 + 1e-12
        assert abs(back.velocity - cmd.velocity) <= _step(-m.v_max, m.v_max, 12) / 2 + 1e-12
        assert abs(back.kp - cmd.kp) <= _step(*m.kp_range, 12) / 2 + 1e-12
        assert abs(back.kd - cmd.kd) <= _step(*m.kd_range, 12) / 2 + 1e-12
        assert abs(back.torque - cmd.torque) <= _step(-m.t_max, m.t_max, 12) / 2 + 1e-12


def test_reply_round_trip_keeps_error_id_and_temperatures():
    reply = Reply(can_id_nibble=0x5, error=can_mit.ErrorCode.ROTOR_OVER_TEMPERATURE, position=-1.234, velocity=2.5,
                  torque=-3.75, t_mos_c=41, t_rotor_c=97)
    data = can_mit.pack_reply(reply, J4310)
    assert data[0] == 0xC5  # error in the high nibble, id in the low one
    assert data[6:] == bytes([41, 97])
    back = can_mit.unpack_reply(data, J4310)
    assert (back.can_id_nibble, back.error, back.t_mos_c, back.t_rotor_c) == (5, 0xC, 41, 97)
    assert back.position == pytest.approx(-1.234, abs=_step(-12.5, 12.5, 16))
    assert back.velocity == pytest.approx(2.5, abs=_step(-30, 30, 12))
    assert back.torque == pytest.approx(-3.75, abs=_step(-10, 10, 12))


def test_a_measured_value_beyond_the_range_saturates_in_the_reply():
    back = can_mit.unpack_reply(can_mit.pack_reply(Reply(1, 1, 20.0, -99.0, 50.0, 30, 30), J4310), J4310)
    assert (back.position, back.velocity, back.torque) == (pytest.approx(12.5), pytest.approx(-30.0), pytest.approx(10.0))


@pytest.mark.parametrize("field, value, word", [
    ("position", 12.6, "position"), ("velocity", -30.5, "velocity"), ("kp", 501.0, "kp"), ("kd", -0.1, "kd"),
    ("torque", 10.01, "torque"), ("position", math.nan, "position"),
])
def test_a_command_outside_the_model_range_is_refused_by_name(field, value, word):
    values = dict(position=0.0, velocity=0.0, kp=10.0, kd=1.0, torque=0.0)
    values[field] = value
    with pytest.raises(ValidationError, match=word):
        can_mit.pack_command(Command(**values), J4310)


def test_special_frames_and_the_state_request():
    assert can_mit.special_frame(Special.ENABLE).hex() == "fffffffffffffffc"
    assert can_mit.special_frame(Special.DISABLE).hex() == "fffffffffffffffd"
    assert can_mit.special_frame(Special.SET_ZERO).hex() == "fffffffffffffffe"
    assert can_mit.special_frame(Special.CLEAR_ERROR).hex() == "fffffffffffffffb"
    for kind in Special:
        assert can_mit.parse_special(can_mit.special_frame(kind)) is kind
    assert can_mit.parse_special(can_mit.pack_command(Command(0, 0, 10, 1, 0), J4310)) is None
    assert can_mit.refresh_frame(0x123) == bytes([0x23, 0x01, 0xCC, 0, 0, 0, 0, 0])
    assert can_mit.parse_refresh(can_mit.refresh_frame(0x123)) == 0x123


def test_frames_of_the_wrong_length_and_unknown_models_are_refused():
    with pytest.raises(ValidationError, match="8 bytes"):
        can_mit.unpack_reply(b"\x00" * 6, J4310)
    with pytest.raises(ValidationError, match="unknown actuator model 'AK80-9'"):
        can_mit.model("AK80-9")


def test_error_codes_read_in_plain_language():
    assert not can_mit.is_fault(can_mit.ErrorCode.ENABLED) and not can_mit.is_fault(can_mit.ErrorCode.DISABLED)
    assert can_mit.is_fault(can_mit.ErrorCode.OVERLOAD)
    assert "coil over-temperature" in can_mit.describe_error(0xC)
    assert can_mit.describe_error(0x3) == "unknown error 0x3"
