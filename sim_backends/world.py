"""The simulated world: one MuJoCo model and data, stepped in lockstep or in real time.

Servo drives. A servo-mode arm executes the latest joint-position command with an
internal stiff PD loop that compensates gravity and friction. Each joint here is
a MuJoCo position actuator (force = kp (ctrl - q) - kv dq, clipped to the joint's
effort), with gravity compensation on every link. The velocity implied by
successive commands, dq_ref, is fed forward by commanding ctrl = q_ref + (kv/kp)
dq_ref, which turns the actuator into kp (q_ref - q) + kv (dq_ref - dq) without
giving up MuJoCo's implicit damping.

Time. ``time`` is simulation time (s). In lockstep mode physics advances only
when asked (:meth:`step_to`, used by :class:`LockstepClock`), deterministic and
as fast as the CPU allows. In real-time mode :meth:`sync` advances physics to the
monotonic clock, and the devices call it whenever they are read or written.
"""
from __future__ import annotations

import threading
import time

import mujoco
import numpy as np

from rigvid.drivers.frames import make_T
from rigvid.sim_backends.rendering import KinematicState
from rigvid.sim_backends.scene import SceneSpec, build_model

#: In real-time mode, never integrate more than this much lag at once (s); beyond it, time jumps.
MAX_CATCH_UP_S = 0.05


class SimWorld:
    def __init__(self, scene: SceneSpec, realtime: bool = False):
        self.scene = scene
        self.model, self.index = build_model(scene)
        self.data = mujoco.MjData(self.model)
        self.realtime = realtime
        #: Guards ``data``: physics steps, commands and snapshots for rendering take it.
        self.lock = threading.RLock()
        self._last_cmd: dict[str, tuple[float, np.ndarray]] = {}
        self._rt_origin = time.monotonic()
        for key, arm in self.index.arms.items():
            placement = next(p for p in scene.arms if p.key == key)
            q0 = arm.description.home_q if placement.q_init is None else np.asarray(placement.q_init, float)
            self.data.qpos[arm.qpos_adr] = q0
            self.data.ctrl[arm.actuators] = q0
            if arm.description.gripper:
                g = arm.description.gripper
                self.data.qpos[arm.finger_qpos_adr] = g.finger_q(g.width_max)
                self.data.ctrl[arm.finger_actuators] = g.finger_q(g.width_max)
        mujoco.mj_forward(self.model, self.data)

    # -- time -------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        return float(self.model.opt.timestep)

    def step_to(self, t: float) -> None:
        """Advance physics until simulation time reaches ``t`` (whole timesteps)."""
        with self.lock:
            n = int(np.floor((t - self.data.time) / self.model.opt.timestep + 1e-6))
            if n > 0:
                mujoco.mj_step(self.model, self.data, nstep=n)

    def sync(self, max_lag_s: float = 0.0) -> None:
        """Real-time mode: catch physics up with the monotonic clock (no-op in lockstep), if it lags by more than max_lag_s."""
        if not self.realtime:
            return
        target = time.monotonic() - self._rt_origin
        if target - self.data.time <= max_lag_s:
            return
        with self.lock:
            if target - self.data.time > MAX_CATCH_UP_S:
                self.data.time = target - MAX_CATCH_UP_S
            self.step_to(target)

    # -- arms -------------------------------------------------------------------------------
    def command_arm(self, key: str, q: np.ndarray) -> None:
        """Set the drive reference of arm ``key`` to ``q`` (rad) with velocity feed-forward."""
        arm = self.index.arms[key]
        with self.lock:
            now = self.time
            last = self._last_cmd.get(key)
            dq_ref = np.zeros_like(q)
            if last is not None:
                dt = now - last[0]
                period = 1.0 / arm.description.control_rate_hz
                if 0.25 * period < dt < 2.5 * period:  # a live stream, not a restart
                    dq_ref = (q - last[1]) / dt
            self._last_cmd[key] = (now, q.copy())
            self.data.ctrl[arm.actuators] = q + arm.ff_gain * dq_ref

    def hold_arm(self, key: str) -> None:
        """Hold the arm where it is now (the drive's own stop)."""
        arm = self.index.arms[key]
        with self.lock:
            q = self.data.qpos[arm.qpos_adr].copy()
            self._last_cmd.pop(key, None)
            self.data.ctrl[arm.actuators] = q

    def arm_state(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        arm = self.index.arms[key]
        with self.lock:
            return self.data.qpos[arm.qpos_adr].copy(), self.data.qvel[arm.dof_adr].copy()

    def set_arm_q(self, key: str, q: np.ndarray) -> None:
        """Teleport an arm (tests, scene setup); drives then hold the new configuration."""
        arm = self.index.arms[key]
        with self.lock:
            self.data.qpos[arm.qpos_adr] = q
            self.data.qvel[arm.dof_adr] = 0.0
            self.data.ctrl[arm.actuators] = q
            self._last_cmd.pop(key, None)
            mujoco.mj_forward(self.model, self.data)

    def tcp_pose(self, key: str) -> np.ndarray:
        """T_world_tcp of arm ``key`` as simulated."""
        return self.body_pose_by_id(self.index.arms[key].tcp_body)

    # -- grippers ---------------------------------------------------------------------------
    def command_gripper(self, key: str, width: float, force: float | None = None) -> None:
        arm = self.index.arms[key]
        g = arm.description.gripper
        with self.lock:
            self.data.ctrl[arm.finger_actuators] = g.finger_q(width)
            f = g.max_force if force is None else float(np.clip(force, 0.0, g.max_force))
            self.model.actuator_forcerange[arm.finger_actuators] = [-f, f]

    def gripper_width(self, key: str) -> float:
        arm = self.index.arms[key]
        g = arm.description.gripper
        with self.lock:
            q = self.data.qpos[arm.finger_qpos_adr]
            return float(np.mean([g.width(v) for v in q]) * 1.0)

    def gripper_contacts(self, key: str) -> tuple[set[int], set[int]]:
        """Bodies (not of this arm) touched by the left and by the right pad."""
        arm = self.index.arms[key]
        left, right = set(arm.pad_geoms[0].tolist()), set(arm.pad_geoms[1].tolist())
        own = set(arm.body_ids.tolist())
        touched: tuple[set[int], set[int]] = (set(), set())
        with self.lock:
            for c in self.data.contact[: self.data.ncon]:
                for pad_side, pads in enumerate((left, right)):
                    for mine, other in ((c.geom1, c.geom2), (c.geom2, c.geom1)):
                        body = int(self.model.geom_bodyid[other])
                        if mine in pads and body not in own:
                            touched[pad_side].add(body)
        return touched

    def contacts_between(self, a: str, b: str) -> list[tuple[int, int]]:
        """(geom of object a, geom of object b) of every active contact between the two objects."""
        body_a, body_b = self.index.objects[a], self.index.objects[b]
        pairs = []
        with self.lock:
            for c in self.data.contact[: self.data.ncon]:
                g1, g2 = int(c.geom1), int(c.geom2)
                bodies = (int(self.model.geom_bodyid[g1]), int(self.model.geom_bodyid[g2]))
                if bodies == (body_a, body_b):
                    pairs.append((g1, g2))
                elif bodies == (body_b, body_a):
                    pairs.append((g2, g1))
        return pairs

    def gripper_force(self, key: str) -> float:
        arm = self.index.arms[key]
        with self.lock:
            return float(np.mean(np.abs(self.data.actuator_force[arm.finger_actuators])))

    # -- objects ----------------------------------------------------------------------------
    def body_pose_by_id(self, body: int) -> np.ndarray:
        with self.lock:
            return make_T(self.data.xmat[body].reshape(3, 3).copy(), self.data.xpos[body].copy())

    def object_pose(self, name: str) -> np.ndarray:
        """T_world_obj."""
        return self.body_pose_by_id(self.index.objects[name])

    def set_object_pose(self, name: str, T_world_obj: np.ndarray) -> None:
        """Place a free object kinematically (zero velocity), e.g. for a scripted demonstration."""
        from scipy.spatial.transform import Rotation

        adr = self.index.object_qpos_adr[name]
        x, y, z, w = Rotation.from_matrix(T_world_obj[:3, :3]).as_quat()
        with self.lock:
            self.data.qpos[adr : adr + 3] = T_world_obj[:3, 3]
            self.data.qpos[adr + 3 : adr + 7] = [w, x, y, z]
            dof = self.model.jnt_dofadr[self.model.body_jntadr[self.index.objects[name]]]
            self.data.qvel[dof : dof + 6] = 0.0
            mujoco.mj_forward(self.model, self.data)

    def kinematic_state(self) -> KinematicState:
        """A copy of what rendering needs (joint positions, mocap bodies), for rendering off the control thread."""
        with self.lock:
            return KinematicState(self.data.qpos.copy(), self.data.mocap_pos.copy(), self.data.mocap_quat.copy())

    def snapshot(self, data: mujoco.MjData) -> None:
        """Copy the kinematic state into another MjData and compute its poses."""
        self.kinematic_state().apply(self.model, data)


class LockstepClock:
    """Simulation time as the control clock: sleeping advances physics, so tests are deterministic."""

    def __init__(self, world: SimWorld):
        self.world = world

    def now(self) -> float:
        return self.world.time

    def sleep_until(self, t: float) -> None:
        self.world.step_to(t)
