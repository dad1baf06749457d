"""``rigvid sim ...``: the MuJoCo stand-in (rendering now; emulators of real hardware later)."""
from __future__ import annotations

from pathlib import Path

from rigvid.drivers.errors import RigvidError


def register(sub) -> None:
    sim = sub.add_parser("sim", help="simulation tools", description="Tools for the MuJoCo stand-in.")
    ssub = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND", required=True)
    r = ssub.add_parser(
        "render",
        help="render a robot's default scene",
        description="Render the default scene of a simulated robot from its camera: RGB and a depth visualisation side by side.",
    )
    r.add_argument("--robot", default="sim-xarm7", help="simulated robot (default: sim-xarm7)")
    r.add_argument("--out", required=True, type=Path, help="output image (.png or .jpg)")
    r.add_argument("--camera", help="camera name (default: the scene's first camera)")
    r.add_argument("--full-resolution", action="store_true", help="render at the Femto Bolt's 1280x720 instead of 640x360")
    r.set_defaults(func=render)
    demo = ssub.add_parser(
        "demo-rollout",
        help="record a SIMULATED demonstration: a can carried along a pour-like path",
        description="Move a can kinematically along a pour-like path in the sim-xarm7 scene and record its pose in the side "
        "camera every frame (simulator ground truth), with the camera's calibration and a top-down grasp: rollout.json, "
        "calib.yaml and grasp.json, ready for `rigvid plan`.",
    )
    demo.add_argument("--out", type=Path, required=True, help="folder for the three files")
    demo.add_argument("--fps", type=float, default=30.0)
    demo.add_argument("--noise-mm", type=float, default=0.0, help="tracker-like noise per axis (mm)")
    demo.add_argument("--noise-deg", type=float, default=0.0, help="tracker-like rotation noise per axis (degrees)")
    demo.set_defaults(func=demo_rollout)
    d = ssub.add_parser(
        "dynamixel-bus",
        help="serve an emulated ALOHA Dynamixel bus on a pseudo-terminal",
        description="Serve Dynamixel Protocol 2.0 on a pseudo-terminal backed by emulated X-series motors; "
        "prints the device path as the first line of stdout, then serves until SIGINT/SIGTERM.",
    )
    from rigvid.sim_backends import dynamixel_bus, xarm_controller

    dynamixel_bus.add_arguments(d)
    d.set_defaults(func=dynamixel_bus.serve)
    c = ssub.add_parser(
        "can-bus",
        help="serve emulated MIT-mode CAN actuators (the MuJoCo arm) on a CAN interface, e.g. vcan0",
        description="Serve emulated MIT-mode CAN actuators moving the MuJoCo arm on a python-can interface (socketcan "
        "vcan0 by default); prints INTERFACE CHANNEL as the first line of stdout, then serves until SIGINT/SIGTERM.",
    )
    from rigvid.sim_backends import can_bus_cli

    can_bus_cli.add_arguments(c)
    c.set_defaults(func=can_bus_cli.serve)
    x = ssub.add_parser(
        "xarm-controller",
        help="serve an emulated xArm controller on TCP (the SDK's own ports by default)",
        description="Serve the part of the xArm controller protocol the SDK uses (command socket and report "
        "streams), backed by a simulated arm; prints HOST:PORT of the command port first, then serves until "
        "SIGINT/SIGTERM. An unmodified XArmAPI(HOST) connects to it.",
    )
    xarm_controller.add_arguments(x)
    x.set_defaults(func=xarm_controller.serve)


def render(args) -> int:
    import numpy as np

    from rigvid.drivers import registry
    from rigvid.sim_backends.render import depth_to_color, save_image

    entry = registry.entry(args.robot)
    if entry.kind != "sim":
        raise RigvidError(f"{args.robot} is not a simulated robot; `sim render` needs one of the sim-* robots")
    if args.out.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise RigvidError(f"--out {args.out}: use a .png or .jpg file name")
    robot = registry.create(args.robot, full_resolution=args.full_resolution)
    name = args.camera or next(iter(robot.cameras))
    if name not in robot.cameras:
        raise RigvidError(f"camera {name!r} not in {args.robot}; cameras: {', '.join(robot.cameras)}")
    frame = robot.cameras[name].read()
    image = np.concatenate([frame.rgb, depth_to_color(frame.depth)], axis=1)
    save_image(args.out, image)
    valid = frame.depth[frame.depth > 0]
    print(
        f"{args.out}: {args.robot} camera {name!r} {frame.rgb.shape[1]}x{frame.rgb.shape[0]}, "
        f"depth {valid.min():.3f}..{valid.max():.3f} m"
    )
    return 0


def demo_rollout(args) -> int:
    import numpy as np

    from rigvid.sim_backends.demo_rollout import record

    paths = record(args.out, fps=args.fps, noise_m=args.noise_mm / 1000.0, noise_rad=float(np.radians(args.noise_deg)))
    for kind, path in paths.items():
        print(f"{kind}: {path}")
    return 0
