"""The CAN arm config file (drivers/can_config.py): the shipped one loads, bad ones fail by name."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from rigvid.drivers.can_config import load_can_config, parse_can_config
from rigvid.drivers.errors import ValidationError
from rigvid.sim_backends.can_emulator import VX300S_CAN_CONFIG


@pytest.fixture(scope="module")
def shipped() -> dict:
    return yaml.safe_load(VX300S_CAN_CONFIG.read_text())


def test_the_shipped_vx300s_config_loads_in_joint_order():
    config = load_can_config(VX300S_CAN_CONFIG)
    description = config.description()
    assert tuple(a.name for a in config.joints) == description.arm_joints
    assert config.gripper.can_id == 0x07 and config.gripper_map.width_max_m == pytest.approx(0.072)
    shoulder = config.joints[1]
    assert (shoulder.model.name, shoulder.direction, shoulder.zero_offset_rad) == ("DM-J8009", -1, 0.3)
    assert shoulder.joint(shoulder.shaft(0.7)) == pytest.approx(0.7)
    assert shoulder.shaft(0.0) == pytest.approx(0.3) and shoulder.shaft(0.1) == pytest.approx(0.2)
    np.testing.assert_allclose(config.q_min, description.limits.q_min)  # no narrower limits given


def _broken(shipped: dict, edit) -> dict:
    data = copy.deepcopy(shipped)
    edit(data)
    return data


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(format="rigvid.plan"), r"expected format rigvid\.can_arm"),
    (lambda d: d.update(colour="red"), r"unknown key\(s\) colour"),
    (lambda d: d.pop("bus"), r"missing key\(s\) bus"),
    (lambda d: d.update(description="rigvid.drivers.descriptions.aloha:nothing"), r"cannot be loaded"),
    (lambda d: d["joints"].pop(2), r"joints elbow of aloha-vx300s have no actuator"),
    (lambda d: d["joints"][3].update(joint="elbow"), r"joints\[3\]: joint 'elbow' appears twice"),
    (lambda d: d["joints"][0].update(joint="hip"), r"joints\[0\]: joint 'hip' is not in aloha-vx300s"),
    (lambda d: d["joints"][1].update(model="AK80-9"), r"joints\[1\] \(shoulder\)\.model: unknown actuator model"),
    (lambda d: d["joints"][0].update(kp=600), r"joints\[0\] \(waist\)\.kp: 600\.0 outside \[0, 500\]"),
    (lambda d: d["joints"][0].update(kd=-1), r"\.kd: -1\.0 outside"),
    (lambda d: d["joints"][4].update(direction=2), r"joints\[4\] \(wrist_angle\)\.direction: must be 1 or -1"),
    (lambda d: d["joints"][0].update(zero_offset_rad=10.0), r"joints\[0\] \(waist\): joint range .* beyond the DM-J4340"),
    (lambda d: d["joints"][0].update(q_max=5.0), r"joints\[0\]\.q_max: 5\.0 outside"),
    (lambda d: d["joints"][5].update(can_id=0x02), r"wrist_rotate\.can_id 0x2 is already used by shoulder\.can_id"),
    (lambda d: d["gripper"].update(master_id=0x7FF), r"gripper\.master_id 0x7FF is reserved"),
    (lambda d: d["joints"][0].update(can_id=0x800), r"can_id: a standard CAN id"),
    (lambda d: d["bus"].update(bitrate=5_000_000), r"bus\.bitrate"),
    (lambda d: d.update(timing={"reply_timeout_s": 0.5, "lost_after_s": 0.1}), r"lost_after_s: 0\.1 outside"),
    (lambda d: d["gripper"].update(open_rad=-0.6213), r"open_rad and closed_rad must differ"),
])
def test_a_bad_config_fails_naming_the_entry(shipped, edit, message):
    with pytest.raises(ValidationError, match=message):
        parse_can_config(_broken(shipped, edit), "arm.yaml")


def test_narrower_joint_limits_are_kept(shipped):
    data = _broken(shipped, lambda d: d["joints"][0].update(q_min=-1.0, q_max=1.5))
    config = parse_can_config(data, "arm.yaml")
    assert (config.q_min[0], config.q_max[0]) == (-1.0, 1.5)


def test_unreadable_files_fail_in_one_line(tmp_path):
    with pytest.raises(ValidationError, match="no such file"):
        load_can_config(tmp_path / "absent.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("joints: [\n")
    with pytest.raises(ValidationError, match="unreadable"):
        load_can_config(bad)
