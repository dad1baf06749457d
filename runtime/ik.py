"""IK-based servoing: one small QP per control tick, in the style of pink and mink.

For the current configuration q and a target pose T* of the tool frame, the
joint step dq (the tick's displacement, velocity * dt) solves

    minimise   1/2 ||W (J dq - alpha * s * xi)||^2                    frame task
             + 1/2 c_post^2 ||dq - alpha_post * (q_post - q)||^2      posture task
             + 1/2 (lambda + mu) ||dq||^2                              damping
    subject to lb <= dq <= ub

with xi = log6(T(q)^-1 T*) the frame error in the tool frame, J the tool-frame
Jacobian, W = diag(c_pos I3, c_rot I3), lambda a Tikhonov term and
mu = lm * ||W xi||^2 Levenberg-Marquardt damping (large for unreachable
targets, negligible while tracking). The bounds intersect, per joint:

* position with braking: |dq| stays below the distance a joint can still
  brake from at its acceleration limit, v <= -a dt/2 + sqrt((a dt/2)^2 + 2 a d),
  with d the distance to the limit minus a margin, so limits are approached
  with a controlled stop, never crossed;
* velocity: |dq| <= v_max dt;
* acceleration: |dq - dq_prev| <= a_max dt^2 (dropped only where it conflicts
  with the position bound, which wins).

Singularities: s scales the task from 1 down to 0 as the condition number of
J goes from ``singular_start`` to ``singular_stop`` (MoveIt Servo's 17 and 30);
beyond that the task holds and the status says SINGULAR_HOLD. The condition
number is refreshed every ``condition_every`` ticks (16 ms at 250 Hz by default). The solver and
all matrices are allocated once; the QP is assembled by a compiled kernel
(ik_kernel.py); :meth:`IKServo.step` returns a status code.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rigvid.drivers.hal import JointLimits
from rigvid.runtime.ik_kernel import assemble_qp
from rigvid.runtime.qp import QPStatus, make_box_qp


class IKStatus(enum.IntEnum):
    OK = 0
    SINGULAR_SCALED = 1  # near a singularity: motion scaled down
    SINGULAR_HOLD = 2  # at a singularity: the frame task holds
    QP_FAILED = 3  # solver failure: the step is zero (hold)


@dataclass(frozen=True)
class IKConfig:
    position_cost: float = 1.0
    orientation_cost: float = 0.5
    posture_cost: float = 1e-3
    task_gain: float = 1.0
    posture_gain: float = 1.0
    damping: float = 1e-12
    lm_damping: float = 1e-3
    #: Keep this far inside each joint's position limits (rad).
    limit_margin: float = 0.0
    acceleration_limits: bool = True
    singular_start: float = 17.0
    singular_stop: float = 30.0
    #: Re-evaluate the Jacobian's condition number every this many steps (an SVD costs ~10 us).
    condition_every: int = 4
    solver: str = "daqp"


class IKServo:
    """Immutable model and limits, mutable preallocated workspace; one :meth:`step` per tick."""

    def __init__(self, model: pin.Model, frame: str, limits: JointLimits, dt: float, config: IKConfig = IKConfig()):
        if not model.existFrame(frame):
            raise ValueError(f"frame {frame!r} is not in the model")
        self.model, self.data = model, model.createData()
        self.frame_id = model.getFrameId(frame)
        self.dt, self.config = dt, config
        n = model.nv
        self.n = n
        self.q_min = limits.q_min + config.limit_margin
        self.q_max = limits.q_max - config.limit_margin
        self.v_max = limits.v_max.copy()
        self.a_max = limits.a_max.copy()
        self._w = np.r_[np.full(3, config.position_cost), np.full(3, config.orientation_cost)]
        self._qp = make_box_qp(n, config.solver)
        # workspace
        self._H = np.zeros((n, n))
        self._g = np.zeros(n)
        self._lb = np.zeros(n)
        self._ub = np.zeros(n)
        self.dq_prev = np.zeros(n)
        self.dq = np.zeros(n)
        # constants of the hot path
        self._diag = config.posture_cost**2 + config.damping
        self._post_gain = config.posture_cost**2 * config.posture_gain
        self.v_max_dt = self.v_max * dt
        self._half = 0.5 * self.a_max * dt
        self._half_sq = self._half**2
        self._two_a = 2.0 * self.a_max
        self._da = self.a_max * dt * dt
        self.condition = 1.0
        self.scale = 1.0
        self.singular_status = IKStatus.OK
        self._ticks = config.condition_every  # evaluate the condition number on the first step
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile the QP kernel (once per machine, then cached) and set up the solver outside the loop."""
        q = np.clip(np.zeros(self.n), self.q_min, self.q_max)
        self.step(q, self.frame_pose(q).copy(), q)
        self.reset()

    def reset(self, dq_prev: np.ndarray | None = None) -> None:
        """Forget the previous step (start from rest unless told otherwise)."""
        self.dq_prev[:] = 0.0 if dq_prev is None else dq_prev
        self._ticks = self.config.condition_every

    def frame_pose(self, q: np.ndarray) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.frame_id]

    def step(self, q: np.ndarray, target: pin.SE3, q_posture: np.ndarray, v_max: np.ndarray | None = None) -> IKStatus:
        """Solve for the joint step toward ``target`` from ``q``; the result is in ``self.dq`` (rad per tick).

        ``v_max`` (rad/s) overrides the velocity limits for this tick (e.g. a reduced-speed mode).
        """
        cfg, data = self.config, self.data
        pin.computeJointJacobians(self.model, data, q)
        pin.updateFramePlacement(self.model, data, self.frame_id)
        J = pin.getFrameJacobian(self.model, data, self.frame_id, pin.LOCAL)
        xi = pin.log6(data.oMf[self.frame_id].actInv(target)).vector
        self._ticks += 1
        if self._ticks >= cfg.condition_every:
            self._ticks = 0
            self._update_singularity_scale(J)
        assemble_qp(
            J, xi, self._w, cfg.task_gain * self.scale, cfg.lm_damping, self._diag, self._post_gain, q, q_posture,
            self.q_min, self.q_max, self.v_max_dt if v_max is None else v_max * self.dt,
            self._half, self._half_sq, self._two_a, self.dt, self._da, self.dq_prev, cfg.acceleration_limits,
            self._H, self._g, self._lb, self._ub,
        )
        x, qp_status = self._qp.solve(self._H, self._g, self._lb, self._ub)
        status = self.singular_status
        if qp_status == QPStatus.FAILED:
            np.clip(0.0, self._lb, self._ub, out=self.dq)  # hold, or the least motion the bounds allow
            status = IKStatus.QP_FAILED
        else:
            np.clip(x, self._lb, self._ub, out=self.dq)
        self.dq_prev[:] = self.dq
        return status

    def _update_singularity_scale(self, J: np.ndarray) -> None:
        cfg = self.config
        sv = np.linalg.svd(J, compute_uv=False)
        self.condition = float(sv[0] / sv[-1]) if sv[-1] > 1e-12 else np.inf
        if self.condition <= cfg.singular_start:
            self.scale, self.singular_status = 1.0, IKStatus.OK
        elif self.condition >= cfg.singular_stop:
            self.scale, self.singular_status = 0.0, IKStatus.SINGULAR_HOLD
        else:
            self.scale = (cfg.singular_stop - self.condition) / (cfg.singular_stop - cfg.singular_start)
            self.singular_status = IKStatus.SINGULAR_SCALED


@dataclass(frozen=True)
class DryRun:
    """IK along a path without a robot: how well the arm could follow it from q0, within every limit."""

    max_pos_err: float  # m
    max_rot_err: float  # rad
    worst_index: int  # path sample with the largest position error
    q: np.ndarray  # joint configuration per control tick along the path
    q_final: np.ndarray  # after holding the path's end
    final_pos_err: float
    final_rot_err: float
    worst_condition: float  # the Jacobian's condition number at the worst sample (singular above IKConfig.singular_start)


def dry_run(model: pin.Model, frame: str, limits: JointLimits, path, q0: np.ndarray, config: IKConfig = IKConfig(), settle_steps: int = 250) -> DryRun:
    """Follow ``path`` (a PosePath) with the servo from q0, then hold its end for ``settle_steps`` ticks."""
    ik = IKServo(model, frame, limits, path.dt, config)
    q = np.array(q0, dtype=float)
    target = pin.SE3.Identity()
    qs, pos, rot, cond = [], [], [], []
    for k in range(path.n + settle_steps):
        path.at(min(k + 1, path.n - 1) * path.dt, target)
        ik.step(q, target, q0)
        q = q + ik.dq
        if k + 1 < path.n:
            T = ik.frame_pose(q)
            qs.append(q.copy())
            pos.append(float(np.linalg.norm(T.translation - target.translation)))
            rot.append(float(np.linalg.norm(pin.log3(T.rotation.T @ target.rotation))))
            cond.append(ik.condition)
    T = ik.frame_pose(q)
    final_pos = float(np.linalg.norm(T.translation - target.translation))
    final_rot = float(np.linalg.norm(pin.log3(T.rotation.T @ target.rotation)))
    pos.append(final_pos)
    rot.append(final_rot)
    cond.append(ik.condition)
    worst = int(np.argmax(pos))
    return DryRun(max(pos), max(rot), worst, np.array(qs).reshape(-1, len(q)), q.copy(), final_pos, final_rot, cond[worst])


def solve_pose(model: pin.Model, frame: str, limits: JointLimits, T_target: np.ndarray, q_seed: np.ndarray,
               config: IKConfig = IKConfig(), dt: float = 0.004, max_steps: int = 3000, tol: tuple[float, float] = (1e-5, 1e-4)):
    """A configuration placing ``frame`` at T_target, by running the servo from q_seed within the limits.

    Returns (q, position error m, rotation error rad); the caller decides whether the error is acceptable.
    """
    ik = IKServo(model, frame, limits, dt, config)
    target = pin.SE3(T_target[:3, :3], T_target[:3, 3])
    q = np.array(q_seed, dtype=float)
    for _ in range(max_steps):
        ik.step(q, target, q_seed)
        q += ik.dq
        T = ik.frame_pose(q)
        dpos = float(np.linalg.norm(T.translation - target.translation))
        drot = float(np.linalg.norm(pin.log3(T.rotation.T @ target.rotation)))
        if dpos < tol[0] and drot < tol[1]:
            break
    return q, dpos, drot
