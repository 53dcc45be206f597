"""The control path of one servo cycle, and slow point-to-point moves.

:class:`MotionController` wires action conversion (with IK), the Ruckig streamer and the safety
check: ``push_action`` once per action period, ``tick`` once per servo period, whose return
value is the next ServoJ command. :func:`move_to_joints` is the only set-up move of the
application (home pose, calibration): the same streamer and checks at a fraction of the speed.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from app.config import Config
from app.control.actions import ActionConverter, JointTarget
from app.control.kinematics import Nova2Kinematics
from app.control.safety import SafetyChecker, SafetyLimits, SafetyViolation
from app.control.streamer import ServoStreamer

# move_to_joints: a fraction of the configured velocity/acceleration/jerk limits.
SETUP_SPEED_FRACTION = 0.25


class MoveInterrupted(SafetyViolation):
    """A set-up move braked to rest before its goal: a stop request or a watchdog."""


def make_streamer(cfg: Config, limits: SafetyLimits, kinematics: Nova2Kinematics,
                  speed_fraction: float = 1.0) -> ServoStreamer:  # fmt: skip
    """The streamer within ``limits`` (safety.speed_scale applied there) times ``speed_fraction``, planning the
    tool at or below safety.tool_speed_planning_margin of the tool-speed limit (itself times ``speed_fraction``)."""
    return ServoStreamer(
        limits.lower_rad,
        limits.upper_rad,
        limits.max_velocity_rad_s * speed_fraction,
        limits.max_acceleration_rad_s2 * speed_fraction,
        limits.max_jerk_rad_s3 * speed_fraction,
        cfg.robot.servo_period_s,
        1.0 / cfg.policy.action_rate_hz,
        kinematics.tool_position,
        limits.max_tool_speed_m_s * cfg.safety.tool_speed_planning_margin * speed_fraction,
    )


def checked_step(streamer: ServoStreamer, safety: SafetyChecker, previous: np.ndarray | None) -> np.ndarray:
    """The streamer's next command, checked, and with it the stop that could follow it. A command that fails
    a check, or whose stop would take the tool out of the box or a link down to the table, is taken back:
    the streamer brakes from where it was (the state of the command last sent, whose stop was checked when
    it was computed) and SafetyViolation says why. While braking, the tool-speed check is left out: a
    jerk-limited stop may still gain a little tool speed before it slows, and cutting it short for that
    would end in Stop() at full speed."""
    braking = streamer.holding
    saved = streamer.save_state()
    try:
        q = streamer.step()
        safety.check(q, previous, braking=braking)
        if not braking:  # also when this step reached the segment's end and began to hold: a new stop
            reason = safety.stopping_violation(q, streamer.braking())
            if reason:
                raise SafetyViolation(f"{reason}: stopping now, early enough to stay inside")
    except SafetyViolation:
        streamer.restore_state(saved)
        raise
    return q


class MotionController:
    def __init__(self, cfg: Config, kinematics: Nova2Kinematics | None = None):
        self.cfg = cfg
        self.kinematics = kinematics or Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad)
        self.limits = SafetyLimits.from_config(cfg)
        self.streamer = make_streamer(cfg, self.limits, self.kinematics)
        self.safety = SafetyChecker(self.limits, self.kinematics, cfg.robot.servo_period_s)
        p = cfg.policy
        self.converter = ActionConverter(
            p.action_representation, p.features.action_layout, p.action_frame, self.kinematics
        )
        self._last_command: np.ndarray | None = None

    def reset(self, q_measured: np.ndarray) -> None:
        self.streamer.reset(q_measured)
        self._last_command = np.asarray(q_measured, dtype=float).copy()

    def rebase(self, q_sent: np.ndarray, measured_velocity: np.ndarray) -> None:
        """After a gap in the servo loop: go on from the command last sent at the arm's measured joint speeds (see
        :meth:`ServoStreamer.rebase`); the next :meth:`tick` is checked against that command."""
        self.streamer.rebase(q_sent, measured_velocity)
        self._last_command = np.asarray(q_sent, dtype=float).copy()

    def start_chunk(self, q_reference: np.ndarray) -> None:
        self.converter.start_chunk(q_reference)

    def push_action(self, action: np.ndarray, following: np.ndarray | None = None,
                    following_q: np.ndarray | None = None, expect_following: bool = False,
                    duration_s: float | None = None) -> JointTarget:  # fmt: skip
        """The action due now becomes the streamer's target, passing towards the next one if it is known:
        ``following`` (the next action of this chunk) or ``following_q`` (joints already converted, e.g.
        the next chunk's first action from :meth:`preview_next_chunk`); ``expect_following`` when it is
        still being computed; ``duration_s`` until the next action is due (see :meth:`ServoStreamer.set_target`)."""
        target = self.converter.convert(action)
        ahead = self.converter.convert(following, commit=False).q if following is not None else following_q
        if not self.streamer.set_target(target.q, ahead, expect_following, duration_s):
            raise SafetyViolation(f"action target {np.round(target.q, 4).tolist()} cannot be reached within the "
                                  "joint limits from the arm's motion: dropped, holding")  # fmt: skip
        return target

    def update_following(self, following: np.ndarray | None = None, following_q: np.ndarray | None = None) -> bool:
        """The next action arrived while the current one executes: re-plan through the current target."""
        ahead = self.converter.convert(following, commit=False).q if following is not None else following_q
        return self.streamer.set_following(ahead)

    def preview_next_chunk(self, action: np.ndarray, q_reference: np.ndarray) -> np.ndarray:
        """The joints of the next chunk's first action under that chunk's own reference (nothing committed)."""
        p = self.cfg.policy
        converter = ActionConverter(p.action_representation, p.features.action_layout, p.action_frame,
                                    self.kinematics)  # fmt: skip
        converter.start_chunk(q_reference)
        return converter.convert(action, commit=False).q

    def hold(self) -> None:
        self.streamer.hold()

    def await_action(self) -> None:
        """The next action is due and not there: see :meth:`ServoStreamer.hold_unless_stopping`."""
        self.streamer.hold_unless_stopping()

    @property
    def last_command(self) -> np.ndarray | None:
        """The joints last sent (a fresh array every tick, safe to read from another thread)."""
        return self._last_command

    def chunk_reference(self, q_measured: np.ndarray) -> np.ndarray:
        """The chunk-start reference policy.chunk_reference asks for: measured (QActual) or last commanded."""
        commanded = self._last_command
        if self.cfg.policy.chunk_reference == "commanded" and commanded is not None:
            return commanded.copy()
        return np.asarray(q_measured, dtype=float)

    def tick(self) -> np.ndarray:
        """The next joint command, safety-checked; raises SafetyViolation instead of returning a bad one."""
        q = checked_step(self.streamer, self.safety, self._last_command)
        self._last_command = q
        return q


def move_to_joints(
    cfg: Config,
    q_start: np.ndarray,
    q_goal: np.ndarray,
    send: Callable[[np.ndarray], None],
    kinematics: Nova2Kinematics | None = None,
    speed_fraction: float = SETUP_SPEED_FRACTION,
    timeout_s: float = 60.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
    tolerance_rad: float = 1e-4,
    should_stop: Callable[[], str | None] | None = None,
    stop_now: Callable[[], bool] | None = None,
) -> np.ndarray:
    """Move slowly from ``q_start`` (measured) to ``q_goal``, sending one checked command per servo period.

    The goal must lie inside the joint limits less the safety margin; it is refused, never clamped.
    ``should_stop`` is asked every period (the controller process's watchdogs and stop request): a
    reason brakes the move within the limits and raises :class:`MoveInterrupted` with it; ``stop_now``
    true cuts the braking short (a second stop request: the caller sends Stop() at once).
    """
    kinematics = kinematics or Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad)
    limits = SafetyLimits.from_config(cfg)
    goal = np.asarray(q_goal, dtype=float)
    if goal.shape != (6,) or not np.all(np.isfinite(goal)):
        raise SafetyViolation(f"move_to_joints: goal must be 6 finite joint values, got {goal}")
    if np.any(goal < limits.lower_rad) or np.any(goal > limits.upper_rad):
        raise SafetyViolation(f"move_to_joints: goal {np.round(goal, 4).tolist()} is outside the joint limits")
    period = cfg.robot.servo_period_s
    streamer = make_streamer(cfg, limits, kinematics, speed_fraction)
    safety = SafetyChecker(limits, kinematics, period)
    safety.check(goal, None)  # the goal's tool position must be inside the workspace box too
    streamer.reset(q_start)
    streamer.set_target(goal)
    previous = np.asarray(q_start, dtype=float)
    start = next_tick = clock()
    while True:
        try:
            q = checked_step(streamer, safety, previous)
        except SafetyViolation as exc:
            _brake(streamer, safety, previous, send, period, clock, sleep, stop_now)
            raise MoveInterrupted(f"move stopped: {exc}") from None
        send(q)
        previous = q
        if streamer.at_rest and np.max(np.abs(q - goal)) <= tolerance_rad:
            return q
        if clock() - start > timeout_s:
            _brake(streamer, safety, previous, send, period, clock, sleep, stop_now)
            raise MoveInterrupted(f"move_to_joints: goal not reached within {timeout_s} s; stopped")
        reason = should_stop() if should_stop is not None else None
        if reason:
            _brake(streamer, safety, previous, send, period, clock, sleep, stop_now)
            raise MoveInterrupted(f"move stopped: {reason}")
        next_tick += period
        delay = next_tick - clock()
        if delay > 0:
            sleep(delay)


def _brake(streamer: ServoStreamer, safety: SafetyChecker, previous: np.ndarray, send, period: float, clock, sleep,
           stop_now=None, max_cycles: int = 2000) -> None:  # fmt: skip
    """Decelerate to rest within the limits, still sending checked commands one servo period apart (a command
    that fails its check raises MoveInterrupted: the caller's Stop() follows)."""
    streamer.hold()
    next_tick = clock()
    for _ in range(max_cycles):
        if streamer.at_rest or (stop_now is not None and stop_now()):
            return
        try:
            q = checked_step(streamer, safety, previous)
        except SafetyViolation as exc:
            raise MoveInterrupted(f"braking ended early: {exc}") from None
        send(q)
        previous = q
        next_tick += period
        delay = next_tick - clock()
        if delay > 0:
            sleep(delay)
