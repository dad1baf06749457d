"""The status snapshot the server publishes: everything the pendant's live panel shows, as plain JSON.

Built in the server from the executive's published :class:`Status` (never its internals), with the
server's own kinematics workspace for the tool pose, so nothing here touches the loop's buffers.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from rigvid.runtime.pendant.advice import explain


class StatusBuilder:
    def __init__(self, robot_name: str, arm_key: str, ex, gripper, teach_speed: float, freedrive: dict):
        self.robot_name, self.arm_key, self.ex, self.gripper = robot_name, arm_key, ex, gripper
        self.teach_speed, self.freedrive = teach_speed, freedrive
        desc = ex.description
        self.model = desc.pinocchio_model
        self.data = self.model.createData()
        self.tcp_id = self.model.getFrameId(desc.tcp_frame)
        self.limits = ex.limits
        self._loop: dict = {}
        self._gripper: dict | None = None

    def refresh_slow(self) -> None:
        """Loop statistics (percentiles over the ring buffer) and the gripper: a few times a second only."""
        self._loop = self.ex.stats.summary()
        if self.gripper is not None:
            try:
                g = self.gripper.read_state()
                self._gripper = {"width_m": round(float(g.width), 5), "grasped": bool(g.grasped),
                                 "force_n": None if not np.isfinite(g.force) else round(float(g.force), 2)}
            except Exception as exc:  # noqa: BLE001 - a gripper problem is shown, it never stops the server
                self._gripper = {"error": str(exc)}

    def tool_pose(self, q: np.ndarray) -> np.ndarray:
        """T_base_tcp at q (the server's own workspace)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.tcp_id].homogeneous.copy()

    def build(self, extra: dict) -> dict:
        return _finite(self._build(extra))

    def _build(self, extra: dict) -> dict:
        st = self.ex.status
        T = self.tool_pose(st.q)
        lim = self.limits
        sup = self.ex.supervisor
        last = sup.last
        return {
            "robot": self.robot_name,
            "arm": self.arm_key,
            "state": st.state.value,
            "activity": st.activity,
            "message": st.message,
            "at_rest": bool(st.at_rest),
            "t": round(float(st.t), 4),
            "joints": [{"name": n, "q": float(q), "dq": float(dq), "q_min": float(lo), "q_max": float(hi)}
                       for n, q, dq, lo, hi in zip(lim.names, st.q, st.dq, lim.q_min, lim.q_max)],
            "tcp": {"position_m": [float(v) for v in T[:3, 3]], "rpy_rad": [float(v) for v in pin.rpy.matrixToRpy(T[:3, :3])],
                    "T_base_tcp": np.round(T, 6).tolist()},
            "gripper": self._gripper,
            "speed_override": round(float(st.speed), 4),
            "plan_time_s": round(float(st.plan_time), 3),
            "plan_duration_s": round(float(st.plan_duration), 3),
            "ik": {"status": st.ik_status.name.lower(), "condition": round(float(st.condition), 2)},
            "loop": self._loop,
            "safety": {
                "mode": "manual" if sup.manual else "automatic",
                "tcp_speed_limit_m_s": float(sup.tcp_speed_limit),
                "teach_speed_m_s": float(self.teach_speed),
                "interventions": _copy(lambda: dict(sup.counts), {}),
                "last": None if last is None else {"check": last.check, "message": last.message, "t": round(float(last.t), 3)},
            },
            "fault": explain(st.state.value, st.message),
            "freedrive": self.freedrive,
            "events": self._events(),
            **extra,
        }

    def _events(self, n: int = 6) -> list[dict]:
        recent = _copy(lambda: list(self.ex.events)[-n:], [])
        return [{"t": round(float(t), 3), "kind": kind, "message": msg} for t, kind, msg in recent]


def _copy(read, fallback):
    """Copy a container the loop thread may be growing; retry rather than lock the loop."""
    for _ in range(3):
        try:
            return read()
        except RuntimeError:  # changed size during iteration
            continue
    return fallback


def _finite(obj):
    """JSON has no inf or NaN: they become null (e.g. an unbounded joint, a singular Jacobian's condition)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj
