"""The last check before a joint command leaves the application.

Every outgoing command must be finite, inside the joint limits less a margin, reachable from
the previous command within one cycle at the velocity limit, and put the tool inside the
workspace box below the maximum tool speed. A violation raises :class:`SafetyViolation`
with the reason; the caller stops the stream instead of sending.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.config import Config
from app.control.kinematics import Nova2Kinematics
from app.errors import MotionStopped

# Finite differences of a Ruckig-sampled trajectory exceed the continuous bound by rounding only.
STEP_TOLERANCE = 1.0 + 1e-6


class SafetyViolation(MotionStopped):
    """A command that must not be sent; the message says which limit and by how much."""


@dataclass(frozen=True)
class SafetyLimits:
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    max_velocity_rad_s: np.ndarray
    workspace_min_m: np.ndarray
    workspace_max_m: np.ndarray
    max_tool_speed_m_s: float

    @classmethod
    def from_config(cls, cfg: Config) -> SafetyLimits:
        limits = np.asarray(cfg.robot.joint_limits_rad, dtype=float)
        margin = cfg.safety.joint_limit_margin_rad
        box = np.asarray(cfg.safety.workspace_box_m, dtype=float)
        return cls(
            lower_rad=limits[:, 0] + margin,
            upper_rad=limits[:, 1] - margin,
            max_velocity_rad_s=np.asarray(cfg.robot.max_velocity_rad_s, dtype=float),
            workspace_min_m=box[0],
            workspace_max_m=box[1],
            max_tool_speed_m_s=cfg.safety.max_tool_speed_m_s,
        )

    def clamp(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower_rad, self.upper_rad)


class SafetyChecker:
    def __init__(self, limits: SafetyLimits, kinematics: Nova2Kinematics, period_s: float):
        self.limits = limits
        self.kinematics = kinematics
        self.period_s = period_s
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (command, tool position): one fk per cycle

    def check(self, q_cmd: np.ndarray, q_prev: np.ndarray | None) -> None:
        lim = self.limits
        q = np.asarray(q_cmd, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise SafetyViolation(f"command is not 6 finite joint values: {q}")
        out = (q < lim.lower_rad) | (q > lim.upper_rad)
        if out.any():
            j = int(np.argmax(out))
            raise SafetyViolation(
                f"joint{j + 1} command {q[j]:.4f} rad outside [{lim.lower_rad[j]:.4f}, {lim.upper_rad[j]:.4f}]"
            )
        position = self.kinematics.fk(q).translation.copy()
        if np.any(position < lim.workspace_min_m) or np.any(position > lim.workspace_max_m):
            raise SafetyViolation(f"tool position {np.round(position, 4).tolist()} m outside the workspace box")
        last, self._last = self._last, (q.copy(), position)
        if q_prev is None:
            return
        step = np.abs(q - q_prev)
        allowed = lim.max_velocity_rad_s * self.period_s * STEP_TOLERANCE
        if np.any(step > allowed):
            j = int(np.argmax(step / allowed))
            raise SafetyViolation(
                f"joint{j + 1} step {step[j]:.5f} rad in one {self.period_s * 1e3:.1f} ms cycle exceeds "
                f"{allowed[j]:.5f} rad (velocity limit)"
            )
        prev_position = last[1] if last is not None and np.array_equal(last[0], q_prev) else None
        if prev_position is None:
            prev_position = self.kinematics.fk(q_prev).translation
        speed = np.linalg.norm(position - prev_position) / self.period_s
        if speed > lim.max_tool_speed_m_s * STEP_TOLERANCE:
            raise SafetyViolation(f"tool speed {speed:.3f} m/s exceeds {lim.max_tool_speed_m_s} m/s")
