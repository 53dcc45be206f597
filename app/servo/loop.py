"""The servo-rate control loop: executes released actions, holds when none is ready, stops safely.

Every servo period it checks the watchdogs (feedback, robot error / collision / E-stop, the
chunk's inference, the gripper, the recorder's disk), starts the next action when one is due
and available (otherwise the streamer decelerates and holds), and sends the streamer's next
command as ServoJ. Any fault, the time limit or the operator's stop ends in a controlled stop:
decelerate within the limits while still streaming, then ``Stop()``.

It runs in the controller process (:mod:`app.servo.controller_process`, ``run()`` on that
process's main thread). ``nova-uad bench servo`` also runs it on a thread of the main process, as
the baseline the process is measured against (:mod:`app.benches.servo`).

A tick later than 1.5 servo periods after the previous one is an overrun: counted, the missed
ticks skipped (never sent as a burst), and more than ``controller.max_consecutive_overruns`` in a
row is a fault. Nothing of the plan is resumed after it: the arm stopped, or slowed, on the last
ServoJ while the loop was away, so the command computed for the tick that did not come is dropped,
the streamer goes on from the command last sent at the arm's measured joint speeds, and the action
clock moves on by the gap (each action still gets its whole segment: no catching up tick by tick).
A gap longer than ``controller.max_gap_s`` (a stall, a stopped process, a suspend) ends the episode
with ``Stop()`` where the arm is, without braking along a plan: the arm's state is no longer known
well enough for one. Gaps are measured on ``CLOCK_BOOTTIME``, which counts a suspend (monotonic
time does not), and cross-checked with the feedback packets' own clock.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np

from app.config import Config
from app.control.kinematics import IKError
from app.control.motion import MotionController
from app.control.safety import SafetyViolation
from app.metrics.timeline import ExecutedAction
from drivers.dobot.arm import NovaArm, QueueLagError, StaleFeedbackError
from drivers.dobot.dashboard import ConnectionLostError, ReplyTimeoutError
from drivers.dobot.protocol import MODE_ENABLE, MODE_RUNNING, DobotError

BRAKE_TIMEOUT_S = 3.0
OVERRUN_PERIODS = 1.5
REST_SPEED_RAD_S = 1e-3
TRACKING_ERROR_CAP_RAD = 0.2  # the speed-scaled tracking limit never grows past this


def controller_fault(state, last_command, safety, commanded_velocity=None) -> str | None:
    """Why nothing may be streamed to the arm in this state, or None: E-stop, collision, error,
    protective stop, a mode other than enabled or running (drag mode included), or the measured joints
    too far from the last command sent (``last_command`` None: nothing sent yet; see :func:`tracking_fault`)."""
    return mode_fault(state) or tracking_fault(state, last_command, safety, commanded_velocity)


def mode_fault(state) -> str | None:
    """Why the controller's own state forbids streaming, or None (see :func:`controller_fault`)."""
    if state.estop:
        return "emergency stop active on the controller"
    if state.collision:
        return "collision detected by the controller"
    if state.error:
        return f"robot error (mode {state.mode_name})"
    if state.protective_stop:
        return "protective stop on the controller"
    if not state.enabled or state.mode not in (MODE_ENABLE, MODE_RUNNING):
        return f"robot mode {state.mode_name}{'' if state.enabled else ', not enabled'}: nothing may be streamed"
    return None


def tracking_limits(safety, commanded_velocity=None) -> np.ndarray:
    """Each joint's tracking-error limit: ``safety.tracking_lag_s`` times its commanded speed (rad/s; None: at rest)
    plus ``safety.max_tracking_error_rad``, capped at ``TRACKING_ERROR_CAP_RAD`` (or the at-rest limit, if higher).
    A fixed limit that fits at rest trips at full speed, where the arm trails its command by the lag times the
    speed (1.57 rad/s over 64 ms of queued ServoJ, feedback age and servo lag is the whole 0.1 rad)."""
    return np.array(_tracking_limit_values(safety, commanded_velocity))


def _tracking_limit_values(safety, commanded_velocity) -> list[float]:
    """:func:`tracking_limits` as plain floats (the servo tick's test compares six values without numpy)."""
    at_rest = safety.max_tracking_error_rad
    if commanded_velocity is None:
        return [at_rest] * 6
    lag, cap = safety.tracking_lag_s, max(TRACKING_ERROR_CAP_RAD, at_rest)
    return [min(lag * abs(v) + at_rest, cap) for v in np.asarray(commanded_velocity, dtype=float).tolist()]


def tracking_fault(state, last_command, safety, commanded_velocity=None) -> str | None:
    """The measured joints too far from the last command sent (see :func:`tracking_limits`), or None
    (``last_command`` None: nothing sent). A pushed or blocked arm trips it at any speed. Every servo tick
    runs it: the test compares plain floats, and the message is worked out only when a joint is over."""
    if last_command is None:
        return None
    measured, sent = np.asarray(state.q_rad, dtype=float).tolist(), np.asarray(last_command, dtype=float).tolist()
    allowed = _tracking_limit_values(safety, commanded_velocity)
    if all(abs(m - c) <= limit for m, c, limit in zip(measured, sent, allowed)):
        return None
    error, allowed = np.abs(np.asarray(state.q_rad) - last_command), np.array(allowed)
    j = int(np.argmax(error - allowed))
    speed = 0.0 if commanded_velocity is None else abs(float(commanded_velocity[j]))
    return (f"tracking error: joint {j + 1} is {error[j]:.3f} rad from its command "
            f"(limit {allowed[j]:.3f} rad at {speed:.2f} rad/s commanded)")  # fmt: skip


class Fault(RuntimeError):
    """A reason to stop the episode."""


@dataclass
class ActiveChunk:
    handle: object  # ChunkHandle
    q_reference: np.ndarray
    request_ns: int
    index: int  # next action to execute
    end: int  # one past the last action to execute
    checked: int = 0  # actions whose targets were checked against the workspace box
    tool_path: object = None  # ToolPath of the checked actions (composed once each)
    started: bool = False  # its first action has started (its age was judged then)


class ServoLoop:
    def __init__(self, cfg: Config, arm: NovaArm, motion: MotionController, gripper=None, recorder=None,
                 after_tick=None, after_brake_tick=None):  # fmt: skip
        """``after_tick(now_ns, state, q_command)`` runs after every tick's ServoJ (the controller process
        publishes and reads its shared memory there); an exception from it stops the loop like a fault.
        ``after_brake_tick(now_ns, q_command)`` runs after each ServoJ of the controlled stop."""
        self.cfg, self.arm, self.motion = cfg, arm, motion
        self.gripper, self.recorder = gripper, recorder
        self.after_tick, self.after_brake_tick = after_tick, after_brake_tick
        self.period_s = cfg.robot.servo_period_s
        self.action_period_ns = int(round(1e9 / cfg.policy.action_rate_hz))
        self.executed_per_chunk = cfg.policy.executed_actions
        self.layout = cfg.policy.features.action_layout
        self._lock = threading.Lock()
        self._current: ActiveChunk | None = None
        self._next: ActiveChunk | None = None
        self.need_chunk = threading.Event()
        self.need_since_ns = 0
        self.executed: list[ExecutedAction] = []
        self.tick_ns: list[int] = []
        self.tick_q_command: list[np.ndarray] = []  # the ServoJ sent at each tick (one per tick_ns entry)
        self.stop_reason: str | None = None
        self.faulted = False
        self.stopped_at_rest = False
        self.overruns = 0
        self.longest_overrun_run = 0
        self.rebases = 0  # ticks after a gap that went on from the arm's measured state
        self.cpu_s = self.wall_s = 0.0  # this loop's own thread: CPU time and wall time it ran
        self.stop_started_ns = 0  # when the controlled stop began (the fault seen, or the stop asked for)
        self.heartbeat = None  # called while the controlled stop waits (the controller process's liveness)
        self.streaming_ended = None  # called before Stop() is delivered: nothing is streamed from here on
        self.poll_stop = None  # called first thing every tick: a stop asked for elsewhere takes effect this tick
        self._pending: np.ndarray | None = None  # computed and checked, to be sent at the next tick
        self._last_sent: np.ndarray | None = None
        self._sent_before_last: np.ndarray | None = None
        self._cut_braking = threading.Event()
        self._stop_in_place = False  # a tracking error or a gap: Stop() at once, no braking along the plan
        self._following_key: tuple | None = None  # what the executing action passes towards (None: unknown)
        self._stop_request: tuple[str, bool] | None = None
        self._sent_boot_ns = self._sent_ns = 0  # when the last ServoJ went out: CLOCK_BOOTTIME, monotonic (0: none)
        self._last_packet_ms = None  # the feedback packet's own TimeStamp at the previous tick
        self.finished = threading.Event()

    # ---------------------------------------------------------------- other threads' side
    def request_stop(self, reason: str, fault: bool = False) -> None:
        with self._lock:
            if self._stop_request is None:
                self._stop_request = (reason, fault)

    def stop_now(self) -> None:
        """A second stop request while braking: cut the braking short and send Stop() at once."""
        self._cut_braking.set()

    def offer_chunk(self, handle, q_reference: np.ndarray, request_ns: int, skip: int = 0) -> None:
        """The next chunk; ``skip`` leading actions are stale (RTC: executed while it was computed)."""
        chunk = ActiveChunk(
            handle, np.asarray(q_reference, dtype=float), request_ns, skip, skip + self.executed_per_chunk
        )
        with self._lock:
            self._next = chunk

    def progress(self) -> tuple[int | None, int, int]:
        """(current chunk id, actions left in it, actions executed in the episode)."""
        with self._lock:
            c = self._current
            left = 0 if c is None else max(0, c.end - c.index)
            return (None if c is None else c.handle.chunk_id), left, len(self.executed)

    def chunk_reference(self, q_measured: np.ndarray) -> np.ndarray:
        return self.motion.chunk_reference(q_measured)

    def current_left_over(self):
        """The current chunk's model-space actions not yet executed (RTC's prev_chunk_left_over)."""
        with self._lock:
            c = self._current
            if c is None or c.handle.model_actions is None:
                return None
            return c.handle.model_actions[c.index :]

    # ---------------------------------------------------------------- the loop
    def _commanded_velocity(self) -> np.ndarray | None:
        """The joint velocity of the last ServoJ sent (from the one before it), None before two were sent."""
        if self._last_sent is None or self._sent_before_last is None:
            return None
        return (self._last_sent - self._sent_before_last) / self.cfg.robot.servo_period_s

    def _check_watchdogs(self):
        state = self.arm.state()  # raises on stale or lost feedback
        reason = mode_fault(state)
        if reason:
            raise Fault(reason)
        reason = tracking_fault(state, self._last_sent, self.cfg.safety, self._commanded_velocity())
        if reason:
            # The arm is not where its command is (pushed, blocked): braking along the plan would drag it back
            # to the command at the controller's speed; Stop() where it is instead.
            self._stop_in_place = True
            raise Fault(reason)
        if self.gripper is not None and self.gripper.error:
            raise Fault(self.gripper.error)
        if self.recorder is not None and self.recorder.error:
            raise Fault(f"disk: {self.recorder.error}")
        return state

    def _check_released_targets(self) -> None:
        """Actions released since the last tick, of the executing and the next chunk, whose target puts the tool
        outside the workspace box end the episode now, before any of them executes (the braking margin would
        only stop the arm when it gets there)."""
        with self._lock:
            chunks = [c for c in (self._current, self._next) if c is not None]
        for chunk in chunks:
            actions, error = chunk.handle.snapshot()
            if error or actions is None:
                continue
            upto = min(len(actions), chunk.end)
            if upto <= chunk.checked:
                continue
            if chunk.tool_path is None:
                chunk.tool_path = self.motion.converter.tool_path(chunk.q_reference)
            targets = chunk.tool_path.extend(actions[chunk.checked : upto])
            lim = self.motion.limits
            outside = np.any((targets < lim.workspace_min_m) | (targets > lim.workspace_max_m), axis=1)
            if outside.any():
                j = int(np.argmax(outside))
                raise SafetyViolation(f"chunk {chunk.handle.chunk_id} action {chunk.checked + j}: target tool position "
                                      f"{np.round(targets[j], 4).tolist()} m outside the workspace box: "
                                      "refused before it executes")  # fmt: skip
            chunk.checked = upto

    def _next_action(self, now_ns: int, due_ns: int, segment_s: float | None = None) -> bool:
        """Start the next action if one is due (since ``due_ns``; 0: since its chunk's request) and
        available, to reach its target in ``segment_s``, when the action after it is due; False if the arm
        has to wait."""
        with self._lock:
            if self._next is not None and (self._current is None or self.cfg.uad.mode == "rtc"
                                           or self._current.index >= self._current.end):  # fmt: skip
                self._current, self._next = self._next, None
                self.motion.start_chunk(self._current.q_reference)
                self.need_chunk.clear()
            chunk = self._current
        if chunk is None or chunk.index >= chunk.end:
            if not self.need_chunk.is_set():
                self.need_since_ns = now_ns
                self.need_chunk.set()
            return False
        actions, error = chunk.handle.snapshot()
        if error:
            raise Fault(f"inference failed: {error}")
        if actions is None or len(actions) <= chunk.index:
            return False
        if not chunk.started:
            self._refuse_if_stale(chunk, now_ns)
            chunk.started = True
        i = chunk.index
        self._following_key, following, following_q = self._following_for(chunk, i, actions)
        # The next action of this chunk is the tail still being denoised: keep the pace until it lands.
        in_flight = (self._following_key is None and i + 1 < chunk.end and not chunk.handle.done
                     and not chunk.handle.streamed)  # fmt: skip
        target = self.motion.push_action(actions[i], following, following_q, in_flight, segment_s)
        if self.gripper is not None and self.layout.gripper:
            self.gripper.set_target(float(actions[i][self.layout.gripper[0]]))
        urgent = i < chunk.handle.num_urgent
        times = chunk.handle.times
        available = times.urgent_release_ns if urgent else times.tail_release_ns
        self.executed.append(ExecutedAction(chunk.handle.chunk_id, i, available, "urgent" if urgent else "tail",
                                            due_ns or chunk.request_ns, now_ns, chunk.request_ns,
                                            tuple(float(v) for v in target.q)))  # fmt: skip
        if self.recorder is not None:
            self.recorder.executed(now_ns, actions[i], "urgent" if urgent else "tail")
        with self._lock:
            chunk.index += 1
        return True

    def _refuse_if_stale(self, chunk: ActiveChunk, now_ns: int) -> None:
        """A policy chunk whose observation is older than ``controller.max_chunk_age_s`` as its first action would
        start ends the episode there. Streamed actions (a LeRobot robot, a replay) come without an observation: not
        judged."""
        if chunk.handle.streamed:
            return
        age_s = (now_ns - chunk.request_ns) / 1e9
        limit = self.cfg.controller.max_chunk_age_s
        if age_s > limit:
            raise Fault(f"chunk {chunk.handle.chunk_id}: its observation is {age_s:.2f} s old as it would start "
                        f"(limit controller.max_chunk_age_s {limit} s): refused")  # fmt: skip

    def _following_for(self, chunk: ActiveChunk, i: int, actions, known: tuple | None = None):
        """What action ``i`` of ``chunk`` passes towards, if it is known yet: (key, next action of this
        chunk, or the next chunk's first action as joints). RTC's next chunk takes over as soon as it is
        offered; otherwise it follows this chunk's last action. Nothing is converted when the key is
        ``known`` already."""
        with self._lock:
            upcoming = self._next
        if upcoming is not None and (self.cfg.uad.mode == "rtc" or i + 1 >= chunk.end):
            next_actions, error = upcoming.handle.snapshot()
            if error or next_actions is None or len(next_actions) <= upcoming.index:
                return None, None, None
            key = ("next chunk", upcoming.handle.chunk_id)
            if key == known:
                return key, None, None
            return key, None, self.motion.preview_next_chunk(next_actions[upcoming.index], upcoming.q_reference)
        if i + 1 < chunk.end and actions is not None and i + 1 < len(actions):
            return ("this chunk", chunk.handle.chunk_id, i + 1), actions[i + 1], None
        return None, None, None

    def _hand_over(self) -> None:
        """The action after the one executing became known since it started (UAD's tail arriving during
        the last urgent action, RTC's next chunk): re-plan the current segment to pass towards it."""
        with self._lock:
            chunk = self._current
        if chunk is None or chunk.index == 0:
            return
        actions, error = chunk.handle.snapshot()
        if error:
            return  # the next _next_action raises it
        key, following, following_q = self._following_for(chunk, chunk.index - 1, actions, self._following_key)
        if key is not None and key != self._following_key:
            self.motion.update_following(following, following_q)
            self._following_key = key

    def _announce_need(self, due_ns: int) -> None:
        """After a chunk's last action starts, say when the next chunk is due, so that its observation is
        taken at that moment rather than up to a servo tick later."""
        with self._lock:
            exhausted = self._current is not None and self._current.index >= self._current.end and self._next is None
        if exhausted and not self.need_chunk.is_set():
            self.need_since_ns = due_ns
            self.need_chunk.set()

    def _send(self, q: np.ndarray) -> None:
        r = self.cfg.robot
        self._sent_boot_ns, self._sent_ns = time.clock_gettime_ns(time.CLOCK_BOOTTIME), time.monotonic_ns()
        self.arm.servo_j(q, r.servo_period_s, r.servoj_aheadtime, r.servoj_gain)

    def _count_overrun(self, now_ns: int, consecutive: int) -> int:
        """Consecutive overruns after the tick at ``now_ns``; raises when there are too many in a row."""
        if not self.tick_ns or now_ns - self.tick_ns[-1] <= OVERRUN_PERIODS * self.period_s * 1e9:
            return 0
        self.overruns += 1
        consecutive += 1
        self.longest_overrun_run = max(self.longest_overrun_run, consecutive)
        limit = self.cfg.controller.max_consecutive_overruns
        if consecutive > limit:
            raise Fault(f"servo loop overran {consecutive} ticks in a row (limit {limit}): "
                        f"last tick {(now_ns - self.tick_ns[-1]) / 1e6:.1f} ms after the previous one")  # fmt: skip
        return consecutive

    def _send_gap_ns(self) -> int:
        """Time since the last ServoJ went out, on CLOCK_BOOTTIME (0 before the first), taken right before the next
        one goes: a gap over ``controller.max_gap_s`` is a fault that stops the arm where it is."""
        if not self._sent_boot_ns:
            return 0
        gap_ns = time.clock_gettime_ns(time.CLOCK_BOOTTIME) - self._sent_boot_ns
        limit = self.cfg.controller.max_gap_s
        if gap_ns > limit * 1e9:
            self._stop_in_place = True
            raise Fault(f"servo loop gap: {gap_ns / 1e6:.1f} ms without a ServoJ (limit controller.max_gap_s "
                        f"{limit} s): Stop() where the arm is")  # fmt: skip
        return gap_ns

    def _state_after_gap(self):
        """The arm's state from a feedback packet received after the last ServoJ went out, or a Fault that stops the
        arm where it is. The feedback's reader thread may have been stopped with the loop, and the packet it last
        took in then shows the arm as it was before the gap: the packets waiting in the socket are taken in first,
        and a packet from after the gap is waited for up to two servo periods."""
        self.arm.feedback.refresh()
        state = self.arm.state()
        if state.received_ns <= self._sent_ns:
            try:
                self.arm.feedback.wait_for_packet(2 * self.period_s)
            except (TimeoutError, ConnectionError):
                pass  # judged below, and by the state() that follows
            state = self.arm.state()
        if state.received_ns <= self._sent_ns:
            self._stop_in_place = True
            raise Fault("servo loop gap: no feedback from the arm since the last ServoJ: Stop() where the arm is")
        return state

    def _check_packet_clock(self, state) -> None:
        """The feedback packets' own clock (the controller's TimeStamp) saw a gap over ``controller.max_gap_s`` that
        the host's did not: stop where the arm is. The packet read at a tick may be up to the feedback staleness
        limit old, so that much of the packets' gap is not the loop's."""
        previous, self._last_packet_ms = self._last_packet_ms, state.timestamp_ms
        if previous is None:
            return
        limit = self.cfg.controller.max_gap_s
        gap_s = (state.timestamp_ms - previous) / 1e3
        if gap_s > limit + self.arm.feedback.stale_after_s:
            self._stop_in_place = True
            raise Fault(f"servo loop gap: the feedback packets' clock moved {gap_s * 1e3:.0f} ms between two ticks "
                        f"(limit controller.max_gap_s {limit} s): Stop() where the arm is")  # fmt: skip

    def _rebase(self) -> None:
        """The first ServoJ after a gap over 1.5 servo periods (at most ``controller.max_gap_s``): the arm stopped or
        slowed on the last one meanwhile, so the command computed for the tick that did not come is dropped and the
        stream goes on from the command last sent at the arm's measured joint speeds (below the rest threshold: at
        rest), the command for now computed from there."""
        measured = np.asarray(self._state_after_gap().qd_rad_s, dtype=float)
        self.motion.rebase(self._last_sent, np.where(np.abs(measured) < REST_SPEED_RAD_S, 0.0, measured))
        self._pending = self.motion.tick()
        self.rebases += 1

    def run(self) -> None:
        """The loop itself, on the calling thread, until a stop request or a fault; ends in a controlled stop."""
        cpu0, wall0 = time.thread_time(), time.monotonic()
        try:
            state = self.arm.state()
            self.motion.reset(state.q_rad)
            # Each tick sends the command computed in the previous one, first thing after the watchdogs, so
            # that the ServoJ leaves on the clock whatever IK and Ruckig cost this tick (one period of delay).
            self._pending = self.motion.tick()
            next_action_ns = 0
            waited = True  # the first action starts whenever it is available
            period_ns = int(round(self.period_s * 1e9))
            next_tick_ns = time.monotonic_ns()  # this tick's scheduled time (integer ns: no drift against T_act)
            consecutive_overruns = 0
            while True:
                now_ns = time.monotonic_ns()
                consecutive_overruns = self._count_overrun(now_ns, consecutive_overruns)
                self.tick_ns.append(now_ns)
                if self.poll_stop is not None:
                    self.poll_stop()
                with self._lock:
                    request = self._stop_request
                if request is not None:
                    self.stop_reason, self.faulted = request
                    break
                state = self._check_watchdogs()
                self._check_released_targets()
                gap_ns = self._send_gap_ns()
                self._check_packet_clock(state)  # a gap the host's clocks did not count
                if gap_ns > OVERRUN_PERIODS * period_ns:  # the arm went on without the loop: from its state now
                    self._rebase()
                    if not waited:  # every action keeps its whole segment: its clock moves on by the gap
                        next_action_ns += time.monotonic_ns() - self._sent_ns - period_ns
                    next_tick_ns = now_ns
                sent, self._pending = self._pending, None
                self._send(sent)
                self._sent_before_last, self._last_sent = self._last_sent, sent
                self.tick_q_command.append(sent)
                # Due or not is judged on the tick's scheduled time, not on when the sleep woke up: an action due
                # exactly at a tick (every 4th at 20 Hz and 8 ms) would otherwise start there or one tick later by
                # the wake-up jitter alone, and the commanded trajectory, laid out on T_s, with it.
                if next_tick_ns >= next_action_ns:
                    # Keep the action clock on its own grid: ticks only approximate T_act, and rounding up to the
                    # next tick every action would slow execution down. The segment ends when the next is due.
                    following_due_ns = (next_tick_ns if waited else next_action_ns) + self.action_period_ns
                    if self._next_action(now_ns, next_action_ns, (following_due_ns - next_tick_ns) / 1e9):
                        next_action_ns = following_due_ns
                        waited = False
                        self._announce_need(next_action_ns)
                    else:
                        waited = True
                        self.motion.await_action()
                else:
                    self._hand_over()
                self._pending = self.motion.tick()
                if self.after_tick is not None:
                    self.after_tick(now_ns, state, sent)
                next_tick_ns += period_ns
                delay = (next_tick_ns - time.monotonic_ns()) / 1e9
                if delay > 0:
                    time.sleep(delay)
                else:  # late: skip the missed ticks (counted as an overrun on the next one), never burst
                    next_tick_ns = time.monotonic_ns()
        except DobotError as exc:  # refused: the feedback (a packet or two behind the reply) may say why
            self.stop_reason, self.faulted = f"{self._controller_state_reason()}{type(exc).__name__}: {exc}", True
        except (Fault, StaleFeedbackError, ConnectionError, ReplyTimeoutError, QueueLagError, IKError,
                SafetyViolation) as exc:  # fmt: skip
            self.stop_reason, self.faulted = f"{type(exc).__name__}: {exc}", True
        except Exception as exc:  # a bug: still stop the arm, and say what happened
            self.stop_reason, self.faulted = f"internal error {type(exc).__name__}: {exc}", True
        finally:
            self._controlled_stop()
            self.cpu_s, self.wall_s = time.thread_time() - cpu0, time.monotonic() - wall0
            self.finished.set()

    def _await_fresh_feedback(self) -> None:
        """Give the feedback one more packet to show why the controller refused (it lags the reply)."""
        try:
            self.arm.feedback.wait_for_packet(0.05)
        except (TimeoutError, ConnectionError):
            pass

    def _controller_state_reason(self) -> str:
        self._await_fresh_feedback()
        try:
            state = self.arm.state()
        except (StaleFeedbackError, ConnectionError):
            return ""
        reason = controller_fault(state, None, self.cfg.safety)
        return f"{reason}; " if reason else ""

    def _controlled_stop(self) -> None:
        """Decelerate within the limits while streaming, then Stop(): Stop() is attempted whatever happens
        while braking (reconnecting once if the link is gone), and the arm is judged at rest by its
        measured joint speed, not by the command generator."""
        self.stop_started_ns = time.monotonic_ns()
        try:
            self._brake()
        except Exception as exc:  # an unexpected reply or a bug while braking: still Stop()
            self.stop_reason = f"{self.stop_reason}; braking ended early: {type(exc).__name__}: {exc}"
        if self.streaming_ended is not None:
            self.streaming_ended()
        try:
            self.arm.stop_reconnecting()
        except Exception as exc:
            self.stop_reason = f"{self.stop_reason}; Stop() not delivered: {exc}"
        self.stopped_at_rest = self._measured_at_rest()

    def _brake(self) -> None:
        if self._stop_in_place or not self._resumed_for_braking():
            return
        self.motion.hold()  # plans from the state the unsent command (if any) leaves the streamer in
        if self.heartbeat is not None:
            self.heartbeat()
        # A ServoJ reply that came late (the fault that may have started this stop): braking goes on on the same
        # link if it is in within a servo period; if not, nothing more is queued behind it and Stop() reconnects
        # (within the fault's detection target: the reply timeout + 2 servo periods to the first stop command).
        self.arm.motion.settle(self.period_s)
        deadline = time.monotonic() + BRAKE_TIMEOUT_S
        next_tick = time.monotonic()
        while self.arm.dashboard.connected and time.monotonic() < deadline and (
                self._pending is not None or not self.motion.streamer.at_rest):  # fmt: skip
            if self._cut_braking.is_set():
                self.stop_reason = f"{self.stop_reason}; braking cut short by a second stop request"
                return
            if self.heartbeat is not None:  # a late reply to the tick's ServoJ, then one to this: each within the limit
                self.heartbeat()
            try:
                q, self._pending = (self._pending if self._pending is not None else self.motion.tick()), None
                self._send(q)
            except (ConnectionLostError, ReplyTimeoutError, DobotError, QueueLagError, SafetyViolation, OSError) as exc:
                self.stop_reason = f"{self.stop_reason}; braking ended early: {type(exc).__name__}: {exc}"
                return
            now_ns = time.monotonic_ns()
            self.tick_ns.append(now_ns)
            self.tick_q_command.append(q)
            if self.after_brake_tick is not None:
                self.after_brake_tick(now_ns, q)
            next_tick += self.period_s
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def _resumed_for_braking(self) -> bool:
        """Whether braking may go on along a plan: after a gap (the stop asked for, or the fault seen, at the first
        tick after one) only from the arm's measured state, and only if it is known; False: Stop() where it is."""
        try:
            gap_ns = self._send_gap_ns()
            if gap_ns > OVERRUN_PERIODS * self.period_s * 1e9 and self._last_sent is not None:
                self._rebase()
        except Exception as exc:  # the gap's own fault, stale feedback, or no command from the measured state
            self.stop_reason = f"{self.stop_reason}; no braking after the gap: {type(exc).__name__}: {exc}"
            return False
        return True

    def _measured_at_rest(self, within_s: float = 0.5) -> bool:
        """The measured joints come to rest (every joint below 1 mrad/s) within ``within_s`` of Stop()."""
        deadline = time.monotonic() + within_s
        while True:
            if self.heartbeat is not None:
                self.heartbeat()
            try:
                if np.abs(self.arm.state().qd_rad_s).max() < REST_SPEED_RAD_S:
                    return True
            except (StaleFeedbackError, ConnectionError):
                return False
            if time.monotonic() > deadline:
                return False
            time.sleep(self.period_s)
