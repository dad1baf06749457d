"""One emulated MIT-mode CAN actuator: its state machine and its link to a plant joint.

The actuator answers frames as the firmware does (drivers/can_mit.py): the special frames
(enable, disable, set zero, clear error), MIT commands and state requests each get a reply
with the present position, velocity, torque, temperatures and the state/error field.

Mounting. The actuator is mounted as its config says, so that as commissioned the joint angle
is ``q = direction * (theta - zero_offset_rad)``; set-zero later shifts the reported shaft angle
(``theta = theta_mechanical - zero_shift``), as on the real encoder.

What is emulated of MIT mode. The plant behind (the MuJoCo stand-in through
:class:`~rigvid.sim_backends.dynamixel_plant.SimWorldPlant`, or any
:class:`~rigvid.sim_backends.dynamixel_bus.MotorPlant`) is position-driven by its own servo
model, so a command with ``kp > 0`` becomes a position goal ``p_des`` (with ``v_des`` as
velocity feed-forward); the command's kp, kd and feed-forward torque shape nothing further.
A command with ``kp == 0`` (damping or torque mode) and a disabled actuator hold the joint where
it is: the stand-in compensates gravity, so holding is the honest equivalent of a limp joint.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from rigvid.drivers import can_mit
from rigvid.drivers.can_config import ActuatorConfig
from rigvid.sim_backends.dynamixel_bus import ControlMode, JointGoal, MotorPlant

AMBIENT_MOS_C, AMBIENT_ROTOR_C = 32, 35


@dataclass(frozen=True)
class JointLink:
    """How an actuator's joint-side angle (rad) maps onto its plant joint's value, both ways."""

    joint: str
    to_plant: Callable[[float], float] = lambda q: q
    from_plant: Callable[[float], float] = lambda x: x
    #: d(plant value)/d(joint-side angle), for velocities.
    scale: float = 1.0


class EmulatedActuator:
    """One actuator on the emulated bus; the emulator's thread makes every call."""

    def __init__(self, config: ActuatorConfig, link: JointLink):
        self.config, self.link = config, link
        self.model = config.model
        self.enabled = False
        self.error = can_mit.ErrorCode.DISABLED.value  # a fault code latches until cleared
        self.t_mos_c, self.t_rotor_c = AMBIENT_MOS_C, AMBIENT_ROTOR_C
        self.zero_shift = 0.0
        self.commands = 0
        self.moving_s = 0.0  # time spent moving while enabled (for the overload fault)

    @property
    def can_id(self) -> int:
        return self.config.can_id

    @property
    def latched(self) -> bool:
        return can_mit.is_fault(self.error)

    # -- frames ----------------------------------------------------------------------------------
    def handle(self, data: bytes, plant: MotorPlant) -> None:
        """Act on one frame addressed to this actuator (its reply is built by :meth:`reply`)."""
        special = can_mit.parse_special(data)
        if special is can_mit.Special.ENABLE:
            if not self.latched:
                self._hold(plant)
                self.enabled = True
                self.error = can_mit.ErrorCode.ENABLED.value
        elif special is can_mit.Special.DISABLE:
            self.switch_off(plant)
        elif special is can_mit.Special.CLEAR_ERROR:
            if self.latched:
                self.error = can_mit.ErrorCode.DISABLED.value
        elif special is can_mit.Special.SET_ZERO:
            if not self.enabled:
                self.zero_shift = self._mechanical(plant.read(self.link.joint).position_rad)
        else:
            self._command(can_mit.unpack_command(data, self.model), plant)

    def reply(self, plant: MotorPlant) -> bytes:
        state = plant.read(self.link.joint)
        c = self.config
        r = can_mit.Reply(
            can_id_nibble=c.can_id & 0xF,
            error=self.error,
            position=self._mechanical(state.position_rad) - self.zero_shift,
            velocity=c.direction * state.velocity_rad_s / self.link.scale,
            torque=c.direction * state.effort_nm * self.link.scale,
            t_mos_c=self.t_mos_c,
            t_rotor_c=self.t_rotor_c,
        )
        return can_mit.pack_reply(r, self.model)

    # -- faults ----------------------------------------------------------------------------------
    def trip(self, code: can_mit.ErrorCode, plant: MotorPlant) -> None:
        """The firmware's protection: latch ``code`` and switch off."""
        self.switch_off(plant)
        self.error = code.value

    def switch_off(self, plant: MotorPlant) -> None:
        self.enabled = False
        if not self.latched:
            self.error = can_mit.ErrorCode.DISABLED.value
        plant.set_torque(self.link.joint, False)

    # -- internals -------------------------------------------------------------------------------
    def _mechanical(self, plant_value: float) -> float:
        """Mechanical shaft angle of a plant joint value (the mounting of the config)."""
        return self.config.shaft(self.link.from_plant(plant_value))

    def _plant_value(self, theta: float) -> float:
        return self.link.to_plant(self.config.joint(theta + self.zero_shift))

    def _hold(self, plant: MotorPlant) -> None:
        present = plant.read(self.link.joint).position_rad
        plant.set_goal(self.link.joint, JointGoal(ControlMode.POSITION, position_rad=present))
        plant.set_torque(self.link.joint, True)

    def _command(self, cmd: can_mit.Command, plant: MotorPlant) -> None:
        self.commands += 1
        if not self.enabled:
            return  # a disabled actuator only answers
        if cmd.kp <= 0.0:
            self._hold(plant)
            return
        target = self._plant_value(cmd.position)
        velocity = self.config.direction * cmd.velocity * self.link.scale
        plant.set_goal(self.link.joint, JointGoal(ControlMode.POSITION, position_rad=target, velocity_rad_s=velocity))
        plant.set_torque(self.link.joint, True)

    def note_motion(self, dt_s: float, plant: MotorPlant) -> None:
        """Accumulate time spent moving while enabled (the emulator calls this every step)."""
        if self.enabled and abs(plant.read(self.link.joint).velocity_rad_s) > 0.05:
            self.moving_s += dt_s
