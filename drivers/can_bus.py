"""A bus of MIT-mode actuators on python-can: send frames, collect replies, watch the bus's health.

:class:`MitBus` owns one ``can.BusABC`` (any python-can interface: socketcan, USB adapters,
``virtual`` in tests) and a ``can.Notifier`` whose thread hands every received frame to
:meth:`MitBus.on_message_received`. Replies are decoded (drivers/can_mit.py) into a table of
the latest reply per actuator with its arrival time (``time.monotonic()``); readers wait on a
condition for replies newer than their request.

Health: error frames are counted by class; one reporting bus-off (``CAN_ERR_BUSOFF``), or the
interface reporting ``can.BusState.ERROR``, or the Notifier's thread failing, makes the bus
*dead*: :meth:`MitBus.health` then returns the reason and the driver faults. Error-passive and
other error frames are tolerated (counted). Missing replies are the driver's concern
(drivers/can_arm.py decides when an actuator is lost).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Sequence

import can

from rigvid.drivers import can_mit
from rigvid.drivers.can_config import ActuatorConfig, BusConfig
from rigvid.drivers.errors import RigvidError

# Linux's error-frame classes (linux/can/error.h): bits of the error frame's arbitration id.
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
CAN_ERR_CRTL_RX_PASSIVE = 0x10  # data[1] of a CAN_ERR_CRTL frame
CAN_ERR_CRTL_TX_PASSIVE = 0x20
SEND_TIMEOUT_S = 0.01


class CanBusError(RigvidError):
    """The CAN bus could not be opened, or failed (bus-off, adapter gone)."""


@dataclass
class BusStats:
    frames_sent: int = 0
    replies: int = 0
    foreign_frames: int = 0
    error_frames: int = 0
    error_passive: int = 0
    send_failures: int = 0
    state_requests: int = 0
    retries: int = 0


@dataclass
class Latest:
    """The latest reply of one actuator (SI), when it arrived, and how many have arrived."""

    reply: can_mit.Reply | None = None
    t: float = -float("inf")
    count: int = 0


def open_bus(config: BusConfig) -> can.BusABC:
    """Open ``config``'s python-can bus; a failure becomes one plain-language error."""
    kwargs = {"interface": config.interface, "channel": config.channel}
    if config.interface != "virtual":
        kwargs["bitrate"] = config.bitrate
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        hint = ""
        if config.interface == "socketcan":
            hint = (f"; create it: ip link add dev {config.channel} type vcan && ip link set {config.channel} up"
                    if config.channel.startswith("vcan") else
                    f"; is the interface up? (ip link set {config.channel} up type can bitrate {config.bitrate})")
        raise CanBusError(f"cannot open CAN channel {config.channel!r} on interface {config.interface!r}: {exc}{hint}") from None


@dataclass
class _Slot:
    actuator: ActuatorConfig
    latest: Latest = field(default_factory=Latest)


class MitBus(can.Listener):
    """The actuators of one arm on one python-can bus. Thread-safe."""

    def __init__(self, bus: can.BusABC, actuators: Sequence[ActuatorConfig], label: str = "CAN bus"):
        self.bus, self.label = bus, label
        self.actuators = tuple(actuators)
        self.stats = BusStats()
        self._by_master = {a.master_id: _Slot(a) for a in self.actuators}
        self._by_name = {slot.actuator.name: slot for slot in self._by_master.values()}
        self._cond = threading.Condition()
        self._dead: str | None = None
        self._notifier = can.Notifier(bus, [self], timeout=0.05)

    # -- receiving (the Notifier's thread) -----------------------------------------------------
    def on_message_received(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._on_error_frame(msg)
            return
        slot = self._by_master.get(msg.arbitration_id)
        if slot is None or msg.dlc != can_mit.FRAME_BYTES:
            with self._cond:
                self.stats.foreign_frames += 1
            return
        reply = can_mit.unpack_reply(msg.data, slot.actuator.model)
        if reply.can_id_nibble != slot.actuator.can_id & 0xF:
            with self._cond:
                self.stats.foreign_frames += 1  # another device on this master id
            return
        with self._cond:
            latest = slot.latest
            latest.reply, latest.t = reply, time.monotonic()
            latest.count += 1
            self.stats.replies += 1
            self._cond.notify_all()

    def on_error(self, exc: Exception) -> None:
        with self._cond:
            self._dead = self._dead or f"{self.label}: the receive thread failed: {exc}"
            self._cond.notify_all()

    def _on_error_frame(self, msg: can.Message) -> None:
        with self._cond:
            self.stats.error_frames += 1
            data = bytes(msg.data)
            if msg.arbitration_id & CAN_ERR_CRTL and len(data) > 1 and data[1] & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
                self.stats.error_passive += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self._dead = self._dead or (f"{self.label}: bus-off (the adapter stopped after too many errors): check "
                                            "the wiring, the 120 ohm terminations and that every node runs at the same bit rate")
            self._cond.notify_all()

    # -- sending ---------------------------------------------------------------------------------
    def send(self, can_id: int, data: bytes) -> None:
        """Send one standard frame; a failure raises :class:`CanBusError`."""
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False)
        try:
            self.bus.send(msg, timeout=SEND_TIMEOUT_S)
        except (can.CanError, OSError) as exc:
            self.stats.send_failures += 1
            raise CanBusError(f"{self.label}: sending to 0x{can_id:03X} failed: {exc}") from None
        self.stats.frames_sent += 1

    def command(self, actuator: ActuatorConfig, cmd: can_mit.Command) -> None:
        self.send(actuator.can_id, can_mit.pack_command(cmd, actuator.model))

    def special(self, actuator: ActuatorConfig, kind: can_mit.Special) -> None:
        self.send(actuator.can_id, can_mit.special_frame(kind))

    def request_state(self, actuator: ActuatorConfig) -> None:
        """Ask for a reply without commanding anything (the refresh request)."""
        self.stats.state_requests += 1
        self.send(can_mit.REFRESH_CAN_ID, can_mit.refresh_frame(actuator.can_id))

    # -- replies and health --------------------------------------------------------------------
    def latest(self, name: str) -> Latest:
        with self._cond:
            slot = self._by_name[name].latest
            return Latest(slot.reply, slot.t, slot.count)

    def wait_replies(self, names: Sequence[str], since: float, timeout_s: float) -> list[str]:
        """Wait until each of ``names`` has replied after ``since`` (monotonic s); returns those that did not."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                missing = [n for n in names if self._by_name[n].latest.t <= since]
                remaining = deadline - time.monotonic()
                if not missing or remaining <= 0.0 or self._dead:
                    return missing
                self._cond.wait(remaining)

    def health(self) -> str | None:
        """Why the bus is unusable (bus-off, receive thread failed, interface in error state), or None."""
        with self._cond:
            if self._dead:
                return self._dead
        try:
            state = self.bus.state
        except (can.CanError, OSError, NotImplementedError):
            return None
        if state is can.BusState.ERROR:
            return f"{self.label}: the interface reports bus-off (BusState.ERROR)"
        return None

    def close(self) -> None:
        self._notifier.stop(timeout=0.5)
        self.bus.shutdown()
