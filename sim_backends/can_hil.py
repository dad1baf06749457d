"""``sim-can-arm``: the real CAN arm driver talking to emulated CAN actuators that move the MuJoCo arm.

The arm is the ViperX 300 (vx300s description and scene, as ``sim-aloha``) built from Damiao
MIT-mode actuators as drivers/descriptions/can_vx300s.yaml says. Driver
(:class:`~rigvid.drivers.can_arm.CanArm`) and emulator
(:class:`~rigvid.sim_backends.can_emulator.CanBusEmulator`) share one python-can ``virtual``
channel, unique per robot, in this process; everything runs in real time.
"""
from __future__ import annotations

import itertools
import os
from dataclasses import replace

from rigvid.drivers.can_arm import CanArm
from rigvid.drivers.can_bus import open_bus
from rigvid.drivers.can_config import BusConfig, CanArmConfig, Timing, load_can_config
from rigvid.drivers.hal import RobotWithClosers
from rigvid.sim_backends.can_emulator import VX300S_CAN_CONFIG, CanBusEmulator, CanHil, actuators_for, sim_plant
from rigvid.sim_backends.robots import aloha_scene, hil_robot
from rigvid.sim_backends.scene import SceneSpec

#: The emulator's thread shares the CPU (and the GIL) with the control loop on loaded CI machines:
#: the driver tolerates a longer silence before it calls an actuator lost than on hardware.
HIL_TIMING = Timing(reply_timeout_s=0.005, lost_after_s=0.25, retries=2)
_channels = itertools.count()


def hil_config(config: CanArmConfig | None = None) -> CanArmConfig:
    """The shipped ViperX config on a fresh in-process virtual channel, with :data:`HIL_TIMING`."""
    config = config or load_can_config(VX300S_CAN_CONFIG)
    channel = f"rigvid-sim-can-arm-{os.getpid()}-{next(_channels)}"
    return replace(config, bus=BusConfig("virtual", channel, config.bus.bitrate), timing=HIL_TIMING)


def sim_can_arm(realtime: bool = True, scene: SceneSpec | None = None, faults: str = "",
                full_resolution: bool = False) -> RobotWithClosers:
    """Registry ``sim-can-arm``. Always real time (``realtime=False`` only means the caller's
    thread runs the executive); ``faults`` is an emulator fault spec (``rigvid sim can-bus --help``);
    ``robot.backend`` is a :class:`~rigvid.sim_backends.can_emulator.CanHil`."""
    config = hil_config()
    spec = scene or aloha_scene(full_resolution=full_resolution)
    world, plant = sim_plant(config, spec)
    emulator = CanBusEmulator(open_bus(config.bus), actuators_for(config, plant.gripper), plant, faults).start()
    try:
        arm = CanArm(config, name="sim-can-arm:arm")
        return hil_robot("sim-can-arm", spec, world, arm, CanHil(world, plant, emulator), emulator.stop)
    except BaseException:
        emulator.stop()
        raise
