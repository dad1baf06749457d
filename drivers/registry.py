"""Robot registry: a name (``sim-xarm7``, ``xarm7``, ...) maps to a factory that builds a :class:`Robot`.

Factories are referenced by import path, so the runtime never imports a concrete
driver or the simulator until a robot of that kind is asked for.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass

from rigvid.drivers.errors import RigvidError
from rigvid.drivers.hal import Robot


@dataclass(frozen=True)
class RobotEntry:
    name: str
    kind: str  # "sim" or "hardware"
    summary: str
    factory: str  # "module:function" returning a Robot; keyword options are passed through
    descriptions: str  # "module:function" returning {arm key: RobotDescription}

    def load_descriptions(self) -> dict:
        return _resolve(self.descriptions)()


def _resolve(path: str):
    module, func = path.split(":")
    return getattr(importlib.import_module(module), func)


_SIM = "rigvid.sim_backends.robots"
_ALOHA = "rigvid.drivers.aloha"
_ENTRIES = {
    e.name: e
    for e in (
        RobotEntry("sim-xarm7", "sim", "UFACTORY xArm7 + xArm Gripper in MuJoCo", f"{_SIM}:sim_xarm7", f"{_SIM}:xarm7_descriptions"),
        RobotEntry("sim-aloha", "sim", "ALOHA ViperX 300 6DOF follower arm in MuJoCo", f"{_SIM}:sim_aloha", f"{_SIM}:aloha_descriptions"),
        RobotEntry(
            "sim-aloha-bimanual",
            "sim",
            "two ALOHA ViperX 300 arms facing each other across a table, in MuJoCo",
            f"{_SIM}:sim_aloha_bimanual",
            f"{_SIM}:aloha_bimanual_descriptions",
        ),
        RobotEntry(
            "sim-aloha-hil",
            "sim",
            "the real ALOHA driver on an emulated Dynamixel bus (pty) moving the MuJoCo arm, in real time",
            f"{_SIM}:sim_aloha_hil",
            f"{_SIM}:aloha_descriptions",
        ),
        RobotEntry(
            "aloha",
            "hardware",
            "ALOHA ViperX 300 6DOF follower arm on a Dynamixel bus; --port DEVICE [--calibration FILE]",
            f"{_ALOHA}:aloha",
            f"{_ALOHA}:aloha_descriptions",
        ),
        RobotEntry(
            "aloha-bimanual",
            "hardware",
            "two ALOHA follower arms on two Dynamixel buses; --port-left DEVICE --port-right DEVICE",
            f"{_ALOHA}:aloha_bimanual",
            f"{_ALOHA}:aloha_bimanual_descriptions",
        ),
        RobotEntry(
            "sim-can-arm",
            "sim",
            "the real CAN actuator driver on emulated MIT-mode actuators (python-can virtual bus) moving the MuJoCo "
            "ViperX 300, in real time",
            "rigvid.sim_backends.can_hil:sim_can_arm",
            f"{_SIM}:aloha_descriptions",
        ),
        RobotEntry(
            "can-arm",
            "hardware",
            "ViperX 300 built from MIT-mode CAN actuators (python-can); --can-config FILE [--can-channel NAME]",
            "rigvid.drivers.can_robot:can_arm",
            "rigvid.drivers.can_robot:can_arm_descriptions",
        ),
        RobotEntry("xarm7", "hardware", "UFACTORY xArm7 + xArm Gripper (xarm-python-sdk); --ip HOST", "rigvid.drivers.xarm7:xarm7_robot", "rigvid.drivers.xarm7:xarm7_descriptions"),
        RobotEntry(
            "sim-xarm7-hil",
            "sim",
            "the real xArm7 driver against an emulated controller moving the MuJoCo arm (hardware-in-the-loop)",
            "rigvid.sim_backends.xarm_hil:sim_xarm7_hil",
            f"{_SIM}:xarm7_descriptions",
        ),
    )
}


def entries() -> list[RobotEntry]:
    return list(_ENTRIES.values())


def entry(name: str) -> RobotEntry:
    try:
        return _ENTRIES[name]
    except KeyError:
        raise RigvidError(f"unknown robot {name!r}; known robots: {', '.join(sorted(_ENTRIES))}") from None


def create(name: str, **options) -> Robot:
    """Build robot ``name``; options (e.g. ``realtime=True`` for sims) go to its factory."""
    return _resolve(entry(name).factory)(**options)
