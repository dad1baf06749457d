"""``sim-xarm7-hil``: the real xArm7 driver against an in-process emulated controller on the MuJoCo stand-in.

The CI path of the xArm driver: :class:`~rigvid.drivers.xarm7.XArm7` (on the vendor's
unmodified ``XArmAPI``) talks TCP to :class:`~rigvid.sim_backends.xarm_controller.XArmControllerEmulator`,
whose plant is the simulated arm (:mod:`rigvid.sim_backends.xarm_sim_plant`). ``XArmAPI``
always uses ports 502 and 30001-30003, so each emulator gets a free loopback address
127.x.y.z. Real time only: the emulated controller keeps its own clock.
"""
from __future__ import annotations

import random
from dataclasses import dataclass

import numpy as np

from rigvid.drivers.errors import RigvidError
from rigvid.drivers.hal import MonotonicClock, Robot
from rigvid.drivers.xarm7 import XArm7, XArm7Config, XArmGripper
from rigvid.sim_backends.devices import SimCamera
from rigvid.sim_backends.robots import xarm7_scene
from rigvid.sim_backends.scene import SceneSpec
from rigvid.sim_backends.world import SimWorld
from rigvid.sim_backends.xarm_controller import XArmControllerEmulator
from rigvid.sim_backends.xarm_sim_plant import SimWorldXArmPlant

_HOST_ATTEMPTS = 20


def random_loopback_host(rng: random.Random) -> str:
    """An address of the 127/8 loopback network other than 127.0.0.1."""
    return f"127.{rng.randint(1, 254)}.{rng.randint(1, 254)}.{rng.randint(2, 254)}"


def start_emulator(plant: SimWorldXArmPlant, faults: str = "", host: str | None = None) -> XArmControllerEmulator:
    """Start an emulator for ``plant`` on ``host`` or on the first free random loopback address."""
    rng = random.Random()
    for _ in range(1 if host else _HOST_ATTEMPTS):
        emulator = XArmControllerEmulator(plant, host=host or random_loopback_host(rng), faults=faults,
                                          gripper=plant, description=plant.description)
        try:
            return emulator.start()
        except OSError as exc:
            if host:
                raise RigvidError(f"cannot serve the emulated xArm controller on {host} ({exc})") from None
    raise RigvidError(f"no free loopback address for the emulated xArm controller after {_HOST_ATTEMPTS} tries")


@dataclass
class HILRobot(Robot):
    """A :class:`Robot` whose ``close`` also stops the emulated controller."""

    emulator: XArmControllerEmulator | None = None

    def close(self) -> None:
        try:
            super().close()
        finally:
            for camera in self.cameras.values():
                camera.close()
            if self.emulator is not None:
                self.emulator.stop()


def sim_xarm7_hil(realtime: bool = True, faults: str = "", host: str | None = None, scene: SceneSpec | None = None,
                  config: XArm7Config = XArm7Config(), safety=None) -> HILRobot:
    """The xArm7 driver against an emulated controller moving the simulated arm; ``backend`` is the SimWorld."""
    if not realtime:
        raise RigvidError("sim-xarm7-hil runs in real time only (the emulated controller has its own clock); drop --lockstep")
    world = SimWorld(scene or xarm7_scene(), realtime=True)
    plant = SimWorldXArmPlant(world, "arm")
    emulator = start_emulator(plant, faults, host)
    description = plant.description
    arm = XArm7(emulator.address[0], description, safety, config)
    clock = MonotonicClock()
    return HILRobot(
        name="sim-xarm7-hil",
        arms={"arm": arm},
        grippers={"arm": XArmGripper(arm, config)},
        cameras={c.name: SimCamera(world, c.name, clock, own_process=True) for c in world.scene.cameras},
        clock=clock,
        descriptions={"arm": description},
        T_world_base={"arm": np.eye(4)},
        backend=world,
        emulator=emulator,
    )
