"""Emulated MIT-mode CAN actuators on any python-can bus, backed by a plant (the MuJoCo stand-in).

Entry point (one process, e.g. a test, can hold the emulator and a plain python-can client)::

    import can
    from rigvid.sim_backends.can_emulator import start_emulator

    emulator = start_emulator(can.Bus(interface="virtual", channel="arm"))   # the ViperX preset
    client = can.Bus(interface="virtual", channel="arm")
    client.send(can.Message(arbitration_id=0x01, data=b"\\xff" * 7 + b"\\xfc", is_extended_id=False))
    print(client.recv(0.1))            # the reply on master id 0x11
    emulator.stop()                     # also shuts the emulator's bus down

python-can's ``virtual`` interface does not cross process boundaries; across processes use a
kernel interface (``rigvid sim can-bus --interface socketcan --channel vcan0``).

The serving thread receives every frame, hands those addressed to an actuator (its CAN id, or
the refresh request on 0x7FF) to it, steps the plant once per batch of frames (so one command
to every actuator moves the arm as one), then sends each reply on the actuator's master id,
reflecting the state after the command. Faults (sim_backends/can_faults.py) can be changed
while it runs (:meth:`CanBusEmulator.set_faults`).
"""
from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import can
import numpy as np

from rigvid.drivers import can_mit, descriptions
from rigvid.drivers.can_bus import CAN_ERR_BUSERROR, CAN_ERR_BUSOFF, CAN_ERR_PROT
from rigvid.drivers.can_config import BusConfig, CanArmConfig, load_can_config
from rigvid.drivers.errors import ValidationError
from rigvid.sim_backends.can_actuator import EmulatedActuator, JointLink
from rigvid.sim_backends.can_faults import OVERTEMP_C, CanFaultSpec, parse_can_faults
from rigvid.sim_backends.dynamixel_bus import MotorPlant

#: The shipped config of the ViperX 300 built from CAN actuators (``sim-can-arm``).
VX300S_CAN_CONFIG = Path(descriptions.__file__).with_name("can_vx300s.yaml")
#: How long the thread waits for a frame before stepping the plant anyway (s).
IDLE_STEP_S = 0.002


@dataclass
class EmulatorStats:
    frames: int = 0
    commands: int = 0
    replies: int = 0
    dropped: int = 0
    error_frames: int = 0


class CanBusEmulator:
    """Actuators on one python-can bus; ``lock`` guards their state against the serving thread."""

    def __init__(self, bus: can.BusABC, actuators: Sequence[EmulatedActuator], plant: MotorPlant,
                 faults: CanFaultSpec = CanFaultSpec(), own_bus: bool = True):
        self.bus, self.plant = bus, plant
        self.actuators = tuple(actuators)
        self._by_id = {a.can_id: a for a in self.actuators}
        if len(self._by_id) != len(self.actuators):
            raise ValidationError("emulated actuators must have distinct CAN ids")
        self.stats = EmulatorStats()
        self.lock = threading.Lock()
        self._own_bus = own_bus
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._silent = False
        self.set_faults(faults)

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> "CanBusEmulator":
        self._thread = threading.Thread(target=self._serve, name="can-bus-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        if self._own_bus:
            self.bus.shutdown()

    def __enter__(self) -> "CanBusEmulator":
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.stop()

    @property
    def error(self) -> BaseException | None:
        """Why the serving thread stopped, if it failed."""
        return self._error

    def actuator(self, can_id: int) -> EmulatedActuator:
        try:
            return self._by_id[can_id]
        except KeyError:
            raise ValidationError(f"no emulated actuator with CAN id 0x{can_id:X}") from None

    def set_faults(self, faults: CanFaultSpec | str) -> None:
        """Replace the injected faults (a spec or its text); one-shot faults fire on the next step."""
        spec = parse_can_faults(faults) if isinstance(faults, str) else faults
        for can_id, _ in spec.temperatures + spec.overloads:
            self.actuator(can_id)
        for can_id in spec.overtemp:
            self.actuator(can_id)
        with self.lock:
            self.faults = spec
            self._rng = random.Random(spec.seed)
            self._pending_errors = spec.error_frames
            self._pending_busoff = spec.bus_off
            self._pending_overtemp = list(spec.overtemp)
            for can_id, celsius in spec.temperatures:
                self._by_id[can_id].t_rotor_c = celsius

    # -- serving ---------------------------------------------------------------------------------
    def _serve(self) -> None:
        last = time.monotonic()
        try:
            while not self._stop.is_set():
                batch = self._receive()
                with self.lock:
                    answer = [a for a in (self._handle(msg) for msg in batch) if a is not None]
                    now = time.monotonic()
                    self.plant.step(now - last)
                    self._advance_faults(now - last)
                    last = now
                    outgoing = self._fault_frames() + [self._reply_frame(a) for a in answer]
                for msg in outgoing:
                    if msg is not None:
                        self.bus.send(msg, timeout=0.01)
        except (can.CanError, OSError, RuntimeError, ValueError) as exc:
            if not self._stop.is_set():
                self._error = exc

    def _receive(self) -> list[can.Message]:
        first = self.bus.recv(IDLE_STEP_S)
        if first is None:
            return []
        batch = [first]
        while len(batch) < 64:  # take what is queued: one command to each actuator arrives together
            more = self.bus.recv(0.0)
            if more is None:
                break
            batch.append(more)
        return batch

    def _handle(self, msg: can.Message) -> EmulatedActuator | None:
        """Act on one frame; returns the actuator that owes a reply, if any."""
        self.stats.frames += 1
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or self._silent:
            return None
        data = bytes(msg.data)
        if msg.arbitration_id == can_mit.REFRESH_CAN_ID:
            asked = can_mit.parse_refresh(data)
            return self._by_id.get(asked) if asked is not None else None
        actuator = self._by_id.get(msg.arbitration_id)
        if actuator is None or len(data) != can_mit.FRAME_BYTES:
            return None
        actuator.handle(data, self.plant)
        self.stats.commands += 1
        return actuator

    def _reply_frame(self, actuator: EmulatedActuator) -> can.Message | None:
        if self._silent or self._rng.random() < self.faults.drop_fraction:
            self.stats.dropped += 1
            return None
        self.stats.replies += 1
        return can.Message(arbitration_id=actuator.config.master_id, data=actuator.reply(self.plant),
                           is_extended_id=False)

    # -- faults ----------------------------------------------------------------------------------
    def _advance_faults(self, dt_s: float) -> None:
        for can_id in self._pending_overtemp:
            a = self._by_id[can_id]
            a.t_rotor_c = OVERTEMP_C
            a.trip(can_mit.ErrorCode.ROTOR_OVER_TEMPERATURE, self.plant)
        self._pending_overtemp = []
        for can_id, after_s in self.faults.overloads:
            a = self._by_id[can_id]
            a.note_motion(dt_s, self.plant)
            if a.enabled and a.moving_s >= after_s:
                a.trip(can_mit.ErrorCode.OVERLOAD, self.plant)
                a.moving_s = 0.0

    def _fault_frames(self) -> list[can.Message]:
        frames = []
        while self._pending_errors > 0:
            self._pending_errors -= 1
            frames.append(_error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR))
        if self._pending_busoff:
            self._pending_busoff = False
            frames.append(_error_frame(CAN_ERR_BUSOFF))
            self._silent = True
        self.stats.error_frames += len(frames)
        return frames


def _error_frame(classes: int) -> can.Message:
    return can.Message(arbitration_id=classes, is_error_frame=True, is_extended_id=False, dlc=8, data=bytes(8))


# ------------------------------------------------------------------------------ building


def actuators_for(config: CanArmConfig, gripper_plant_map=None) -> list[EmulatedActuator]:
    """One emulated actuator per actuator of ``config``, linked to the plant joint of the same name.

    The gripper's plant joint (``gripper``) is an angle whose own width map is ``gripper_plant_map``
    (a :class:`~rigvid.drivers.aloha_calibration.GripperCalibration`, the plant's); the actuator's
    angle maps to a width through the config's map, then to the plant's angle.
    """
    out = [EmulatedActuator(a, JointLink(a.name)) for a in config.joints]
    if config.gripper is not None:
        mine, theirs = config.gripper_map, gripper_plant_map or config.gripper_map
        scale = mine.metres_per_rad / theirs.metres_per_rad
        link = JointLink("gripper", to_plant=lambda q: theirs.horn(mine.width(q)),
                         from_plant=lambda x: mine.horn(theirs.width(x)), scale=scale)
        out.append(EmulatedActuator(config.gripper, link))
    return out


@dataclass
class CanHil:
    """A hardware-in-the-loop rig: the world, the plant and the emulator on its bus."""

    world: object
    plant: MotorPlant
    emulator: CanBusEmulator


def sim_plant(config: CanArmConfig, scene=None):
    """A real-time SimWorld of ``config``'s description (the ViperX scene for the vx300s) and its plant."""
    from rigvid.sim_backends.dynamixel_plant import SimWorldPlant
    from rigvid.sim_backends.robots import aloha_scene
    from rigvid.sim_backends.scene import ArmPlacement, SceneSpec
    from rigvid.sim_backends.world import SimWorld

    description = config.description()
    if scene is None:
        scene = aloha_scene() if description.name == "aloha-vx300s" else SceneSpec(
            arms=[ArmPlacement("arm", description, np.eye(4))])
    world = SimWorld(scene, realtime=True)
    return world, SimWorldPlant(world, scene.arms[0].key)


def start_emulator(bus: can.BusABC | BusConfig | None = None, config: CanArmConfig | str | Path | None = None,
                   plant: MotorPlant | None = None, faults: CanFaultSpec | str = "", own_bus: bool = True) -> CanBusEmulator:
    """Start emulated actuators on ``bus`` (a python-can bus, or a BusConfig to open; default: the
    config's own bus), as ``config`` (a CAN arm config or its file; default the shipped ViperX
    one) describes them, moving ``plant`` (default: a real-time MuJoCo world of the config's
    description, reachable as ``emulator.world``). Stop it with :meth:`CanBusEmulator.stop`.
    """
    from rigvid.drivers.can_bus import open_bus

    if config is None or isinstance(config, (str, Path)):
        config = load_can_config(config or VX300S_CAN_CONFIG)
    if isinstance(bus, BusConfig) or bus is None:
        bus = open_bus(bus or config.bus)
    world = None
    try:
        if plant is None:
            world, plant = sim_plant(config)
        emulator = CanBusEmulator(bus, actuators_for(config, getattr(plant, "gripper", None)), plant, faults,
                                  own_bus=own_bus)
    except BaseException:
        if own_bus:
            bus.shutdown()
        raise
    emulator.world = world
    return emulator.start()
