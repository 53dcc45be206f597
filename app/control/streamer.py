"""Servo-rate joint streaming on Ruckig: smooth, jerk-limited, never stop-and-go, never past a limit.

A new action target arrives every action period T_act; the control loop calls :meth:`step`
every servo period and sends what it returns (the ServoJ `t` equals the servo period). Each
segment is planned to reach its target when the next action is due, passing through it with the
velocity of a Catmull-Rom spline through the targets (from the previous target towards the following
action, when that is already known; zero only when it is not), so a stream of targets is followed
without stopping at each one; a target reached before the next action starts is passed at that
velocity. Without a next target the streamer brakes to rest (Ruckig's velocity interface: no
overshoot, no turning back) and holds. The free Ruckig ignores position
limits, so targets are clamped here and every planned trajectory's position extrema are
checked before it is followed.

Ruckig plans in joint space only, so the tool speed is kept here: every servo tick of a planned segment
is put through FK, and a segment that would move the tool faster than the planning limit is planned again
slower (its pass-through velocity and the joints' velocity limits scaled down for that segment). An arm
that starts a chunk late therefore catches up only with the speed the limit leaves. Braking to rest is
not scaled: a stop is never lengthened (the checker leaves the tool speed out while braking too).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig, Trajectory

from app.control.safety import SafetyViolation

DOFS = 6
VELOCITY_SCALES = (1.0, 0.6, 0.3, 0.0)
PATH_TOLERANCE_RAD = 1e-4
# The braking margin samples the stop every 2 servo periods: at the tool-speed limit the tool moves
# under 1 cm between samples, well inside the link clearance.
BRAKING_SAMPLE_STEPS = 2
# set_following keeps the plan it follows when the new pass-through velocity differs from the one that plan
# assumed by at most this fraction of its norm (plus KEEP_ABS_RAD_S): the next segment takes that up over a
# whole T_act, where a late re-plan would reshape only what is left of this one.
KEEP_RELATIVE = 0.02
KEEP_ABS_RAD_S = 1e-4
# BrakingStop.quick_travel's duration bound meets Ruckig's own where the longest stop is the simple one: this
# slack keeps it a bound through rounding.
QUICK_BOUND_SLACK = 1.0 + 1e-9
# A segment above the tool-speed planning limit is planned again with joint velocity limits this much lower
# than the measured excess asks for (the start state is fixed, so one rescale rarely lands exactly), at most
# this many times; a pass-through velocity is kept this far below the limit.
TOOL_SPEED_RESCALE = 0.98
TOOL_SPEED_ATTEMPTS = 8
MIN_VELOCITY_LIMIT = 1e-3  # rad/s: Ruckig needs a positive limit for a joint that did not move in the plan
COMMITTED_SPEED_TOLERANCE = 1e-3  # rad/s a joint's acceleration still adds: below it, no FK of the committed speed
# After its target a segment is passed at its end velocity until the next action starts: within a servo
# period or two of the plan's end, so those ticks are checked with it.
PASSING_STEPS = 2


class ServoStreamer:
    def __init__(
        self,
        lower_rad: np.ndarray,
        upper_rad: np.ndarray,
        max_velocity: np.ndarray,
        max_acceleration: np.ndarray,
        max_jerk: np.ndarray,
        servo_period_s: float,
        action_period_s: float,
        tool_position: Callable[[np.ndarray], np.ndarray] | None = None,
        max_tool_speed_m_s: float = np.inf,
    ):
        """``tool_position(q)``: the tool point of joints ``q`` (FK); with it, planned servo ticks move the tool
        no faster than ``max_tool_speed_m_s`` (the checker's limit times the planning margin) wherever a re-plan
        gets there (see :meth:`_plan_within_tool_speed`)."""
        if tool_position is None and np.isfinite(max_tool_speed_m_s):
            raise ValueError("a tool-speed limit needs the tool position (FK) to plan with")
        self._tool_position = tool_position
        self.max_tool_speed_m_s = max_tool_speed_m_s
        self.over_margin_plans = 0  # plans followed above max_tool_speed_m_s: none got under it (see above)
        self.lower = np.asarray(lower_rad, dtype=float)
        self.upper = np.asarray(upper_rad, dtype=float)
        self.max_velocity = np.asarray(max_velocity, dtype=float)
        self.servo_period_s = servo_period_s
        self.action_period_s = action_period_s
        self._otg = Ruckig(DOFS, servo_period_s)
        self._brake_otg = Ruckig(DOFS)  # offline: the braking trajectory of the braking margin
        self._brake_inp, self._brake_trajectory = InputParameter(DOFS), Trajectory(DOFS)  # reused each tick
        self._brake_inp.control_interface = ControlInterface.Velocity
        self._brake_inp.target_velocity, self._brake_inp.target_acceleration = np.zeros(DOFS), np.zeros(DOFS)
        self._inp = InputParameter(DOFS)
        self._out = OutputParameter(DOFS)
        self._inp.max_velocity = self.max_velocity
        self._inp.max_acceleration = np.asarray(max_acceleration, dtype=float)
        self._inp.max_jerk = np.asarray(max_jerk, dtype=float)
        jerk, acceleration = np.asarray(max_jerk, dtype=float), np.asarray(max_acceleration, dtype=float)
        self._half_inverse_jerk = 0.5 / jerk  # what a joint's acceleration still adds to its speed: a|a| / 2J
        # The braking margin's quick bound, joint by joint as plain floats: 1/2J, 1/J, 1/A and A/J.
        self._braking_constants = tuple(x.tolist() for x in (0.5 / jerk, 1.0 / jerk, 1.0 / acceleration,
                                                              acceleration / jerk))  # fmt: skip
        brake = self._brake_inp
        brake.max_velocity, brake.max_acceleration = self._inp.max_velocity, self._inp.max_acceleration
        brake.max_jerk = self._inp.max_jerk
        self.rejected_targets = 0
        self._holding = True
        self._target: np.ndarray | None = None  # the current segment's target
        self._segment_steps = 0  # servo periods since the current target was set
        self._segment_s = action_period_s  # the time the current segment was planned to take
        self._previous: np.ndarray | None = None  # the target before the current one, while streaming through it
        self._following: np.ndarray | None = None  # what the current segment's plan passes towards (None: a stop)
        self._passing = False  # the target is reached: passing it at its pass-through velocity
        self._plan_end_s = 0.0  # when the plan being followed ends, in the segment's time (from its target)
        self.reset(np.clip(np.zeros(DOFS), self.lower, self.upper))

    @property
    def position(self) -> np.ndarray:
        return np.array(self._inp.current_position)

    @property
    def velocity(self) -> np.ndarray:
        return np.array(self._inp.current_velocity)

    @property
    def at_rest(self) -> bool:
        return bool(
            self._holding
            and np.all(np.abs(self.velocity) < 1e-9)
            and np.all(np.abs(self._inp.current_acceleration) < 1e-9)
        )

    def reset(self, q: np.ndarray) -> None:
        """Start from rest at ``q`` (the measured joint position)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (DOFS,) or not np.all(np.isfinite(q)):
            raise SafetyViolation(f"cannot start streaming from {q}")
        if np.any(q < self.lower) or np.any(q > self.upper):
            raise SafetyViolation(f"start position {np.round(q, 4).tolist()} is outside the joint limits")
        self._inp.current_position = q
        self._inp.current_velocity = np.zeros(DOFS)
        self._inp.current_acceleration = np.zeros(DOFS)
        self._hold()

    def rebase(self, position: np.ndarray, velocity: np.ndarray) -> None:
        """The servo loop was away longer than 1.5 servo periods: the command computed for the tick that did not come
        is dropped, and the stream goes on from ``position`` (the command last sent) at ``velocity`` (the arm's
        measured joint speeds, within the joint limits and the tool-speed planning limit) with no acceleration. The
        segment being followed is planned again from there, to its target in the time it had left when that command
        was sent (the loop shifts its action clock by the gap), so the arm neither jumps to where the old plan would
        be by now nor hurries to catch up with it; braking, or passing a target at speed, goes on from the new state
        by itself."""
        position, velocity = np.asarray(position, dtype=float), np.asarray(velocity, dtype=float)
        if not (np.all(np.isfinite(position)) and np.all(np.isfinite(velocity))):
            raise SafetyViolation(f"cannot re-base the stream on {position} at {velocity}")
        inp = self._inp
        position = np.clip(position, self.lower, self.upper)
        velocity = np.clip(velocity, -self.max_velocity, self.max_velocity)
        if self._tool_position is not None and np.any(velocity):  # a measurement above the planning limit: to it
            dt = self.servo_period_s
            tool = self._tool_position
            speed = float(np.linalg.norm(tool(position + velocity * dt) - tool(position)))
            if speed / dt > self.max_tool_speed_m_s:
                velocity = velocity * (self.max_tool_speed_m_s * TOOL_SPEED_RESCALE * dt / speed)
        inp.current_position, inp.current_velocity, inp.current_acceleration = position, velocity, np.zeros(DOFS)
        self._segment_steps = max(self._segment_steps - 1, 0)  # back to the step of the command last sent
        if self._holding or self._passing or self._target is None:
            return
        remaining = self._segment_s - self._segment_steps * self.servo_period_s
        if not self._plan_segment(self._following, max(remaining, self.servo_period_s)):
            self.rejected_targets += 1  # no plan from here within the limits: holding, braking from the new state

    def _hold(self) -> None:
        self._passing = False
        self._inp.max_velocity = self.max_velocity  # a segment's lowered limits (tool speed) end with it
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.target_velocity = np.zeros(DOFS)
        self._inp.target_acceleration = np.zeros(DOFS)
        self._inp.minimum_duration = None
        self._holding = True

    def hold(self) -> None:
        """No next action: decelerate within the limits and hold where the arm comes to rest."""
        self._hold()

    def hold_unless_stopping(self) -> None:
        """No next action yet: a segment planned to end at rest on its target runs on to it (stopping short
        of the last target would only leave the arm off it); one passing through its target at speed, towards
        an action that has not come, brakes now."""
        if not self._holding and np.any(np.asarray(self._inp.target_velocity) != 0.0):
            self._hold()

    def set_target(self, target: np.ndarray, following: np.ndarray | None = None, expect_following: bool = False,
                   duration_s: float | None = None) -> bool:  # fmt: skip
        """The action due now (and the one after it, if already released). False if refused (held).

        ``duration_s``: the time until the next action is due (default T_act). Actions start on the first servo
        tick at or after their time on the T_act grid, so up to a servo period late; a segment planned for a
        whole T_act from there would reach its target up to a period after the next one starts, and the next
        segment would start with a distance its pass-through velocities do not fit. Against the jerk limit
        Ruckig then finds only a detour (a "blocked" duration), the path check refuses it, and the arm stops
        at a target it should pass: millimetres off a replayed path, where the pace was steady.

        ``expect_following``: the next action is being computed (UAD's tail in flight) and will very likely
        arrive during this segment; until :meth:`set_following` gives it, the segment passes through the
        target at the pace of the previous one instead of planning a stop that the arm would only have to
        undo. Should it not come, the loop holds and the arm brakes from that pace (within the limits)."""
        target = np.asarray(target, dtype=float)
        if target.shape != (DOFS,) or not np.all(np.isfinite(target)):
            self.rejected_targets += 1
            self._hold()
            return False
        previous = self._target
        self._previous = None if self._holding else previous
        self._target = np.clip(target, self.lower, self.upper)
        if following is None and expect_following and previous is not None:
            following = 2 * self._target - previous
        self._following = following
        self._segment_steps = 0
        self._segment_s = self.action_period_s if duration_s is None else max(duration_s, self.servo_period_s)
        if not self._plan_segment(following, self._segment_s):
            self.rejected_targets += 1
            return False
        return True

    def set_following(self, following: np.ndarray) -> bool:
        """The action after the current target became known mid-segment (UAD's tail, RTC's next chunk):
        re-plan to pass through the target towards it, in the time left of the segment, so the action grid
        is not stretched and the arm does not slow for a stop it will not make. False if there is no
        segment to re-plan (holding, or the target already reached), or if the plan being followed is kept:
        when the pass-through velocity towards ``following`` is within ``KEEP_RELATIVE`` of the one it
        assumed, or when the re-plan would reach the target later than it does. That plan was checked when
        it was made and passes through the target at the pace it assumed; the following action's own
        segment takes up the difference. Kept too where every re-plan would move the tool faster than the
        planning limit: the plan being followed was judged when it was made (under the limit, within the speed
        the arm was committed to, or counted in :attr:`over_margin_plans`), and a re-plan would only add to it.

        Why the last condition: late in a segment the arm is on the final phases of a time-synchronised
        jerk-limited profile, and Ruckig, asked from that state for an end velocity only slightly different
        (UAD's tail against the extrapolated pace: 0.3 mrad/s), can find only a detour of a few hundred ms
        for one joint; synchronised to it the other joints would swing past the target, and only the stop
        at the target would pass the path check: the arm braked at action U-1 where vanilla does not."""
        if self._holding or self._passing or self._target is None:
            return False
        following = np.asarray(following, dtype=float)
        if following.shape != (DOFS,) or not np.all(np.isfinite(following)):
            return False  # not an action to pass towards: the plan being followed was checked when it was made
        elapsed = self._segment_steps * self.servo_period_s
        remaining = self._segment_s - elapsed
        latest = max(remaining, self._plan_end_s - elapsed) + self.servo_period_s
        assumed = np.array(self._inp.target_velocity)
        wanted = self._pass_through_velocity(following)
        if np.max(np.abs(wanted - assumed)) <= KEEP_RELATIVE * np.linalg.norm(assumed) + KEEP_ABS_RAD_S:
            return False
        saved = self._saved_input()
        if self._plan_segment(following, max(remaining, self.servo_period_s), latest, hold_if_refused=False,
                              over_margin=False):  # fmt: skip
            self._following = following
            return True
        self._restore_input(saved)  # unchanged input: Ruckig goes on with the plan it is following
        return False

    def _saved_input(self) -> tuple:
        inp = self._inp
        return (inp.control_interface, np.array(inp.target_position), np.array(inp.target_velocity),
                np.array(inp.target_acceleration), inp.minimum_duration, np.array(inp.max_velocity), self._holding,
                self._plan_end_s)  # fmt: skip

    def _restore_input(self, saved: tuple) -> None:
        inp = self._inp
        (inp.control_interface, inp.target_position, inp.target_velocity, inp.target_acceleration,
         inp.minimum_duration, inp.max_velocity, self._holding, self._plan_end_s) = saved  # fmt: skip

    def _plan_segment(self, following: np.ndarray | None, duration_s: float, latest_s: float | None = None,
                      hold_if_refused: bool = True, over_margin: bool = True) -> bool:  # fmt: skip
        """Plan towards the current target; False (and holding, unless ``hold_if_refused`` is False) when no
        plan stays within the limits, or none reaches the target within ``latest_s`` (None: no bound).

        A pass-through velocity whose plans all move the tool faster than the planning limit is scaled down
        like an infeasible one (a chunk that turns sharply while the arm moves fast, RTC's next chunk taking
        over: passing the target slower lets the turn stay under it). Only if no scale gets under is the
        slowest of those plans followed, and counted in :attr:`over_margin_plans` (``over_margin`` False: refused
        at the first scale above it instead): the checker, the last line, judges each of its ticks; refusing a
        target here would stop the arm even where every tick is inside."""
        slowest = None  # (peak, input, duration) of the slowest plan over the planning limit, at any scale
        clamped = self._target
        velocity = self._pass_through_velocity(following)
        inp = self._inp
        inp.control_interface = ControlInterface.Position
        inp.target_position = clamped
        inp.target_velocity = velocity
        inp.target_acceleration = np.zeros(DOFS)
        inp.minimum_duration = duration_s
        self._holding = self._passing = False
        # An infeasible pass-through velocity makes Ruckig back up for a run-up or swing past the
        # target; scale it down until the plan heads straight for the target.
        start = np.asarray(inp.current_position)
        low, high = np.minimum(start, clamped) - PATH_TOLERANCE_RAD, np.maximum(start, clamped) + PATH_TOLERANCE_RAD
        for scale in VELOCITY_SCALES:

            def acceptable(plan: Trajectory, scale=scale) -> bool:
                if not self._extrema_within(plan, self.lower, self.upper):
                    return False
                if latest_s is not None and plan.duration > latest_s:
                    return False
                return scale == 0.0 or self._extrema_within(plan, low, high)

            plan, over = self._plan_within_tool_speed(velocity * scale, duration_s, acceptable)
            if plan is not None:
                self._plan_end_s = self._segment_steps * self.servo_period_s + plan.duration
                return True
            if over is not None and (slowest is None or over[0] < slowest[0]):
                slowest = over
            if slowest is not None and not over_margin:
                break  # refused: the next scales would cost their re-plans in this servo tick for nothing
        if slowest is not None and over_margin:
            self.over_margin_plans += 1
            _, saved, duration = slowest
            self._restore_input(saved)
            self._plan_end_s = self._segment_steps * self.servo_period_s + duration
            return True
        if hold_if_refused:
            self._hold()
        return False

    def _plan_within_tool_speed(self, velocity: np.ndarray, duration_s: float, acceptable: Callable[[Trajectory], bool]
                                ) -> tuple[Trajectory | None, tuple | None]:  # fmt: skip
        """The plan to the target passing it at ``velocity`` (slowed to the planning limit's tool speed), taking
        at least ``duration_s``, re-planned slower until no servo tick of it moves the tool faster than that
        limit (or than the arm is already committed to, see :meth:`_tool_speed_now`), and None; (None, None) if
        Ruckig finds no plan or the first is not ``acceptable`` (joint limits, path: checked before any FK).
        Leaves the input set to the plan returned (the joint velocity limits of a plan hold for that plan only).

        Slower means first the joints' velocity limits lowered to the speeds the plan reached times the excess,
        then (where they do not bind: Ruckig does not always reach a lowered limit from a state above it) the
        full limits and a longer duration. Not the duration first: a late segment (an arm catching up, its
        duration down to a servo period) is planned time-optimal, speeding up past the pace and slowing again;
        forced to take longer with the same end velocity, Ruckig slows down mid-segment or swings past the
        target to use the time, where lower velocity limits make it cruise slower. A re-planned plan that is not
        ``acceptable`` is skipped. Should none get under the limit (a chunk that turns while the arm moves fast:
        Ruckig's joint profiles add up to a faster tool through the turn), None and the slowest acceptable one as
        (its peak tool speed, the input that gives it, its duration), for :meth:`_plan_segment`."""
        inp = self._inp
        velocity = self._within_tool_speed(velocity)
        inp.target_velocity, inp.minimum_duration = velocity, duration_s
        inp.max_velocity = self.max_velocity
        plan = self._plan()
        if plan is None or not acceptable(plan):
            return None, None
        if self._tool_position is None:
            return plan, None
        allowed = self.max_tool_speed_m_s
        peak, ticks = self._peak_tool_speed(plan)
        if peak <= allowed:
            return plan, None
        allowed = max(allowed, self._tool_speed_now())  # over the limit: is it the speed the arm already has?
        if peak <= allowed:
            return plan, None
        best, first_duration = (peak, self._saved_input(), plan.duration), plan.duration
        for attempt in range(2 * TOOL_SPEED_ATTEMPTS):
            if attempt < TOOL_SPEED_ATTEMPTS:  # each joint's limit down to the speed it reached, times the excess
                joint_speeds = np.abs(np.diff(ticks, axis=0)).max(axis=0) / self.servo_period_s
                limit = np.clip(joint_speeds * (allowed / peak * TOOL_SPEED_RESCALE), MIN_VELOCITY_LIMIT,
                                self.max_velocity)  # fmt: skip
                inp.max_velocity, inp.target_velocity = limit, np.clip(velocity, -limit, limit)
            else:  # the full limits and a longer duration
                if attempt == TOOL_SPEED_ATTEMPTS:
                    inp.max_velocity, inp.target_velocity, plan = self.max_velocity, velocity, None
                longest = first_duration if plan is None else plan.duration
                inp.minimum_duration = longest * peak / allowed / TOOL_SPEED_RESCALE
            plan = self._plan()
            if plan is None or not acceptable(plan):
                continue
            peak, ticks = self._peak_tool_speed(plan)
            if peak <= allowed:
                return plan, None
            if peak < best[0]:
                best = (peak, self._saved_input(), plan.duration)
        return None, best

    def _tool_speed_now(self) -> float:
        """The tool speed the arm is already committed to whatever is planned from here: each joint's velocity
        once its acceleration is brought to zero as fast as the jerk limit allows (v + a|a| / 2J). A plan from
        an arm that is still speeding up when a new target comes (a chunk that turns while the arm is at the
        limit) may reach that speed, but never more."""
        inp, dt, tool = self._inp, self.servo_period_s, self._tool_position
        q, v, a = (np.asarray(x) for x in (inp.current_position, inp.current_velocity, inp.current_acceleration))
        committed = v + a * np.abs(a) * self._half_inverse_jerk
        return float(np.linalg.norm(tool(q + committed * dt) - tool(q))) / dt

    def _within_tool_speed(self, velocity: np.ndarray) -> np.ndarray:
        """``velocity`` at the target, scaled down so that the tool passes the target below the planning limit."""
        if self._tool_position is None or not np.any(velocity):
            return velocity
        dt, tool = self.servo_period_s, self._tool_position
        speed = float(np.linalg.norm(tool(self._target + velocity * dt) - tool(self._target))) / dt
        allowed = self.max_tool_speed_m_s * TOOL_SPEED_RESCALE
        return velocity * (allowed / speed) if speed > allowed else velocity

    def _peak_tool_speed(self, trajectory: Trajectory) -> tuple[float, np.ndarray]:
        """The fastest tool motion between two servo ticks the plan would send, as the checker measures it, and
        the joints of those ticks (from now: one period apart, the last at the plan's end, then ``PASSING_STEPS``
        more at the end velocity). Where a tick is still speeding a joint up, the speed that joint is committed
        to (:meth:`_tool_speed_now`) counts too: a new target may take over at any tick, and a plan from there
        could not avoid it. Runs on every plan: the ticks' joints are sampled first and handled as arrays, so that
        what is left per tick is Ruckig's sample and one FK."""
        dt, duration, tool, at_time = self.servo_period_s, trajectory.duration, self._tool_position, trajectory.at_time
        steps = int(duration / dt)
        times = [k * dt for k in range(1, steps + 1) if k * dt < duration]
        times.append(duration)
        samples = [at_time(t) for t in times]
        q = np.array([sample[0] for sample in samples])
        v = np.array([sample[1] for sample in samples])
        a = np.array([sample[2] for sample in samples])
        passing = [q[-1] + v[-1] * dt]  # the last sample is at the plan's end: its velocity is the end velocity
        for _ in range(PASSING_STEPS - 1):
            passing.append(passing[-1] + v[-1] * dt)
        ticks = np.vstack([np.asarray(self._inp.current_position, dtype=float), q, passing])
        positions = np.array([tool(tick) for tick in ticks])
        moved = np.diff(positions, axis=0)
        peak = float(np.einsum("ij,ij->i", moved, moved).max())
        added = a * np.abs(a) * self._half_inverse_jerk
        speeding_up = np.flatnonzero(np.abs(added).max(axis=1) > COMMITTED_SPEED_TOLERANCE)
        if speeding_up.size:
            committed = q[speeding_up] + (v[speeding_up] + added[speeding_up]) * dt
            for k, joints in zip(speeding_up.tolist(), committed):
                step = tool(joints) - positions[k + 1]
                peak = max(peak, float(step @ step))
        return peak**0.5 / dt, ticks

    def _pass_through_velocity(self, following: np.ndarray | None) -> np.ndarray:
        """The velocity to pass the current target with, within the velocity limits: a Catmull-Rom spline's,
        from the previous target to ``following`` over two T_act (towards ``following`` over one T_act when
        the arm comes from rest or from braking); zero without a (finite) following action and on a joint whose
        target is at a limit.

        Why not simply towards ``following``: the segment then ends at the speed of the next one while it has
        the distance of its own, so wherever the pace changes (an arm speeding up or slowing down, every
        segment of a demonstration) Ruckig has to slow down and catch up within one T_act against the jerk
        limit, which it often cannot: see :meth:`set_target`."""
        clamped = self._target
        velocity = np.zeros(DOFS)
        if following is not None:
            following = np.clip(np.asarray(following, dtype=float), self.lower, self.upper)
            if following.shape == (DOFS,) and np.all(np.isfinite(following)):
                if self._previous is not None:
                    velocity = (following - self._previous) / (2 * self.action_period_s)
                else:
                    velocity = (following - clamped) / self.action_period_s
                velocity = np.clip(velocity, -self.max_velocity, self.max_velocity)
        at_limit = (clamped <= self.lower) | (clamped >= self.upper)
        velocity[at_limit] = 0.0
        return velocity

    def _plan(self) -> Trajectory | None:
        """The trajectory the current input would give, computed without touching the streaming state
        (probing through ``update`` would make Ruckig take the next real update for an unchanged input)."""
        trajectory = Trajectory(DOFS)
        try:
            result = self._otg.calculate(self._inp, trajectory)
        except ValueError:  # a result the binding has no name for (ruckig 0.19.4: -101, a plan longer than 7,600 s)
            return None
        return trajectory if result in (Result.Working, Result.Finished) else None

    @staticmethod
    def _extrema_within(trajectory: Trajectory, low: np.ndarray, high: np.ndarray) -> bool:
        tol = 1e-9
        return all(b.min >= low[j] - tol and b.max <= high[j] + tol for j, b in enumerate(trajectory.position_extrema))

    def step(self) -> np.ndarray:
        """Advance one servo period; returns the joint command to send now."""
        try:
            result = self._otg.update(self._inp, self._out)
        except ValueError as exc:  # see _plan
            raise SafetyViolation(f"trajectory generation failed ({exc})") from None
        if result not in (Result.Working, Result.Finished):
            raise SafetyViolation(f"trajectory generation failed ({result})")
        if self._out.new_calculation and not self._extrema_within(self._out.trajectory, self.lower, self.upper):
            raise SafetyViolation("planned trajectory would leave the joint limits even when braking")
        q = np.array(self._out.new_position)
        self._out.pass_to_input(self._inp)
        self._segment_steps += 1
        if result == Result.Finished and not self._holding and not self._passing:
            self._pass_target()
        return q

    def _pass_target(self) -> None:
        """The target is reached. With a pass-through velocity, go on at it until the next action starts (the
        segment ended with the next action's due time, within a servo period of that start; the servo loop
        brakes through :meth:`hold_unless_stopping` if it is not there); at rest, hold: never turn back."""
        if not np.any(np.asarray(self._inp.target_velocity) != 0.0):
            self._hold()
            return
        self._passing = True
        self._inp.control_interface = ControlInterface.Velocity
        self._inp.target_velocity = np.array(self._inp.current_velocity)
        self._inp.target_acceleration = np.zeros(DOFS)
        self._inp.minimum_duration = None

    # ---------------------------------------------------------------- braking margin
    @property
    def holding(self) -> bool:
        return self._holding

    def save_state(self) -> tuple:
        """The streaming state, for :meth:`restore_state` (a command found unsafe is taken back)."""
        inp = self._inp
        return (np.array(inp.current_position), np.array(inp.current_velocity), np.array(inp.current_acceleration),
                self._segment_steps)  # fmt: skip

    def restore_state(self, state: tuple) -> None:
        """Back to a saved state, braking from there: the command computed since is never sent."""
        inp = self._inp
        inp.current_position, inp.current_velocity, inp.current_acceleration, self._segment_steps = state
        self._hold()

    def braking(self) -> BrakingStop | None:
        """The stop that would start from the current state, within the stream's limits (None when already at
        rest). Valid until the next call: it reuses one Ruckig input and trajectory."""
        inp = self._inp
        velocity, acceleration = inp.current_velocity, inp.current_acceleration  # lists: a test per value is cheaper
        if all(abs(v) < 1e-9 for v in velocity) and all(abs(a) < 1e-9 for a in acceleration):
            return None
        return BrakingStop(self, np.asarray(inp.current_position), velocity, acceleration)


class BrakingStop:
    """The stop from one streaming state (Ruckig's velocity interface to rest within the stream's limits, as
    :meth:`ServoStreamer.hold` would run it): bounds on each joint's travel while stopping, and its path.

    No joint is faster during the stop than its speed now plus what its acceleration still adds before the
    jerk limit takes it to zero, so that speed for the stop's duration bounds its travel. (Ruckig's
    position_extrema is not used: it reports 0 as an extremum of some braking profiles.) :attr:`quick_travel`
    takes the duration from a stop that is always possible (first the acceleration to zero, then the jerk-
    limited deceleration of each joint on its own): never shorter than Ruckig's, which is the fastest such
    stop, and computed without Ruckig. :meth:`travel` and :meth:`path` ask Ruckig for the stop itself."""

    def __init__(self, streamer: ServoStreamer, position: np.ndarray, velocity, acceleration):
        """``velocity`` and ``acceleration``: six values each (arrays or lists). Built every servo tick: the bound
        is worked out on plain floats, joint by joint (numpy's per-call cost outweighs six values)."""
        self._streamer = streamer
        self._position = position
        self._velocity, self._acceleration = np.asarray(velocity, dtype=float), np.asarray(acceleration, dtype=float)
        half_inverse_jerk, inverse_jerk, inverse_acceleration, ramp = streamer._braking_constants
        peak, longest = [], 0.0
        for j, (v, a) in enumerate(zip(self._velocity.tolist(), self._acceleration.tolist())):
            a = abs(a)
            peak.append(abs(v) + a * a * half_inverse_jerk[j])
            # The always-possible stop: the acceleration ramps to zero (|a|/J), then from at most the peak speed v
            # a jerk-limited deceleration takes v/A + A/J (2 sqrt(v/J) when v <= A^2/J, never more than v/A + A/J).
            longest = max(longest, a * inverse_jerk[j] + peak[j] * inverse_acceleration[j] + ramp[j])
        self._peak_speed = np.array(peak)
        self.duration_bound_s = longest * QUICK_BOUND_SLACK
        self.quick_travel = self._peak_speed * self.duration_bound_s
        self._trajectory: Trajectory | None = None

    def _computed(self) -> Trajectory:
        if self._trajectory is None:
            s = self._streamer
            brake, trajectory = s._brake_inp, s._brake_trajectory
            brake.current_position, brake.current_velocity = self._position, self._velocity
            brake.current_acceleration = self._acceleration
            if s._brake_otg.calculate(brake, trajectory) not in (Result.Working, Result.Finished):
                raise SafetyViolation("no braking trajectory from the current state")
            self._trajectory = trajectory
        return self._trajectory

    @property
    def duration_s(self) -> float:
        return self._computed().duration

    def travel(self) -> np.ndarray:
        """Each joint's travel bound over Ruckig's own stop duration (tighter than :attr:`quick_travel`)."""
        return self._peak_speed * self._computed().duration

    def path(self) -> np.ndarray:
        """The stop's positions every ``BRAKING_SAMPLE_STEPS`` servo periods, the last where it comes to rest."""
        trajectory = self._computed()
        step = BRAKING_SAMPLE_STEPS * self._streamer.servo_period_s
        times = [*np.arange(step, trajectory.duration, step), trajectory.duration]
        return np.array([trajectory.at_time(t)[0] for t in times])
