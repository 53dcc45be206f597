"""The arm's side in its own process: the controller process and its handle in the main process.

The controller process (``multiprocessing`` forkserver context) owns the arm's dashboard and feedback
connections from connect to close and runs everything that commands the arm: the servo loop of
an episode (streamer, IK, safety checker, watchdogs, ServoJ; :class:`app.servo.loop.ServoLoop`
on its main thread) and the slow set-up moves (home pose, calibration). It asks for real-time
scheduling (SCHED_FIFO at ``controller.realtime_priority``, ``controller.cpu`` if set) and runs
without it when refused; the episode summary says which it got. It sleeps between ticks.

The main process (conductor, inference, cameras, gripper, recorder) talks to it through one
shared-memory block (:mod:`app.servo.exchange`: chunks in; state, executed actions, ticks and
the end of a session out; a stop request in) and, for the rare commands (connect, a move, drag
mode, a tool output), a pipe. Nothing is pickled per tick.

Failure of either side:
- main process dies (SIGKILL included): the controller sees it exit (its pidfd) within a servo
  period, brakes within the limits while streaming, sends ``Stop()`` and exits;
- controller dies or hangs (no heartbeat for ``controller.stall_periods`` servo periods while the
  arm moves): the main process's watcher thread notices within that time, SIGKILLs it if it still
  lives (the dashboard takes one client at a time), connects, sends ``Stop()`` and ends the
  episode as faulted with the reason.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import os
import select
import signal
import threading
import time
from dataclasses import dataclass

import numpy as np

from app.config import Config
from app.control.kinematics import IKError, Nova2Kinematics
from app.control.motion import SETUP_SPEED_FRACTION, MotionController, MoveInterrupted, move_to_joints
from app.control.safety import SafetyViolation
from app.errors import MotionStopped, StopSignal
from app.metrics.timeline import ExecutedAction
from app.servo import exchange as x
from app.servo.interfaces import ReleaseTimes
from app.servo.loop import Fault, ServoLoop, controller_fault
from drivers.dobot.arm import STOP_DELIVERY_S, ArmState, NovaArm, StaleFeedbackError
from drivers.dobot.dashboard import ConnectionLostError, DashboardClient, ReplyTimeoutError
from drivers.dobot.protocol import DobotError

READY_TIMEOUT_S = 60.0  # the first start also starts the fork server, which imports the app (pinocchio, ruckig)
JOINT_LOG_EVERY = 4  # the recorder gets every 4th tick's joints (~31 Hz at 8 ms)

# Exceptions that cross the pipe by name (anything else arrives as RuntimeError with its text).
_EXCEPTIONS = {cls.__name__: cls for cls in (ConnectionError, ConnectionLostError, StaleFeedbackError, MoveInterrupted,
                                             SafetyViolation, MotionStopped, IKError, DobotError, ValueError,
                                             ReplyTimeoutError)}  # fmt: skip


def _interrupt_name(exc: BaseException) -> str:
    return exc.name if isinstance(exc, StopSignal) else "Ctrl-C"


class ControllerDied(ConnectionError):
    """The controller process is gone (died, hung and killed, or closed)."""


# ==================================================================================== child side


def connect_and_enable(arm: NovaArm, cfg: Config) -> None:
    """Connect, check the controller is ready, enable with the payload and wait until enabled."""
    arm.connect()
    state = arm.state()
    if state.error or state.estop:
        raise ConnectionError(f"robot not ready: mode {state.mode_name}{', E-stop active' if state.estop else ''}")
    arm.enable(cfg.robot.payload.mass_kg, cfg.robot.payload.center_of_mass_m)
    deadline = time.monotonic() + 2.0
    while not arm.state().enabled:  # the feedback shows the new mode a packet or two later
        if time.monotonic() > deadline:
            raise ConnectionError(f"robot did not enable: mode {arm.state().mode_name}")
        time.sleep(0.01)


def _ask_for_realtime(cfg: Config) -> tuple[bool, str]:
    c = cfg.controller
    granted, parts = True, []
    if c.realtime_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(c.realtime_priority))
            parts.append(f"SCHED_FIFO priority {c.realtime_priority}")
        except OSError as exc:
            granted = False
            parts.append(f"SCHED_FIFO priority {c.realtime_priority} refused ({exc.strerror}): normal scheduling")
    else:
        granted = False
        parts.append("normal scheduling (controller.realtime_priority 0)")
    if c.cpu is not None:
        try:
            os.sched_setaffinity(0, {c.cpu})
            parts.append(f"pinned to CPU {c.cpu}")
        except OSError as exc:
            parts.append(f"CPU {c.cpu} refused ({exc.strerror})")
    return granted, "; ".join(parts)


class SharedChunk:
    """A chunk slot seen from the controller: the servo loop reads it as a ChunkHandle."""

    model_actions = None  # RTC's left-over is taken in the main process, which holds the real handle

    def __init__(self, slot, chunk_id: int, num_urgent: int, streamed: bool = False):
        self._slot, self.chunk_id, self.num_urgent, self.streamed = slot, chunk_id, num_urgent, streamed
        self.times = ReleaseTimes()
        self._seen_seq = -1
        self._cached: tuple[np.ndarray | None, str | None] = (None, None)
        self._done = False

    @property
    def done(self) -> bool:
        """The whole chunk is released (or failed)."""
        self.snapshot()
        return self._done

    def snapshot(self) -> tuple[np.ndarray | None, str | None]:
        if int(self._slot["seq"]) == self._seen_seq:
            return self._cached
        record = x.read_locked(self._slot)
        if record is None:
            return self._cached
        if int(record["chunk_id"]) != self.chunk_id:
            return None, f"chunk {self.chunk_id}: its shared-memory slot was reused while it executed"
        self.num_urgent = int(record["num_urgent"])
        self.times.urgent_release_ns = int(record["urgent_release_ns"])
        self.times.tail_release_ns = int(record["tail_release_ns"])
        released = int(record["released"])
        error = x.text(record["error"]) or None
        self._done = released == len(record["actions"]) or error is not None
        self._cached = (np.array(record["actions"][:released]) if released else None), error
        self._seen_seq = int(record["seq"])
        return self._cached


class _ExecutedRing:
    """The servo loop's recorder in the controller: each started action goes to the executed ring."""

    error = None  # the recorder (and its disk) live in the main process, which requests the stop

    def __init__(self, ex: x.Exchange, loop_executed: list):
        self._ex, self._executed = ex, loop_executed

    def executed(self, now_ns: int, action, kind: str) -> None:
        count = int(self._ex["executed_count"])
        x.write_executed(self._ex["executed"], count % x.EXECUTED_RING, self._executed[-1], action)
        self._ex["executed_count"] = count + 1


class Controller:
    """The controller process's one object: the arm, the exchange, the pipe; ``serve()`` until closed."""

    def __init__(self, cfg: Config, ex: x.Exchange, conn, parent_pid: int):
        self.cfg, self.ex, self.conn, self.parent_pid = cfg, ex, conn, parent_pid
        self.period_s = cfg.robot.servo_period_s
        self.arm = NovaArm(cfg.robot, cfg.safety.feedback_stale_s, cfg.safety.max_queue_lag)
        self.kinematics = Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad)
        self.connected = False
        self.closing = False
        self._pending_session: tuple[int, int] | None = None
        self._stop_base = 0
        self._stop_now_base = 0
        self._offer_base = 0
        self.signalled: str | None = None  # SIGTERM or SIGHUP sent to this process alone
        self._parent_exit = ExitWatch(parent_pid)

    def on_signal(self, signum, _frame) -> None:
        self.signalled = signal.Signals(signum).name

    # ------------------------------------------------------------------ liveness and state
    def parent_alive(self) -> bool:
        return not self._parent_exit.exited()

    def heartbeat(self) -> None:
        self.ex["heartbeat_ns"] = time.monotonic_ns()

    def publish_state(self, state: ArmState | None = None) -> None:
        problem = ""
        if state is None and self.connected:
            try:
                state = self.arm.state()
            except ConnectionError as exc:
                problem = f"lost: {exc}"
            except StaleFeedbackError as exc:
                problem = f"stale: {exc}"
        elif not self.connected:
            problem = "lost: the arm is not connected"
        x.write_state(self.ex["state"], state, problem)

    def stop_requested(self) -> tuple[str, bool] | None:
        if int(self.ex["stop_seq"]) == self._stop_base:
            return None
        return x.text(self.ex["stop_reason"]) or "stop requested", bool(self.ex["stop_fault"])

    # ------------------------------------------------------------------ the process's loop
    def serve(self) -> None:
        while not self.closing:
            if not self.parent_alive():
                self._stop_and_exit()
                return
            self.heartbeat()
            self.publish_state()
            if self._pending_session is not None:
                session, self._stop_base = self._pending_session
                self._pending_session = None
                self.run_session(session)
                continue
            if self.signalled:
                self._stop_and_exit()
                return
            if self.conn.poll(self.period_s) and not self._answer_one():
                self._stop_and_exit()  # the main process's end closed: it is going away
                return
        self.arm.close()

    def _answer_one(self) -> bool:
        """Answer one command; False when the main process's end of the pipe is gone."""
        try:
            name, args = self.conn.recv()
        except (EOFError, OSError):
            return False
        try:
            value = getattr(self, f"rpc_{name}")(*args)
            self.conn.send(("ok", value))
        except Exception as exc:  # reported to the caller, who re-raises it
            self.conn.send(("error", type(exc).__name__, str(exc)))
        return True

    def _stop_and_exit(self) -> None:
        """The main process is gone (or this process was told to end), any servo loop has braked: Stop(), exit."""
        if self.connected:
            try:
                self.arm.stop()
            except (ConnectionError, ReplyTimeoutError, DobotError, OSError):
                pass
            self.arm.close()
        self.closing = True

    # ------------------------------------------------------------------ commands from the main process
    def rpc_connect(self) -> None:
        self.connected = True  # from here on, Stop() is attempted on the way out whatever happens
        connect_and_enable(self.arm, self.cfg)
        self.publish_state()

    def rpc_close(self) -> None:
        self.closing = True

    def rpc_start_drag(self) -> None:
        self.arm.start_drag()

    def rpc_stop_drag(self) -> None:
        self.arm.stop_drag()

    def rpc_stop(self) -> None:
        self.arm.stop()

    def rpc_tool_do(self, index: int, on: bool) -> None:
        self.arm.tool_do(index, on)

    def rpc_move_to_joints(self, goal, speed_fraction: float, timeout_s: float, stop_base: int) -> list:
        """A slow set-up move with the watchdogs and the stop request checked every period."""
        self._stop_base, self._stop_now_base = stop_base, int(self.ex["stop_now_seq"])
        r = self.cfg.robot
        last_sent = [None, None]  # the last ServoJ sent, the one before it

        def send(q):
            self.arm.servo_j(q, r.servo_period_s, r.servoj_aheadtime, r.servoj_gain)
            last_sent[:] = [q, last_sent[0]]

        def should_stop() -> str | None:
            self.heartbeat()
            if not self.parent_alive():
                return "the main process died"
            if self.signalled:
                return f"{self.signalled} to the controller process"
            try:
                state = self.arm.state()
            except (ConnectionError, StaleFeedbackError) as exc:
                return str(exc)
            self.publish_state(state)
            last, before = last_sent
            velocity = None if before is None else (last - before) / r.servo_period_s
            reason = controller_fault(state, last, self.cfg.safety, velocity)
            if reason:
                return reason
            request = self.stop_requested()
            return request[0] if request else None

        def stop_now() -> bool:
            self.heartbeat()
            return int(self.ex["stop_now_seq"]) != self._stop_now_base

        self.ex["moving"] = 1
        try:
            q = move_to_joints(self.cfg, self.arm.state().q_rad, np.asarray(goal, dtype=float), send, self.kinematics,
                               speed_fraction, timeout_s, should_stop=should_stop, stop_now=stop_now)  # fmt: skip
        except MoveInterrupted:
            self.ex["moving"] = 0  # braked: delivering Stop() to a slow controller is not a hang
            self._stop_quietly()
            raise
        finally:
            self.ex["moving"] = 0
        return np.asarray(q).tolist()

    def _stop_quietly(self) -> None:
        try:
            self.arm.stop_reconnecting()
        except (ConnectionError, ReplyTimeoutError, DobotError, OSError):
            pass

    def rpc_start_session(self, session: int, stop_base: int) -> None:
        """Start a servo session (an episode) as soon as this reply is sent; its fields are reset before the
        reply, so the main process never reads the previous session's rings as this one's."""
        ex = self.ex
        ex["session"], ex["finished"], ex["servo_active"] = session, 0, 1
        ex["executed_count"] = ex["tick_count"] = 0
        ex["need_chunk"], ex["current_chunk_id"], ex["current_left"] = 0, -1, 0
        self._offer_base = int(ex["offer_seq"])  # offers from here on belong to this session
        self._stop_now_base = int(ex["stop_now_seq"])
        self._pending_session = (session, stop_base)

    # ------------------------------------------------------------------ a servo session
    def run_session(self, session: int) -> None:
        ex = self.ex
        offer_seen = self._offer_base
        motion = MotionController(self.cfg, self.kinematics)
        # No gripper here: the main process commands it from the executed ring, where each started action is.
        loop = ServoLoop(self.cfg, self.arm, motion)
        loop.recorder = _ExecutedRing(ex, loop.executed)
        cpu0, wall0 = time.process_time(), time.monotonic()

        def after_tick(now_ns: int, state: ArmState, q: np.ndarray) -> None:
            nonlocal offer_seen
            ex["heartbeat_ns"] = now_ns
            self.publish_state(state)
            count = int(ex["tick_count"])
            tick = ex["ticks"][count % x.TICK_RING]
            tick["tick_ns"], tick["q_measured"], tick["q_command"] = now_ns, state.q_rad, q
            ex["tick_count"] = count + 1
            ex["last_command"], ex["has_last_command"] = q, 1
            current, left, _ = loop.progress()
            ex["current_chunk_id"], ex["current_left"] = (-1 if current is None else current), left
            ex["need_since_ns"] = loop.need_since_ns
            ex["need_chunk"] = loop.need_chunk.is_set()
            offered = int(ex["offer_seq"])
            if offered != offer_seen:
                slot = ex["chunks"][int(ex["offer_slot"])]
                record = x.read_locked(slot)
                # A writer preempted mid-write (under load) keeps the slot odd: read the offer again next tick
                # rather than drop it, which would leave the arm waiting for a chunk that never comes.
                if record is not None:
                    offer_seen = offered
                    chunk = SharedChunk(slot, int(record["chunk_id"]), int(record["num_urgent"]),
                                        bool(record["streamed"]))  # fmt: skip
                    loop.offer_chunk(chunk, record["q_reference"].copy(), int(record["request_ns"]),
                                     int(record["skip"]))  # fmt: skip
            request = self.stop_requested()
            if request is not None:
                loop.request_stop(*request)
            if int(ex["stop_now_seq"]) != self._stop_now_base:
                loop.stop_now()
            if self.signalled:
                loop.request_stop(f"{self.signalled} to the controller process", True)
            if not self.parent_alive():
                raise Fault("the main process died")
            if self.conn.poll(0) and not self._answer_one():
                raise Fault("the main process closed its link to the controller")

        def after_brake_tick(now_ns: int, q: np.ndarray) -> None:
            ex["heartbeat_ns"] = now_ns
            if int(ex["stop_now_seq"]) != self._stop_now_base:
                loop.stop_now()
            self.publish_state()
            count = int(ex["tick_count"])
            tick = ex["ticks"][count % x.TICK_RING]
            tick["tick_ns"], tick["q_command"] = now_ns, q
            tick["q_measured"] = ex["state"]["q"]
            ex["tick_count"] = count + 1
            ex["last_command"] = q

        loop.after_tick, loop.after_brake_tick, loop.heartbeat = after_tick, after_brake_tick, self.heartbeat
        # the main process's stop request is read before each tick's ServoJ, not a tick later in after_tick
        loop.poll_stop = lambda: (request := self.stop_requested()) is not None and loop.request_stop(*request)
        # Delivering Stop() may wait on a slow controller for seconds: not a hang (the watcher only judges
        # the heartbeat while something is streamed).
        loop.streaming_ended = lambda: ex.__setitem__("servo_active", 0)
        loop.run()
        ex["overruns"], ex["longest_overrun_run"], ex["rebases"] = loop.overruns, loop.longest_overrun_run, loop.rebases
        ex["over_margin_plans"] = loop.motion.streamer.over_margin_plans
        ex["cpu_s"], ex["wall_s"] = time.process_time() - cpu0, time.monotonic() - wall0
        ex["stop_started_ns"] = loop.stop_started_ns
        ex["faulted"], ex["at_rest"] = loop.faulted, loop.stopped_at_rest
        ex["servo_reason"] = x.encode(loop.stop_reason or "unknown")
        ex["servo_active"] = 0
        ex["finished"] = 1
        if not self.parent_alive():
            self._stop_and_exit()


class ExitWatch:
    """Whether process ``pid`` has exited, from its pidfd; one that is gone already counts as exited.

    Parent and child watch each other this way: the controller process is a child of the fork server,
    not of the main process, and the fork server's pipes say nothing once it is gone (a SIGHUP to the
    terminal's group ends it too) while both processes still run.
    """

    def __init__(self, pid: int):
        try:
            self._pidfd: int | None = os.pidfd_open(pid)
        except ProcessLookupError:
            self._pidfd = None

    def exited(self, timeout_s: float = 0.0) -> bool:
        """Waits up to ``timeout_s`` for the exit."""
        pidfd = self._pidfd
        if pidfd is None:
            return True
        poll = select.poll()  # one per call: two threads may wait at once (a poll object refuses that)
        poll.register(pidfd, select.POLLIN)
        return bool(poll.poll(math.ceil(timeout_s * 1000)))

    def kill(self) -> None:
        """SIGKILL through the pidfd: never a later process that reuses the pid."""
        pidfd = self._pidfd
        if pidfd is not None:
            with contextlib.suppress(ProcessLookupError):  # it exited on its own meanwhile
                signal.pidfd_send_signal(pidfd, signal.SIGKILL)

    def close(self) -> None:
        if self._pidfd is not None:
            os.close(self._pidfd)
            self._pidfd = None


def controller_main(cfg: Config, exchange_name: str, conn, parent_pid: int) -> None:
    """The controller process's entry point."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle: it asks for the stop
    # Ctrl-Z stops the whole foreground group: frozen here, the arm would hold a stale stream. The main process
    # brings the arm to a controlled stop through this process, then stops itself.
    signal.signal(signal.SIGTSTP, signal.SIG_IGN)
    ex = x.Exchange.attach(exchange_name, cfg.policy.chunk_size, cfg.policy.features.action_dim)
    granted, realtime = _ask_for_realtime(cfg)
    ex["realtime"] = x.encode(realtime)
    controller = Controller(cfg, ex, conn, parent_pid)
    for sig in (signal.SIGTERM, signal.SIGHUP):  # brake and stop, never die mid-stream
        signal.signal(sig, controller.on_signal)
    conn.send(("ready", os.getpid(), granted, realtime))
    try:
        controller.serve()
    finally:
        ex.view = None
        ex.memory.close()


# ==================================================================================== main-process side


@dataclass
class _Flag:
    """``need_chunk`` as the episode runner reads it."""

    ex: x.Exchange

    def is_set(self) -> bool:
        return bool(self.ex["need_chunk"])


class ControllerProcess:
    """The main process's handle on the controller process: the arm as the app sees it (``state()``,
    set-up moves, drag mode, tool outputs) and ``start_servo`` for an episode."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.period_s = cfg.robot.servo_period_s
        self.ex: x.Exchange | None = None
        self.pid: int | None = None
        self.realtime = ""
        self.realtime_granted = False
        self.dead_reason: str | None = None
        self._proc = None
        self._exit: ExitWatch | None = None
        self._conn = None
        self._rpc_lock = threading.Lock()
        self._closing = False
        self._session_count = 0
        self._session: ServoSession | None = None
        self._watcher: threading.Thread | None = None
        self._stop_lock = threading.Lock()
        # Held while writing a chunk slot; close() takes it to unmap the block, so that an engine thread
        # releasing late (a stalled chunk finishing after the episode) never writes into unmapped memory.
        self.publish_lock = threading.Lock()
        self.exchange_open = False
        self._last_state_record = None  # the last whole state record read (see state())

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> ControllerProcess:
        self.ex = x.Exchange.create(self.cfg.policy.chunk_size, self.cfg.policy.features.action_dim)
        self.exchange_open = True
        try:
            self._launch()
        except BaseException:  # a child that died or hung before it was ready, or Ctrl-C meanwhile
            self._release()
            raise
        self._watcher = threading.Thread(target=self._watch, name="controller-watcher", daemon=True)
        self._watcher.start()
        return self

    def _launch(self) -> None:
        # Forked from a server that has imported this module, once per main process: 20 ms a start instead of
        # spawn's 0.4-0.7 s of importing the app again. Each child still imports the main process's main
        # module (multiprocessing's prepare): nothing for nova-uad's CLI or pytest; LeRobot's scripts bring
        # PyTorch with theirs (about 9 s per connect under lerobot-replay, as under spawn).
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])
        self._conn, child_conn = ctx.Pipe()
        try:
            self._proc = ctx.Process(target=controller_main, args=(self.cfg, self.ex.name, child_conn, os.getpid()),
                                     name="nova-uad-controller", daemon=True)  # fmt: skip
            self._proc.start()
            self._exit = ExitWatch(self._proc.pid)
        finally:
            child_conn.close()
        if not self._conn.poll(READY_TIMEOUT_S):
            raise ControllerDied(f"the controller process did not start within {READY_TIMEOUT_S} s")
        try:
            _, self.pid, self.realtime_granted, self.realtime = self._conn.recv()
        except EOFError:  # it exited: its traceback went to this process's stderr
            self._exit.exited(2.0)
            code = self._proc.exitcode
            raise ControllerDied("the controller process exited before it was ready"
                                 + (f" (exit code {code})" if code is not None else "")) from None  # fmt: skip

    def _release(self) -> None:
        """End the child if it still runs and free what the start took: the pidfd, the pipe, the block (after a
        close, or a start that failed part-way)."""
        if self._exit is not None:
            self._kill()
            if self._watcher is not None:
                self._watcher.join(2.0)
            self._exit.close()
        if self._conn is not None:
            self._conn.close()
        with self.publish_lock:
            self.exchange_open = False
            self.ex.close()
        self._proc = None

    def connect(self) -> ControllerProcess:
        """Connect and enable the arm (in the controller process)."""
        self.call("connect", timeout_s=self.cfg.robot.connect_timeout_s + 5.0)
        return self

    def close(self) -> None:
        """Disconnect the arm and end the controller process (nothing moves at this point)."""
        if self._proc is None:
            return
        if self._session is not None and not self._session.finished.is_set():
            self._session.request_stop("closing", fault=True)
            self._session.finished.wait(5.0)
        self._closing = True
        if self.dead_reason is None:
            try:
                self.call("close", timeout_s=2.0)
            except (ControllerDied, TimeoutError, OSError, EOFError):
                pass
        self._exit.exited(5.0)
        self._release()

    def _kill(self) -> None:
        if self._proc is not None and not self._exit.exited():
            self._exit.kill()
            self._exit.exited(2.0)

    # ------------------------------------------------------------------ commands
    def call(self, name: str, *args, timeout_s: float | None = None):
        """Run ``rpc_<name>`` in the controller process; its exception is raised here."""
        interrupted: BaseException | None = None
        with self._rpc_lock:
            if self.dead_reason is not None:
                raise ControllerDied(self.dead_reason)
            self._conn.send((name, args))
            deadline = None if timeout_s is None else time.monotonic() + timeout_s
            while True:
                try:
                    if self._conn.poll(0.05):
                        break
                except (KeyboardInterrupt, StopSignal) as exc:
                    # Ctrl-C, SIGTERM or SIGHUP while the controller works on this (a set-up move): brake
                    # and wait for its answer, so the pipe stays in step; a second Ctrl-C: Stop() at once.
                    if interrupted is None:
                        interrupted = exc
                        self.request_stop(f"operator stop ({_interrupt_name(exc)})")
                    elif isinstance(exc, KeyboardInterrupt):
                        self.stop_now()
                    continue
                if self.dead_reason is not None or self._exit.exited():
                    raise ControllerDied(self.dead_reason or "the controller process exited")
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"controller process: no answer to {name} within {timeout_s} s")
            reply = self._conn.recv()
        if interrupted is not None:
            raise interrupted
        if reply[0] == "ok":
            return reply[1]
        _, kind, message = reply
        raise _EXCEPTIONS.get(kind, RuntimeError)(message)

    def state(self) -> ArmState:
        """The measured arm state the controller last published."""
        if self.dead_reason is not None or not self.exchange_open:
            raise ControllerDied(self.dead_reason or "the controller process is closed")
        record = x.read_locked(self.ex["state"])
        if record is None:  # the writer is mid-write (preempted on a loaded machine): its last whole record,
            record = self._last_state_record  # judged by its age below like any other
            if record is None:
                raise StaleFeedbackError("the controller process's state is being written")
        else:
            self._last_state_record = record
        problem = x.text(record["problem"])
        if problem.startswith("lost: "):
            raise ConnectionError(problem[len("lost: ") :])
        if problem:
            raise StaleFeedbackError(problem[len("stale: ") :])
        age_s = (time.monotonic_ns() - int(record["received_ns"])) / 1e9
        if age_s > self.cfg.safety.feedback_stale_s + 2 * self.cfg.controller.stall_periods * self.period_s:
            raise StaleFeedbackError(f"the controller process published no state for {age_s:.3f} s")
        return x.decode_state(record)

    def move_to_joints(self, goal, speed_fraction: float = SETUP_SPEED_FRACTION, timeout_s: float = 60.0):
        """The slow set-up move (home, calibration) in the controller; ``request_stop`` brakes it."""
        q = self.call("move_to_joints", np.asarray(goal, dtype=float).tolist(), speed_fraction, timeout_s,
                      int(self.ex["stop_seq"]), timeout_s=timeout_s + 10.0)  # fmt: skip
        return np.asarray(q)

    def request_stop(self, reason: str, fault: bool = False) -> None:
        """Brake whatever moves now (a set-up move or an episode) and send Stop()."""
        with self._stop_lock, self.publish_lock:
            if not self.exchange_open:
                return
            self.ex["stop_reason"], self.ex["stop_fault"] = x.encode(reason), fault
            self.ex["stop_seq"] += 1

    def stop_now(self) -> None:
        """A second stop request while braking: cut the braking short and send Stop() at once."""
        with self._stop_lock, self.publish_lock:
            if self.exchange_open:
                self.ex["stop_now_seq"] += 1

    def start_drag(self) -> None:
        self.call("start_drag")

    def stop_drag(self) -> None:
        self.call("stop_drag")

    def stop(self) -> None:
        self.call("stop")

    def tool_do(self, index: int, on: bool) -> None:
        self.call("tool_do", index, on)

    def start_servo(self, recorder=None, gripper=None) -> ServoSession:
        """Run the servo loop in the controller for one episode; the session is the episode's view of it."""
        self._session_count += 1
        self.call("start_session", self._session_count, int(self.ex["stop_seq"]))
        session = ServoSession(self, self._session_count, recorder, gripper)
        self._session = session
        return session

    # ------------------------------------------------------------------ the watcher thread
    def _watch(self) -> None:
        """Death or a hung heartbeat of the controller; drains the running session's rings."""
        # A tick may legitimately wait for a ServoJ reply up to its deadline: hung is silent for longer.
        stall_ns = (self.cfg.controller.stall_periods * self.period_s + self.cfg.robot.servoj_reply_timeout_s) * 1e9
        while not self._closing:
            died = self._exit.exited(self.period_s / 2)
            if self._closing:
                break
            session = self._session
            if died:
                self._controller_lost("the controller process died")
                break
            moving = bool(self.ex["servo_active"]) or bool(self.ex["moving"])
            silent_ns = time.monotonic_ns() - int(self.ex["heartbeat_ns"])
            if moving and silent_ns > stall_ns:
                self._controller_lost(f"the controller process hung (no heartbeat for {silent_ns / 1e6:.1f} ms, "
                                      f"limit {stall_ns / 1e6:.1f} ms); killed")  # fmt: skip
                break
            if session is not None and not session.finished.is_set():
                session.drain()

    def _controller_lost(self, reason: str) -> None:
        detected_ns = time.monotonic_ns()
        self.dead_reason = reason
        self._kill()
        delivered = self._deliver_stop()
        session = self._session
        if session is not None and not session.finished.is_set():
            session.drain()  # a session it ended before exiting (a SIGHUP to it, say) keeps its own end
            if not session.finished.is_set():
                session.end_lost(
                    reason if delivered is None else f"{reason}; Stop() not delivered: {delivered}", detected_ns
                )

    def _deliver_stop(self) -> str | None:
        """Connect to the dashboard and send Stop(); the reason it could not, or None."""
        r = self.cfg.robot
        deadline = time.monotonic() + STOP_DELIVERY_S
        why = "no attempt"
        while time.monotonic() < deadline:
            client = DashboardClient(r.address, r.dashboard_port, min(r.connect_timeout_s, 0.5), STOP_DELIVERY_S)
            try:
                client.connect()
                client.request("Stop()")
                return None
            except (ConnectionError, ReplyTimeoutError, DobotError, OSError) as exc:
                why = str(exc)  # the port may still be held by the dead process's socket for a moment
                time.sleep(0.02)
            finally:
                client.close()
        return why


class ServoSession:
    """One episode's servo loop in the controller, seen from the main process: the ServoRunner the episode
    runner drives (offer chunks, progress, need, executed actions, ticks, stop, the end)."""

    def __init__(self, controller: ControllerProcess, number: int, recorder=None, gripper=None):
        self.controller, self.number = controller, number
        self.ex = controller.ex
        self.recorder, self.gripper = recorder, gripper
        cfg = controller.cfg
        self.action_period_ns = int(round(1e9 / cfg.policy.action_rate_hz))
        self.executed: list[ExecutedAction] = []
        self.tick_ns: list[int] = []
        self.tick_q_command: list[np.ndarray] = []  # the ServoJ sent at each tick (braking included)
        self.need_chunk = _Flag(self.ex)
        self.finished = threading.Event()
        self.stop_reason: str | None = None
        self.faulted = False
        self.stopped_at_rest = False
        self.overruns = 0
        self.longest_overrun_run = 0
        self.rebases = 0
        self.over_margin_plans = 0
        self.stop_started_ns = 0
        self.cpu_percent = 0.0
        self.realtime = controller.realtime
        self._handles: dict[int, object] = {}
        self._skips: dict[int, int] = {}
        self._offers = 0
        self._drain_lock = threading.Lock()
        self._executed_read = self._ticks_read = 0
        layout = cfg.policy.features.action_layout
        self._gripper_dim = layout.gripper[0] if layout.gripper else None
        self._stop_sent = False

    @property
    def need_since_ns(self) -> int:
        return int(self.ex["need_since_ns"])

    def request_stop(self, reason: str, fault: bool = False) -> None:
        if not self._stop_sent:  # the first reason is the one the episode ends with
            self._stop_sent = True
            self.controller.request_stop(reason, fault)

    def stop_now(self) -> None:
        self.controller.stop_now()

    def join(self, timeout: float | None = None) -> None:
        self.finished.wait(timeout)

    def controller_figures(self) -> dict:
        return {"process": True, "realtime": self.realtime, "realtime_granted": self.controller.realtime_granted,
                "overruns": self.overruns, "longest_overrun_run": self.longest_overrun_run, "rebases": self.rebases,
                "over_margin_plans": self.over_margin_plans, "cpu_percent": round(self.cpu_percent, 2),
                "stop_started_ns": self.stop_started_ns}  # fmt: skip

    # ------------------------------------------------------------------ chunks in
    def offer_chunk(self, handle, q_reference: np.ndarray, request_ns: int, skip: int = 0) -> None:
        slot_index = self._offers % x.CHUNK_SLOTS
        self._offers += 1
        self._handles[handle.chunk_id], self._skips[handle.chunk_id] = handle, skip
        for old in [k for k in self._handles if k < handle.chunk_id - x.CHUNK_SLOTS]:
            del self._handles[old], self._skips[old]
        with self.controller.publish_lock:
            x.write_locked(self.ex["chunks"][slot_index], {
                "chunk_id": handle.chunk_id, "num_urgent": handle.num_urgent, "skip": skip, "request_ns": request_ns,
                "q_reference": np.asarray(q_reference, dtype=float), "released": 0, "error": b"",
                "urgent_release_ns": 0, "tail_release_ns": 0, "streamed": int(handle.streamed),
            })  # fmt: skip
        handle.add_listener(lambda h: self._publish(slot_index, h))
        self.ex["offer_slot"] = slot_index
        self.ex["offer_seq"] += 1

    def _publish(self, slot_index: int, handle) -> None:
        """The actions the handle has released so far into its slot (called on each release)."""
        actions, error = handle.snapshot()
        # U too: a remote chunk learns it with its first part, after the offer.
        fields = {"urgent_release_ns": handle.times.urgent_release_ns, "tail_release_ns": handle.times.tail_release_ns,
                  "error": x.encode(error or ""), "num_urgent": handle.num_urgent}  # fmt: skip
        with self.controller.publish_lock:
            if not self.controller.exchange_open:
                return  # the episode and its controller are gone
            slot = self.ex["chunks"][slot_index]
            if int(slot["chunk_id"]) != handle.chunk_id:
                return  # the slot holds a newer chunk already
            if actions is not None:
                actions = np.asarray(actions, dtype=float)
                horizon, width = slot["actions"].shape
                if actions.ndim != 2 or actions.shape[1] != width or len(actions) > horizon:
                    # Refused whole: the controller fails the chunk with this reason (a controlled stop).
                    fields["error"] = x.encode(f"chunk {handle.chunk_id}: released actions of shape {actions.shape} "
                                               f"do not fit its {horizon} x {width} slot")  # fmt: skip
                else:
                    fields["actions"] = np.concatenate([actions, np.zeros((horizon - len(actions), width))])
                    fields["released"] = len(actions)
            x.write_locked(slot, fields)

    # ------------------------------------------------------------------ what the episode runner reads
    def progress(self) -> tuple[int | None, int, int]:
        current = int(self.ex["current_chunk_id"])
        return (None if current < 0 else current), int(self.ex["current_left"]), int(self.ex["executed_count"])

    def current_left_over(self):
        """The current chunk's model-space actions not yet executed (RTC's prev_chunk_left_over)."""
        current, left, _ = self.progress()
        handle = self._handles.get(current)
        if handle is None or handle.model_actions is None:
            return None
        index = self._skips.get(current, 0) + self.controller.cfg.policy.executed_actions - left
        return handle.model_actions[index:]

    def chunk_reference(self, q_measured: np.ndarray) -> np.ndarray:
        if self.controller.cfg.policy.chunk_reference == "commanded" and self.ex["has_last_command"]:
            return np.array(self.ex["last_command"])
        return np.asarray(q_measured, dtype=float)

    # ------------------------------------------------------------------ the watcher's side
    def drain(self) -> None:
        """New executed actions and ticks to the episode's lists and the recorder; the gripper target; the end."""
        with self._drain_lock:
            ex = self.ex
            finished = bool(ex["finished"]) and int(ex["session"]) == self.number
            count = int(ex["executed_count"])
            action = None
            for i in range(self._executed_read, count):
                executed, action = x.read_executed(ex["executed"][i % x.EXECUTED_RING])
                self.executed.append(executed)
                if self.recorder is not None:
                    self.recorder.executed(executed.start_ns, action, executed.kind)
            self._executed_read = max(self._executed_read, count)
            if self.gripper is not None and action is not None and self._gripper_dim is not None:
                self.gripper.set_target(float(action[self._gripper_dim]))  # the newest action started
            ticks = int(ex["tick_count"])
            for i in range(max(self._ticks_read, ticks - x.TICK_RING), ticks):
                t = ex["ticks"][i % x.TICK_RING]
                self.tick_ns.append(int(t["tick_ns"]))
                self.tick_q_command.append(np.array(t["q_command"]))
                if self.recorder is not None and i % JOINT_LOG_EVERY == 0:
                    self.recorder.joints(int(t["tick_ns"]), np.array(t["q_measured"]), np.array(t["q_command"]))
            self._ticks_read = max(self._ticks_read, ticks)
            if self.gripper is not None and self.gripper.error:
                self.request_stop(self.gripper.error, fault=True)
            if self.recorder is not None and self.recorder.error:
                self.request_stop(f"disk: {self.recorder.error}", fault=True)
            if finished and not self.finished.is_set():
                self.stop_reason = x.text(ex["servo_reason"])
                self.faulted, self.stopped_at_rest = bool(ex["faulted"]), bool(ex["at_rest"])
                self.overruns, self.longest_overrun_run = int(ex["overruns"]), int(ex["longest_overrun_run"])
                self.rebases, self.over_margin_plans = int(ex["rebases"]), int(ex["over_margin_plans"])
                self.stop_started_ns = int(ex["stop_started_ns"])
                wall = float(ex["wall_s"])
                self.cpu_percent = 100.0 * float(ex["cpu_s"]) / wall if wall > 0 else 0.0
                self.finished.set()

    def end_lost(self, reason: str, detected_ns: int) -> None:
        """The controller died or hung: the watcher killed it and delivered Stop() (or says why not)."""
        self.stop_reason, self.faulted, self.stopped_at_rest = reason, True, False
        self.stop_started_ns = detected_ns
        self.finished.set()
