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

import math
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
        self._last: tuple[list, np.ndarray] | None = None  # (command, tool position): one fk per cycle
        self._points: tuple | None = None  # (command, tool, links) of the last command checked
        self._allowed_step = limits.max_velocity_rad_s * period_s * STEP_TOLERANCE
        self._floor_z = limits.table_z_m + limits.link_clearance_m
        # The same limits as plain floats, for the per-tick comparisons.
        self._lower, self._upper = limits.lower_rad.tolist(), limits.upper_rad.tolist()
        self._allowed_step_values = self._allowed_step.tolist()
        self._box_min, self._box_max = limits.workspace_min_m.tolist(), limits.workspace_max_m.tolist()
        self._max_tool_speed = limits.max_tool_speed_m_s * STEP_TOLERANCE

    def check(self, q_cmd: np.ndarray, q_prev: np.ndarray | None, braking: bool = False) -> None:
        """Raise SafetyViolation unless ``q_cmd`` may be sent after ``q_prev``; ``braking``: the command is part
        of a stop, for which the tool-speed limit is not enforced (every other check is). Every servo tick runs
        it: the checks compare plain floats (numpy's per-call cost outweighs six values), and a message is worked
        out only when one fails."""
        q = np.asarray(q_cmd, dtype=float)
        values = q.tolist() if q.shape == (6,) else None
        # NaN compares false: the limits' comparison refuses non-finite values too (named as such below).
        if values is None or not all(lo <= v <= hi for lo, v, hi in zip(self._lower, values, self._upper)):
            raise SafetyViolation(self._joint_violation(q))
        position, links = self.kinematics.points(q)
        kept = q.copy()
        self._points = (kept, position, links)
        reason = self._place_violation(position, links)
        if reason:
            raise SafetyViolation(reason)
        last, self._last = self._last, (values, position)
        if q_prev is None:
            return
        previous = np.asarray(q_prev, dtype=float).tolist()
        if not all(abs(v - p) <= a for v, p, a in zip(values, previous, self._allowed_step_values)):
            step, allowed = np.abs(q - np.asarray(previous)), self._allowed_step
            j = int(np.argmax(step / allowed))
            raise SafetyViolation(
                f"joint{j + 1} step {step[j]:.5f} rad in one {self.period_s * 1e3:.1f} ms cycle exceeds "
                f"{allowed[j]:.5f} rad (velocity limit)"
            )
        if last is not None and last[0] == previous:
            prev_position = last[1]
        else:
            prev_position = self.kinematics.fk(previous).translation
        speed = math.dist(position.tolist(), prev_position.tolist()) / self.period_s
        if speed > self._max_tool_speed and not braking:
            raise SafetyViolation(f"tool speed {speed:.3f} m/s exceeds {self.limits.max_tool_speed_m_s} m/s")

    def _joint_violation(self, q: np.ndarray) -> str:
        """Why ``q`` fails the first check of :meth:`check`: not 6 finite values, or a joint outside its limits."""
        lim = self.limits
        if q.shape != (6,) or not np.isfinite(q).all():
            return f"command is not 6 finite joint values: {q}"
        j = int(np.argmax((q < lim.lower_rad) | (q > lim.upper_rad)))
        return f"joint{j + 1} command {q[j]:.4f} rad outside [{lim.lower_rad[j]:.4f}, {lim.upper_rad[j]:.4f}]"

    def _place_violation(self, position: np.ndarray, links: np.ndarray) -> str | None:
        (x, y, z), (lo_x, lo_y, lo_z), (hi_x, hi_y, hi_z) = position.tolist(), self._box_min, self._box_max
        if not (lo_x <= x <= hi_x and lo_y <= y <= hi_y and lo_z <= z <= hi_z):
            return f"tool position {np.round(position, 4).tolist()} m outside the workspace box"
        heights = links[:, 2].tolist()
        if min(heights) < self._floor_z:
            k = next(k for k, h in enumerate(heights) if h < self._floor_z)
            lim = self.limits
            return (f"{list(LINK_POINTS)[k]} at z {heights[k]:.4f} m, below the table ({lim.table_z_m} m) "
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
        if cached is not None and cached[0].tobytes() == np.asarray(q_now, dtype=float).tobytes():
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
        (x, y, z), (lo_x, lo_y, lo_z), (hi_x, hi_y, hi_z) = tool.tolist(), self._box_min, self._box_max
        box = min(x - lo_x, y - lo_y, z - lo_z, hi_x - x, hi_y - y, hi_z - z)
        lim = self.limits
        return min(box, min(links[:, 2].tolist()) - lim.table_z_m - lim.link_clearance_m)
