"""The simulated robots of the registry and their default scenes."""
from __future__ import annotations

import numpy as np

from rigvid.drivers.descriptions.aloha import bimanual_base_poses, vx300s
from rigvid.drivers.descriptions.xarm7 import xarm7
from rigvid.drivers.frames import look_at
from rigvid.drivers.hal import Arm, MonotonicClock, Robot, RobotWithClosers
from rigvid.sim_backends.devices import SimArm, SimCamera, SimGripper
from rigvid.sim_backends.scene import ArmPlacement, CameraSpec, ObjectSpec, SceneSpec, TableSpec
from rigvid.sim_backends.world import LockstepClock, SimWorld

#: The paper's Orbbec Femto Bolt (1280x720, fy 747.96) at half resolution: the same field of view.
FEMTO_BOLT_HALF = dict(width=640, height=360, fy=747.96 / 2)


def femto_bolt(name: str, T_world_cam: np.ndarray, full_resolution: bool = False) -> CameraSpec:
    if full_resolution:
        return CameraSpec(name, T_world_cam, width=1280, height=720, fy=747.96)
    return CameraSpec(name, T_world_cam, **FEMTO_BOLT_HALF)


def xarm7_descriptions() -> dict:
    return {"arm": xarm7()}


def aloha_descriptions() -> dict:
    return {"arm": vx300s()}


def aloha_bimanual_descriptions() -> dict:
    return {"left": vx300s(), "right": vx300s()}


#: The xArm7 turned away (joint 1 at pi): out of a camera's view while a task's demonstration is filmed.
XARM7_PARKED_Q = np.array([np.pi, -0.3, 0.0, 0.8, 0.0, 1.1, 0.0])


def xarm7_scene(objects=(), full_resolution: bool = False) -> SceneSpec:
    """The xArm7 on a table with a stationary side camera, as in the paper's setup."""
    cam = femto_bolt("side", look_at(eye=(0.55, -1.15, 0.6), target=(0.4, 0.0, 0.2)), full_resolution)
    return SceneSpec(
        arms=[ArmPlacement("arm", xarm7(), np.eye(4))],
        objects=list(objects),
        cameras=[cam],
        table=TableSpec(half_extents=(0.6, 0.8, 0.02), center_xy=(0.35, 0.0)),
    )


def aloha_scene(objects=(), full_resolution: bool = False) -> SceneSpec:
    cam = femto_bolt("front", look_at(eye=(0.9, -0.5, 0.6), target=(0.3, 0.0, 0.05)), full_resolution)
    return SceneSpec(
        arms=[ArmPlacement("arm", vx300s(), np.eye(4))],
        objects=list(objects),
        cameras=[cam],
        table=TableSpec(half_extents=(0.5, 0.6, 0.02), center_xy=(0.3, 0.0)),
    )


def aloha_bimanual_scene(objects=(), full_resolution: bool = False) -> SceneSpec:
    bases = bimanual_base_poses()
    cam = femto_bolt("top", look_at(eye=(0.0, -0.9, 0.8), target=(0.0, 0.0, 0.05)), full_resolution)
    return SceneSpec(
        arms=[ArmPlacement(key, vx300s(), T) for key, T in bases.items()],
        objects=list(objects),
        cameras=[cam],
        table=TableSpec(half_extents=(0.65, 0.45, 0.02), center_xy=(0.0, 0.0)),
    )


def robot_from_scene(name: str, scene: SceneSpec, realtime: bool = False) -> Robot:
    """Wrap a world built from ``scene`` in the HAL: one SimArm/SimGripper per arm, one SimCamera per camera."""
    world = SimWorld(scene, realtime=realtime)
    clock = MonotonicClock() if realtime else LockstepClock(world)
    keys = [p.key for p in scene.arms]
    return Robot(
        name=name,
        arms={k: SimArm(world, k, clock) for k in keys},
        grippers={k: SimGripper(world, k, clock) for k in keys if world.index.arms[k].description.gripper},
        cameras={c.name: SimCamera(world, c.name, clock, own_process=realtime) for c in scene.cameras},
        clock=clock,
        descriptions={k: world.index.arms[k].description for k in keys},
        T_world_base={p.key: np.asarray(p.T_world_base, float) for p in scene.arms},
        backend=world,
    )


def sim_xarm7(realtime: bool = False, scene: SceneSpec | None = None, full_resolution: bool = False,
              calibration_board: str | None = None) -> Robot:
    """The simulated xArm7; ``calibration_board`` = "eye-to-hand" or "eye-in-hand" adds a ChArUco board.

    eye-to-hand: a board on the gripper, seen by the side camera (then at the full 1280x720,
    which the board needs to be detected at ~1 m); eye-in-hand: a board on the table and a
    ``wrist`` camera on the TCP. See sim_backends/board_mount.py (ground truth there too).
    """
    if calibration_board is None:
        return robot_from_scene("sim-xarm7", scene or xarm7_scene(full_resolution=full_resolution), realtime)
    from rigvid.calibration.calib_file import EYE_TO_HAND
    from rigvid.sim_backends.board_mount import calibration_scene

    base = scene or xarm7_scene(full_resolution=full_resolution or calibration_board == EYE_TO_HAND)
    return robot_from_scene("sim-xarm7", calibration_scene(base, calibration_board), realtime)


def sim_aloha(realtime: bool = False, scene: SceneSpec | None = None, full_resolution: bool = False) -> Robot:
    return robot_from_scene("sim-aloha", scene or aloha_scene(full_resolution=full_resolution), realtime)


def sim_aloha_bimanual(realtime: bool = False, scene: SceneSpec | None = None, full_resolution: bool = False) -> Robot:
    return robot_from_scene("sim-aloha-bimanual", scene or aloha_bimanual_scene(full_resolution=full_resolution), realtime)


def demo_box(name: str = "box", pos=(0.45, 0.0, 0.03), half=(0.025, 0.025, 0.03)) -> ObjectSpec:
    """A small box on the table, for grasp tests and the default render."""
    return ObjectSpec.box(name, half, pos=(pos[0], pos[1], half[2]), rgba=(0.85, 0.35, 0.15, 1.0), mass=0.15)


# -- hardware in the loop: the real ALOHA driver on an emulated Dynamixel bus ------------------

#: Driver defaults for the emulated bus. The pty has no USB latency, but the emulator's thread
#: shares the CPU (and the GIL) with the control loop, on CI machines that are often loaded
#: beyond their cores: the driver waits longer for a status packet (ms of "latency timer") and
#: tolerates a longer stall before its staleness fault (s) than on hardware.
HIL_DRIVER_DEFAULTS = {"latency_timer_ms": 8.0, "stale_after_s": 0.25}


def hil_robot(name: str, spec: SceneSpec, world: SimWorld, arm: Arm, backend: object, stop) -> RobotWithClosers:
    """The robot of one real driver ``arm`` on emulated hardware that moves the scene's first arm in
    ``world``: the scene's cameras, the monotonic clock; ``close`` disconnects the arm, then runs
    ``stop`` (the emulator's)."""
    clock = MonotonicClock()
    key = spec.arms[0].key
    return RobotWithClosers(
        name=name,
        arms={key: arm},
        grippers={key: arm.gripper},
        cameras={c.name: SimCamera(world, c.name, clock, own_process=True) for c in spec.cameras},
        clock=clock,
        descriptions={key: arm.description},
        T_world_base={p.key: np.asarray(p.T_world_base, float) for p in spec.arms},
        backend=backend,
        closers=(stop,),
    )


def sim_aloha_hil(realtime: bool = True, scene: SceneSpec | None = None, faults: str = "",
                  full_resolution: bool = False, calibration=None, **driver_options) -> Robot:
    """The real ALOHA driver (drivers/aloha.py) on an in-process Dynamixel bus emulator backed by
    the MuJoCo arm: the CI path for the driver.

    The world, the bus and the driver always run in real time (the robot's clock is the monotonic
    clock; with ``realtime=False`` an executive simply runs on the caller's thread). ``faults`` is
    an emulator fault spec (``rigvid sim dynamixel-bus --help``); ``robot.backend`` is a
    :class:`~rigvid.sim_backends.dynamixel_plant.AlohaHil` (world, bus, plant); closing the robot
    disconnects the driver and stops the emulator. ``calibration`` (a file or an ArmCalibration)
    and ``driver_options`` (:class:`~rigvid.drivers.aloha.AlohaConfig` fields) go to the driver.
    """
    from rigvid.drivers.aloha import AlohaArm, aloha_config, arm_calibration
    from rigvid.sim_backends.dynamixel_bus import DynamixelBusEmulator, parse_fault_spec
    from rigvid.sim_backends.dynamixel_plant import AlohaHil, SimWorldPlant

    spec = scene or aloha_scene(full_resolution=full_resolution)
    fault_spec = parse_fault_spec(faults)
    world = SimWorld(spec, realtime=True)
    plant = SimWorldPlant(world, spec.arms[0].key)
    bus = DynamixelBusEmulator.from_preset("aloha-vx300s", plant=plant, faults=fault_spec).start()
    driver_options = {**HIL_DRIVER_DEFAULTS, **driver_options}
    try:
        config = aloha_config(bus.device_path, 1_000_000, arm_calibration(calibration, None, "sim-aloha-hil"),
                              driver_options)
        arm = AlohaArm(config, name="sim-aloha-hil:arm")
        return hil_robot("sim-aloha-hil", spec, world, arm, AlohaHil(world, bus, plant), bus.stop)
    except BaseException:
        bus.stop()
        raise
