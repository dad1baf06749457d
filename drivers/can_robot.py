"""Registry ``can-arm``: a real arm of MIT-mode CAN actuators, from its config file.

``rigvid run PLAN --robot can-arm --can-config my_arm.yaml [--can-channel can1]``. The registry
lists the robot's description before a config is read (plans are checked against it), so
``can-arm`` is the ViperX 300 built from CAN actuators (drivers/descriptions/can_vx300s.yaml is a
starting config); an arm with another description gets its own registry entry pointing at
:func:`can_arm` with its description (README, "Bringing a CAN arm under rigvid").
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from rigvid.drivers.can_arm import CanArm
from rigvid.drivers.can_config import load_can_config
from rigvid.drivers.descriptions.aloha import vx300s
from rigvid.drivers.errors import RigvidError
from rigvid.drivers.hal import MonotonicClock, RobotWithClosers


def can_arm_descriptions() -> dict:
    return {"arm": vx300s()}


def can_arm(can_config: str | None = None, can_channel: str | None = None, expect: str = "aloha-vx300s") -> RobotWithClosers:
    """The arm ``can_config`` describes; ``can_channel`` overrides the config's bus channel."""
    if not can_config:
        raise RigvidError("can-arm needs its actuator config: --can-config FILE (see docs/formats.md, CAN arm config)")
    config = load_can_config(can_config)
    if can_channel:
        config = replace(config, bus=replace(config.bus, channel=can_channel))
    arm = CanArm(config, name=f"can-arm:{config.bus.channel}")
    if arm.description.name != expect:
        raise RigvidError(f"{can_config}: describes {arm.description.name!r}, but the can-arm entry is the {expect!r}; "
                          "register a robot entry for this description")
    grippers = {"arm": arm.gripper} if arm.gripper else {}
    return RobotWithClosers(name="can-arm", arms={"arm": arm}, grippers=grippers, cameras={}, clock=MonotonicClock(),
                            descriptions={"arm": arm.description}, T_world_base={"arm": np.eye(4)})
