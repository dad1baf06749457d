"""The options that choose a robot, shared by every command that moves an arm.

``--robot NAME`` picks a registered robot; hardware robots take their connection
(``--ip HOST [--port N]`` for an xArm controller, ``--port DEVICE`` for a Dynamixel
bus, ``--port-left/--port-right`` for a bimanual pair). The same command runs
against the simulator, an emulator or the real arm.
"""
from __future__ import annotations

from rigvid.drivers.errors import RigvidError

_CONNECTION = ("ip", "port", "port_left", "port_right", "calibration", "can_config", "can_channel")


def add_robot_arguments(parser, default: str = "sim-xarm7", arm: bool = True) -> None:
    parser.add_argument("--robot", default=default, help=f"robot (default: {default}); `rigvid robots` lists them")
    if arm:
        parser.add_argument("--arm", help="arm of a multi-arm robot (e.g. left, right)")
    parser.add_argument("--ip", help="hardware: the arm controller's address (xarm7)")
    parser.add_argument("--port", help="hardware: the controller's TCP port (xarm7) or the serial device (aloha)")
    parser.add_argument("--port-left", help="hardware: serial device of the left arm (aloha-bimanual)")
    parser.add_argument("--port-right", help="hardware: serial device of the right arm (aloha-bimanual)")
    parser.add_argument("--calibration", help="hardware: the arm's joint calibration file (aloha)")
    parser.add_argument("--can-config", help="hardware: the CAN arm's actuator config file (can-arm)")
    parser.add_argument("--can-channel", help="hardware: the CAN channel, overriding the config's, e.g. can1 (can-arm)")


def robot_options(args) -> dict:
    """Connection options the user gave, checked against the kind of robot."""
    from rigvid.drivers import registry

    given = {k: getattr(args, k) for k in _CONNECTION if getattr(args, k, None) is not None}
    if given and registry.entry(args.robot).kind == "sim":
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise RigvidError(f"{args.robot} is simulated and takes no connection options ({flags})")
    return given
