"""Jogging at teach speed with a dead-man lease, on top of the executive's streamed targets.

A jog is a *lease*: it moves one axis (a joint, or a Cartesian axis of the base or tool frame)
until the lease expires unless the client renews it. Terminals report key presses and their
auto-repeat but never releases, so a held key renews the lease and a released key lets it lapse
within ``lease_s``. An incremental jog (a step) moves a fixed distance and ends by itself.

A thread in the server advances a joint target at the jog velocity every ``period_s`` and streams
it (``Executive.stream``). Velocities are capped here, in the server: the tool centre point's
linear speed never exceeds the teach speed (ISO 10218-1 reduced speed, <= 0.25 m/s), scaled by
the operator's override. A Cartesian jog moves the target pose along the axis and follows it
with one step of an IK servo (its own, at the jog period) within the joint limits. When the lease
lapses (or :meth:`Jogger.stop` is called: focus lost, client gone) the executive stops the arm
in a controlled way at its full limits and returns to idle.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rigvid.drivers.errors import RigvidError
from rigvid.runtime.ik import IKServo

CARTESIAN_AXES = ("x", "y", "z", "rx", "ry", "rz")
FRAMES = ("base", "tool")
#: Joint jog speed at 100 % override (rad/s), before the teach-speed cap.
JOINT_JOG_SPEED = 0.5
#: Rotational jog speed of the tool at 100 % override (rad/s).
ANGULAR_JOG_SPEED = 0.5
#: Longest lease a client may ask for (s): past it a lost client cannot keep the arm moving.
MAX_LEASE_S = 0.6
#: Largest incremental step (m or rad).
MAX_STEP = (0.05, np.radians(10.0))


@dataclass(frozen=True)
class JogRequest:
    """One axis: ``j1``..``jN`` (joint), or x y z rx ry rz in ``frame`` (base or tool)."""

    axis: str
    direction: float  # +1 or -1
    frame: str = "base"


@dataclass
class _Lease:
    request: JogRequest
    owner: object
    expires: float  # time.monotonic() s; inf for a step
    remaining: float = np.inf  # distance left for a step (m or rad)


class Jogger:
    def __init__(self, ex, teach_speed: float, period_s: float = 0.02):
        self.ex, self.period = ex, period_s
        self.teach_speed = teach_speed
        self.override = 1.0
        desc = ex.description
        self.model = desc.pinocchio_model
        self.data = self.model.createData()
        self.tcp_id = self.model.getFrameId(desc.tcp_frame)
        self.limits = ex.limits
        self.joint_axes = tuple(f"j{i + 1}" for i in range(self.limits.dof))
        self.ik = IKServo(self.model, desc.tcp_frame, self.limits, period_s, ex.config.ik)
        self._lock = threading.Lock()
        self._lease: _Lease | None = None
        self._q_target: np.ndarray | None = None
        self._stopping = False
        self._running = False
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ client side (server threads)
    def parse(self, axis: str, direction: float = 1.0, frame: str = "base") -> JogRequest:
        axis = str(axis).lower()
        if axis not in self.joint_axes and axis not in CARTESIAN_AXES:
            raise RigvidError(f"jog axis {axis!r}: use {self.joint_axes[0]}..{self.joint_axes[-1]} or {', '.join(CARTESIAN_AXES)}")
        if frame not in FRAMES:
            raise RigvidError(f"jog frame {frame!r}: use base or tool")
        if direction not in (1, -1, 1.0, -1.0):
            raise RigvidError(f"jog direction {direction!r}: use +1 or -1")
        return JogRequest(axis, float(direction), frame)

    def hold_to_run(self, request: JogRequest, owner, lease_s: float) -> None:
        """Start or renew a continuous jog for ``lease_s`` seconds."""
        if not 0.0 < lease_s <= MAX_LEASE_S:
            raise RigvidError(f"jog lease {lease_s} s outside (0, {MAX_LEASE_S}] s")
        self._begin(_Lease(request, owner, time.monotonic() + lease_s))

    def step(self, request: JogRequest, distance: float) -> None:
        """Move ``distance`` (m or rad, > 0) along the axis in the request's direction."""
        limit = MAX_STEP[1] if request.axis in self.joint_axes or request.axis.startswith("r") else MAX_STEP[0]
        if not 0.0 < distance <= limit:
            raise RigvidError(f"jog step {distance} outside (0, {limit:.4f}] {'rad' if limit == MAX_STEP[1] else 'm'}")
        self._begin(_Lease(request, None, np.inf, distance))

    def stop(self, owner=None) -> None:
        """End the jog now (of ``owner`` only, when given): the executive stops the arm."""
        with self._lock:
            if self._lease is not None and (owner is None or self._lease.owner is owner):
                self._lease.expires = -np.inf
                self._lease.remaining = 0.0

    @property
    def active(self) -> JogRequest | None:
        lease = self._lease
        return lease.request if lease is not None else None

    def _begin(self, lease: _Lease) -> None:
        st = self.ex.status
        with self._lock:
            current = self._lease
            if current is not None and current.request == lease.request and current.owner is lease.owner:
                current.expires, current.remaining = lease.expires, lease.remaining
                return
            if st.activity not in (None, "stream") or st.state.value not in ("idle", "moving", "holding"):
                raise RigvidError(f"cannot jog while {st.state.value}" + (f" ({st.activity})" if st.activity else ""))
            self._lease = lease
            if current is None:
                self._q_target = st.q_cmd.copy()
                self.ik.reset()
        self.ex.set_speed(1.0)  # the jogger sets the pace; stops then use the full limits

    # ------------------------------------------------------------------ the jog thread
    def start(self) -> None:
        self._running = True
        self._thread = threading.Thread(target=self._run, name="rigvid-jog", daemon=True)
        self._thread.start()

    def shutdown(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(1.0)

    def _run(self) -> None:
        next_t = last = time.monotonic()
        while self._running:
            next_t += self.period
            now = time.monotonic()
            # A step covers the time since the last one, never more than a period: a late wake-up
            # followed by a catch-up must not push the target faster than the teach speed.
            self._tick(now, min(now - last, self.period))
            last = now
            time.sleep(max(0.0, next_t - time.monotonic()))

    def _tick(self, now: float, dt: float) -> None:
        with self._lock:
            lease = self._lease
            if lease is None:
                return
            live = now < lease.expires and lease.remaining > 0.0
            if live:
                self._advance(lease, dt)
            q_target = self._q_target.copy()
        st = self.ex.status
        if st.state.value not in ("idle", "moving", "holding") or st.activity not in (None, "stream"):
            self._end()  # a stop, a reset or another activity took over
            return
        # A finished step (not stopped: its lease never expires) keeps its target until the arm is there.
        arriving = lease.expires == np.inf and float(np.max(np.abs(st.q_cmd - q_target))) > 1e-5
        if live or arriving:
            self.ex.stream(q_target)
            return
        self.ex.abort()  # lease lapsed, step done or stopped: controlled stop to idle
        self._end()

    def _end(self) -> None:
        with self._lock:
            self._lease, self._q_target = None, None

    def _advance(self, lease: _Lease, dt: float) -> None:
        req = lease.request
        if req.axis in self.joint_axes:
            dq = self._joint_step(req, dt)
        else:
            dq = self._cartesian_step(req, dt)
        if np.isfinite(lease.remaining):
            moved = self._moved(req, dq)
            if moved >= lease.remaining and moved > 0.0:
                dq *= lease.remaining / moved
                lease.remaining = 0.0
            else:
                lease.remaining -= moved
        q = self._q_target + dq
        np.clip(q, self.limits.q_min, self.limits.q_max, out=q)
        if np.all(q == self._q_target) and np.isfinite(lease.remaining):
            lease.remaining = 0.0  # at a limit: the step cannot go further
        self._q_target = q

    def _joint_step(self, req: JogRequest, dt: float) -> np.ndarray:
        i = self.joint_axes.index(req.axis)
        speed = min(JOINT_JOG_SPEED, float(self.limits.v_max[i])) * self.override
        dq = np.zeros(self.limits.dof)
        dq[i] = req.direction * speed * dt
        # Cap the tool's linear speed: v_tcp = J_lin[:, i] * qdot_i (world-aligned Jacobian at the TCP).
        J = pin.computeFrameJacobian(self.model, self.data, self._q_target, self.tcp_id, pin.LOCAL_WORLD_ALIGNED)
        v_tcp = float(np.linalg.norm(J[:3, i])) * speed
        cap = self.teach_speed * self.override
        if v_tcp > cap:
            dq *= cap / v_tcp
        return dq

    def _cartesian_step(self, req: JogRequest, dt: float) -> np.ndarray:
        k = CARTESIAN_AXES.index(req.axis)
        twist = np.zeros(6)
        twist[k] = req.direction * (self.teach_speed if k < 3 else ANGULAR_JOG_SPEED) * self.override * dt
        pin.framesForwardKinematics(self.model, self.data, self._q_target)
        T_base_tcp = self.data.oMf[self.tcp_id]
        if req.frame == "tool":
            T_goal = T_base_tcp * pin.exp6(pin.Motion(twist[:3], twist[3:]))
        else:  # base axes through the tool centre point: rotate about them, translate along them
            R = pin.exp3(twist[3:]) @ T_base_tcp.rotation
            T_goal = pin.SE3(R, T_base_tcp.translation + twist[:3])
        self.ik.step(self._q_target, T_goal, self._q_target)
        return self.ik.dq.copy()

    def _moved(self, req: JogRequest, dq: np.ndarray) -> float:
        """Distance along the jogged axis that dq produces (rad for joints and rotations, m for translations)."""
        if req.axis in self.joint_axes:
            return float(abs(dq[self.joint_axes.index(req.axis)]))
        pin.framesForwardKinematics(self.model, self.data, self._q_target)
        T0 = self.data.oMf[self.tcp_id].copy()
        pin.framesForwardKinematics(self.model, self.data, self._q_target + dq)
        T1 = self.data.oMf[self.tcp_id]
        k = CARTESIAN_AXES.index(req.axis)
        if req.frame == "tool":
            delta = pin.log6(T0.actInv(T1)).vector
        else:
            delta = np.r_[T1.translation - T0.translation, pin.log3(T1.rotation @ T0.rotation.T)]
        return float(abs(delta[k]))
