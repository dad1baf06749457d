"""``rigvid sim can-bus``: serve emulated MIT-mode CAN actuators (moving the MuJoCo arm) on a CAN interface.

``rigvid sim can-bus --robot sim-can-arm --interface socketcan --channel vcan0`` serves the
ViperX 300 of drivers/descriptions/can_vx300s.yaml on the kernel's vcan0, where any python-can
client (or ``rigvid run PLAN --robot can-arm --can-config ... --can-channel vcan0``) can talk to
it; ``--config FILE`` serves the actuators of another CAN arm config instead. Prints
``INTERFACE CHANNEL`` as the first line of stdout, then serves until SIGINT/SIGTERM.
(python-can's ``virtual`` interface stays inside one process: use it from Python,
:func:`rigvid.sim_backends.can_emulator.start_emulator`.)
"""
from __future__ import annotations

import argparse
import signal
import sys
import threading
from dataclasses import replace

from rigvid.drivers.can_config import load_can_config
from rigvid.drivers.errors import RigvidError
from rigvid.sim_backends.can_emulator import VX300S_CAN_CONFIG, start_emulator
from rigvid.sim_backends.can_faults import FAULT_SPEC_HELP, parse_can_faults

ROBOTS = {"sim-can-arm": VX300S_CAN_CONFIG}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="sim-can-arm", choices=sorted(ROBOTS), help="the arm to emulate")
    parser.add_argument("--config", metavar="FILE", help="a CAN arm config to emulate instead of --robot's")
    parser.add_argument("--interface", default="socketcan", help="python-can interface (default socketcan)")
    parser.add_argument("--channel", default="vcan0", help="CAN channel (default vcan0)")
    parser.add_argument("--bitrate", type=int, default=1_000_000, help="bit rate of real adapters (default 1000000)")
    parser.add_argument("--faults", default="", metavar="SPEC", help=FAULT_SPEC_HELP)


def serve(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Serve until SIGINT/SIGTERM (or until ``stop`` is set, for callers off the main thread)."""
    try:
        config = load_can_config(args.config or ROBOTS[args.robot])
        config = replace(config, bus=replace(config.bus, interface=args.interface, channel=args.channel,
                                             bitrate=args.bitrate))
        faults = parse_can_faults(args.faults)
        emulator = start_emulator(config.bus, config, faults=faults)
    except RigvidError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    own_signals = stop is None
    stop = stop or threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)} if own_signals else {}
    try:
        print(f"{args.interface} {args.channel}", flush=True)
        while not stop.wait(0.2) and emulator.error is None:
            pass
    finally:
        emulator.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if emulator.error is not None:
        print(f"error: the emulator stopped: {emulator.error}", file=sys.stderr)
        return 1
    return 0
