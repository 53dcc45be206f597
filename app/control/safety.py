"""The last check before a joint command leaves the application.

Every outgoing command must be finite, inside the joint limits less a margin, reachable from
the previous command within one cycle at the velocity limit, put the tool inside the
workspace box below the maximum tool speed, and keep the elbow, the wrist and the flange
``link_clearance_m`` above the table. The same box and table hold for the whole braking
trajectory that would follow the command (:meth:`SafetyChecker.stopping_violation`): the stream
stops early enough that the arm comes to rest inside. A violation raises :class:`SafetyViolation`
with the reason; the caller stops the stream instead of sending. ``safety.speed_scale`` scales
every velocity limit here and every velocity, acceleration and jerk limit of the streamer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.config import Config
from app.control.kinematics import LINK_POINTS, Nova2Kinematics
from app.errors import MotionStopped

# Finite differences of a Ruckig-sampled trajectory exceed the continuous bound by rounding only.
STEP_TOLERANCE = 1.0 + 1e-6


class SafetyViolation(MotionStopped):
    """A command that must not be sent; the message says which limit and by how much."""


@dataclass(frozen=True)
class SafetyLimits:
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    max_velocity_rad_s: np.ndarray  # speed_scale applied, as every limit below
    max_acceleration_rad_s2: np.ndarray
    max_jerk_rad_s3: np.ndarray
    workspace_min_m: np.ndarray
    workspace_max_m: np.ndarray
    max_tool_speed_m_s: float
    table_z_m: float = -np.inf
    link_clearance_m: float = 0.0

    @classmethod
    def from_config(cls, cfg: Config) -> SafetyLimits:
        r, s = cfg.robot, cfg.safety
        limits = np.asarray(r.joint_limits_rad, dtype=float)
        margin = s.joint_limit_margin_rad
        box = np.asarray(s.workspace_box_m, dtype=float)
        scale = s.speed_scale
        return cls(
            lower_rad=limits[:, 0] + margin,
            upper_rad=limits[:, 1] - margin,
            max_velocity_rad_s=np.asarray(r.max_velocity_rad_s, dtype=float) * scale,
            max_acceleration_rad_s2=np.asarray(r.max_acceleration_rad_s2, dtype=float) * scale,
            max_jerk_rad_s3=np.asarray(r.max_jerk_rad_s3, dtype=float) * scale,
            workspace_min_m=box[0],
            workspace_max_m=box[1],
            max_tool_speed_m_s=s.max_tool_speed_m_s * scale,
            table_z_m=s.table_z_m,
            link_clearance_m=s.link_clearance_m,
        )

    def clamp(self, q: np.ndarray) -> np.ndarray:
        return np.clip(q, self.lower_rad, self.upper_rad)


class SafetyChecker:
    def __init__(self, limits: SafetyLimits, kinematics: Nova2Kinematics, period_s: float):
        self.limits = limits
        self.kinematics = kinematics
        self.period_s = period_s
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # (command, tool position): one fk per cycle
        self._points: tuple | None = None  # (command, tool, links) of the last command checked
        self._allowed_step = limits.max_velocity_rad_s * period_s * STEP_TOLERANCE
        self._floor_z = limits.table_z_m + limits.link_clearance_m

    def check(self, q_cmd: np.ndarray, q_prev: np.ndarray | None, braking: bool = False) -> None:
        """Raise SafetyViolation unless ``q_cmd`` may be sent after ``q_prev``; ``braking``: the command is part
        of a stop, for which the tool-speed limit is not enforced (every other check is)."""
        lim = self.limits
        q = np.asarray(q_cmd, dtype=float)
        if q.shape != (6,) or not np.isfinite(q).all():
            raise SafetyViolation(f"command is not 6 finite joint values: {q}")
        out = (q < lim.lower_rad) | (q > lim.upper_rad)
        if out.any():
            j = int(np.argmax(out))
            raise SafetyViolation(
                f"joint{j + 1} command {q[j]:.4f} rad outside [{lim.lower_rad[j]:.4f}, {lim.upper_rad[j]:.4f}]"
            )
        position, links = self.kinematics.points(q)
        kept = q.copy()
        self._points = (kept, position, links)
        reason = self._place_violation(position, links)
        if reason:
            raise SafetyViolation(reason)
        last, self._last = self._last, (kept, position)
        if q_prev is None:
            return
        step = np.abs(q - q_prev)
        allowed = self._allowed_step
        if (step > allowed).any():
            j = int(np.argmax(step / allowed))
            raise SafetyViolation(
                f"joint{j + 1} step {step[j]:.5f} rad in one {self.period_s * 1e3:.1f} ms cycle exceeds "
                f"{allowed[j]:.5f} rad (velocity limit)"
            )
        prev_position = last[1] if last is not None and (last[0] == q_prev).all() else None
        if prev_position is None:
            prev_position = self.kinematics.fk(q_prev).translation
        speed = np.linalg.norm(position - prev_position) / self.period_s
        if speed > lim.max_tool_speed_m_s * STEP_TOLERANCE and not braking:
            raise SafetyViolation(f"tool speed {speed:.3f} m/s exceeds {lim.max_tool_speed_m_s} m/s")

    def _place_violation(self, position: np.ndarray, links: np.ndarray) -> str | None:
        lim = self.limits
        if (position < lim.workspace_min_m).any() or (position > lim.workspace_max_m).any():
            return f"tool position {np.round(position, 4).tolist()} m outside the workspace box"
        floor = self._floor_z
        low = links[:, 2] < floor
        if low.any():
            name = list(LINK_POINTS)[int(np.argmax(low))]
            return (f"{name} at z {links[int(np.argmax(low)), 2]:.4f} m, below the table ({lim.table_z_m} m) "
                    f"plus {lim.link_clearance_m} m clearance")  # fmt: skip
        return None

    def stopping_violation(self, q_now: np.ndarray, braking) -> str | None:
        """What would leave the box or come down to the table if braking started at ``q_now`` (``braking``:
        the streamer's :class:`~app.control.streamer.BrakingStop`, None at rest), or None. No point of the arm
        moves further while stopping than the sum over joints of travel times reach, so the path is sampled
        only when that bound exceeds the clearance left: first with the bound that needs no trajectory, then
        with Ruckig's own stop duration."""
        if braking is None:
            return None
        cached = self._points
        if cached is not None and np.array_equal(cached[0], q_now):
            tool, links = cached[1:]
        else:
            tool, links = self.kinematics.points(q_now)
        clearance = self._clearance(tool, links)
        reach = self.kinematics.reach_m
        if float(reach @ braking.quick_travel) < clearance or float(reach @ braking.travel()) < clearance:
            return None
        for q in braking.path():
            reason = self._place_violation(*self.kinematics.points(q))
            if reason:
                return f"braking from here: {reason}"
        return None

    def _clearance(self, tool: np.ndarray, links: np.ndarray) -> float:
        """How far the tool is from the box's faces and the links from the table's clearance, the nearest."""
        lim = self.limits
        box = min(float((tool - lim.workspace_min_m).min()), float((lim.workspace_max_m - tool).min()))
        return min(box, float(links[:, 2].min() - lim.table_z_m - lim.link_clearance_m))
