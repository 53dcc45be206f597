"""The controller process: the servo loop in its own process, and what happens when either side dies."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.benches.faults import controller_children
from app.config import CONFIG_DIR
from app.servo.loop import Fault, ServoLoop
from drivers.mock.controller import MockSettings
from drivers.mock.process import MockProcess
from tests.headroom import TIMING_HEADROOM_ARGS
from tests.runtime.test_episode_e2e import run_episode, sim_cfg

NOVA_UAD = str(Path(sys.executable).parent / "nova-uad")


def test_an_episode_runs_in_the_controller_process_and_reports_its_scheduling(tmp_path):
    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=2.0)
    c = result.controller
    assert c["process"] and c["realtime"] and c["cpu_percent"] is not None and c["cpu_percent"] >= 0
    assert ("SCHED_FIFO" in c["realtime"]) and (c["realtime_granted"] == ("refused" not in c["realtime"]))
    assert result.stop_reason == "time limit" and result.stopped_at_rest and result.executed_actions >= 10


def kill_controller(signal_number):
    def fault(world, hw, runner):
        fault.at_ns = time.monotonic_ns()
        os.kill(hw.arm.pid, signal_number)

    return fault


def test_controller_killed_the_main_process_stops_the_arm(tmp_path):
    fault = kill_controller(signal.SIGKILL)
    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=6.0, fault=fault)
    assert result.faulted and "controller process died" in result.stop_reason, result.stop_reason
    assert result.duration_s < 5.0
    assert "Stop() not delivered" not in result.stop_reason


def test_a_hung_controller_is_killed_and_the_main_process_sends_stop(tmp_path):
    fault = kill_controller(signal.SIGSTOP)  # alive but silent
    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=6.0, fault=fault)
    assert result.faulted and "hung" in result.stop_reason and "killed" in result.stop_reason, result.stop_reason
    assert "Stop() not delivered" not in result.stop_reason
    assert result.duration_s < 5.0


def test_the_stop_reaches_the_controller_on_the_wire_after_the_controller_dies(tmp_path):
    fault = kill_controller(signal.SIGKILL)
    holder = {}

    def keep(world):
        holder["mock"] = world.mock

    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=6.0, fault=fault, world_hook=keep)
    # snapshot was taken after the episode: the last command the mock got is the main process's Stop()
    assert snapshot["commands"][-1] == "Stop()"
    assert snapshot["speed_rad_s"] < 1e-6 and snapshot["overspeed_alarms"] == 0


def test_main_process_killed_the_controller_brakes_sends_stop_and_exits(tmp_path):
    with MockProcess(MockSettings()) as mock:
        args = [NOVA_UAD, "episode", "--config", str(CONFIG_DIR / "sim.yaml"), "--sleeping-policy", "--seconds", "30",
                "--runs-dir", str(tmp_path), "--set", f"robot.dashboard_port={mock.dashboard_port}",
                "--set", f"robot.feedback_port={mock.feedback_port}", "--set", "uad.num_urgent=2",
                "--set", "safety.feedback_stale_s=0.3", "--set", "safety.camera_stale_s=1.0",
                "--set", "controller.stall_periods=10", *TIMING_HEADROOM_ARGS]  # fmt: skip
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=tmp_path)
        try:
            deadline = time.monotonic() + 90
            while len(mock.call("arrivals", "servoj")) < 150:  # > 1 s of streaming
                assert proc.poll() is None, proc.stdout.read().decode()
                assert time.monotonic() < deadline, "the episode never started streaming"
                time.sleep(0.1)
            children = controller_children(proc.pid)
            assert len(children) == 1, children
            killed_ns = time.monotonic_ns()
            proc.kill()
            proc.wait(10)
            deadline = time.monotonic() + 10
            while os.path.exists(f"/proc/{children[0]}") and time.monotonic() < deadline:
                time.sleep(0.01)
            assert not os.path.exists(f"/proc/{children[0]}"), "the controller process outlived its parent"
            stops = mock.call("arrivals", "stop", killed_ns)
            assert len(stops) >= 1, "no Stop() after the main process died"
            servoj_after = mock.call("arrivals", "servoj", killed_ns)
            snapshot = mock.call("snapshot", 5)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert (stops[0] - killed_ns) / 1e9 < 3.0  # braking within the limits, then Stop()
    assert all(t <= stops[0] for t in servoj_after)  # nothing streamed after the Stop()
    assert snapshot["speed_rad_s"] < 1e-6 and snapshot["overspeed_alarms"] == 0


class _Clock:
    """A servo loop's overrun counting fed with made-up tick times."""

    def __init__(self, limit):
        self.loop = ServoLoop.__new__(ServoLoop)
        self.loop.period_s = 0.008
        self.loop.tick_ns = [0]
        self.loop.overruns = self.loop.longest_overrun_run = 0
        self.loop.cfg = sim_cfg(**{"controller.max_consecutive_overruns": limit})
        self.consecutive = 0

    def tick(self, after_ms):
        now = self.loop.tick_ns[-1] + int(after_ms * 1e6)
        self.consecutive = self.loop._count_overrun(now, self.consecutive)
        self.loop.tick_ns.append(now)


def test_overruns_are_counted_and_too_many_in_a_row_is_a_fault():
    clock = _Clock(limit=3)
    for ms in (8, 8, 12, 8, 13, 8, 8):  # 12 ms is on time (<= 1.5 periods); 13 ms is late
        clock.tick(ms)
    assert clock.loop.overruns == 1 and clock.consecutive == 0
    for _ in range(3):
        clock.tick(20)
    assert clock.loop.overruns == 4 and clock.loop.longest_overrun_run == 3
    with pytest.raises(Fault, match="overran 4 ticks in a row"):
        clock.tick(20)


def test_exchange_sequence_lock_gives_whole_records():
    from app.servo import exchange as x

    ex = x.Exchange.create(50, 7)
    try:
        x.write_locked(ex["state"], {"q": np.arange(6.0), "mode": 7})
        copy = x.read_locked(ex["state"])
        assert copy["q"].tolist() == list(range(6)) and int(copy["mode"]) == 7
        ex["state"]["seq"] += 1  # a writer that died mid-write
        assert x.read_locked(ex["state"], tries=10) is None
    finally:
        ex.close()


def test_a_state_record_caught_mid_write_reads_as_the_last_whole_one_until_it_is_stale(monkeypatch):
    """The controller preempted between its two sequence increments (a loaded machine) is no fault: the main
    process reads the last whole state, judged by its age; a writer that never lets go ends as stale feedback."""
    from app.servo import exchange as x
    from app.servo.controller_process import ControllerProcess
    from drivers.dobot.arm import ArmState, StaleFeedbackError

    cfg = sim_cfg()
    handle = ControllerProcess(cfg)
    handle.ex, handle.exchange_open = x.Exchange.create(cfg.policy.chunk_size, cfg.policy.features.action_dim), True
    try:
        q = np.arange(6.0) / 10
        state = ArmState(q, np.zeros(6), q, np.zeros(3), np.zeros(3), 5, False, False, False, True, False, 0, 0,
                         time.monotonic_ns())  # fmt: skip
        x.write_state(handle.ex["state"], state)
        assert handle.state().q_rad.tolist() == q.tolist()
        handle.ex["state"]["seq"] += 1  # odd: the writer is between its two increments
        handle.ex["state"]["q"] = np.full(6, 9.0)  # half-written
        assert handle.state().q_rad.tolist() == q.tolist()
        later = state.received_ns + int(2e9)
        monkeypatch.setattr(time, "monotonic_ns", lambda: later)
        with pytest.raises(StaleFeedbackError, match="published no state"):
            handle.state()
    finally:
        handle.ex.close()


@pytest.mark.parametrize("rows", [51, 0])
def test_released_actions_that_do_not_fit_the_slot_fail_the_chunk_and_leave_the_slot_whole(rows):
    """A tail with more rows than the chunk (a malformed remote ChunkPart), or the wrong width: the slot's
    counter is even again and the controller reads the chunk as failed with the reason."""
    from app.policy.engine import ChunkHandle
    from app.servo import exchange as x
    from app.servo.controller_process import ControllerProcess, ServoSession, SharedChunk

    cfg = sim_cfg()
    handle = ControllerProcess(cfg)
    handle.ex, handle.exchange_open = x.Exchange.create(cfg.policy.chunk_size, cfg.policy.features.action_dim), True
    try:
        session = ServoSession(handle, 1)
        chunk = ChunkHandle(7, 2)
        session.offer_chunk(chunk, np.zeros(6), time.monotonic_ns())
        chunk._release_urgent(np.ones((2, cfg.policy.features.action_dim)))
        width = cfg.policy.features.action_dim + (0 if rows else 1)
        chunk._release_all(np.ones((rows or cfg.policy.chunk_size, width)))
        slot = handle.ex["chunks"][0]
        assert int(slot["seq"]) % 2 == 0
        actions, error = SharedChunk(slot, 7, 2).snapshot()
        assert error and "do not fit its 50 x 7 slot" in error
    finally:
        handle.ex.close()


URGENT = 4  # U: the paper-shaped sleeping model's tail (T_VLM 130 ms + 10 x T_D 20 ms) lands during action U-1
MATCH = 0.02  # UAD's speed within 2% of vanilla's (the target); measured within 0.6% (see the test)


def speeds_around_the_boundary(tmp_path, mode, monkeypatch, seconds=6.0):
    """Per chunk id: (the commanded joint speed (rad/s, the ServoJ steps over T_s, as app.metrics.smoothness
    computes it) at every tick from the start of action U-1 to the start of action U+2, the speed at the start
    of action U, at the start of action U-2, and why the chunk is not comparable ("": it is)).

    Each mode runs in a fresh mock that starts at the home pose, and each chunk's reference is the joints
    commanded at the last tick before the chunk was due. The app's own reference (measured, or last commanded
    when read) is taken while the arm still brakes from the previous chunk, some milliseconds after the due
    time (the observation is built first) and from a feedback packet whose phase against the ticks each mock
    sets anew: one tick's difference moves the chunk's first target by 0.45 mrad of its 5.6 mrad, and that
    alone changed the speeds around action U by up to 9% between two runs."""
    from app.benches.mock_episode import mock_episodes
    from app.benches.sleeping_engine import SleepingStandIn
    from app.servo.controller_process import ControllerProcess, ServoSession

    sessions = []
    original = ControllerProcess.start_servo

    def start_servo(self, *args, **kwargs):
        sessions.append(original(self, *args, **kwargs))
        return sessions[-1]

    def reference_at_need(self, q_measured):  # the joints commanded at the last tick before the chunk was due
        from app.servo import exchange as x

        need, ex = self.need_since_ns, self.ex
        deadline = time.monotonic() + 0.5
        while True:
            count = int(ex["tick_count"])
            ticks = [ex["ticks"][i % x.TICK_RING] for i in range(max(0, count - 64), count)]
            if any(int(k["tick_ns"]) > need for k in ticks) or time.monotonic() > deadline:
                before = [k for k in ticks if int(k["tick_ns"]) <= need]
                return np.array(before[-1]["q_command"]) if before else np.asarray(q_measured, dtype=float)
            time.sleep(0.001)

    monkeypatch.setattr(ControllerProcess, "start_servo", start_servo)
    monkeypatch.setattr(ServoSession, "chunk_reference", reference_at_need)
    cfg = sim_cfg(**{"uad.mode": mode, "uad.num_urgent": URGENT})
    with mock_episodes(cfg, tmp_path, stand_in=SleepingStandIn()) as episodes:
        run_cfg = episodes.cfg
        result = episodes.run(seconds)
    assert result.stop_reason == "time limit"
    session = sessions[-1]
    t, q = np.asarray(session.tick_ns), np.asarray(session.tick_q_command)
    speed = np.linalg.norm(np.diff(q, axis=0), axis=1) / run_cfg.robot.servo_period_s
    starts = {(e.chunk_id, e.index): int(np.searchsorted(t, e.start_ns)) for e in session.executed}
    blocked = {e.chunk_id for e in session.executed if e.index == URGENT and e.available_ns > e.due_ns}
    late = np.diff(t) > 1.05 * run_cfg.robot.servo_period_s * 1e9  # a tick that ran late moves the schedule
    out = {}
    for (chunk, index), first in starts.items():
        last = starts.get((chunk, index + 3))
        if index == URGENT - 1 and last is not None and last < len(speed):
            # the tail itself came late (the sleeping model's sleeps overshot: UAD waits, rightly), or the
            # machine's load delayed ticks (a late tick moves the schedule) in the chunk up to U+2
            lagged = late[starts[(chunk, 0)] : last + 1].any()
            why = "tail late" if chunk in blocked else "late ticks" if lagged else ""
            at = speed[starts[(chunk, URGENT)]], speed[starts[(chunk, URGENT - 2)]]
            out[chunk] = (speed[first : last + 1], *at, why)
    return out


def test_uad_keeps_vanillas_speed_across_the_urgent_to_tail_boundary(tmp_path, monkeypatch):
    """Issue 14: UAD's commanded joint speed at the start of action U matches vanilla's (median over chunks,
    within 2%, and in each chunk), and so does every tick's from the start of U-1 to the start of U+2 in all
    but one chunk in four (a tick glitch the filters below miss).

    Chunk k of both modes is compared when both went through it undisturbed and reached action U-2 (where
    the modes do not differ yet) at the same speed within 1%. Measured on the mock (2 shared cores, load 3-5
    from other work), twice: all 7 chunks compared, at U within 0.2% (median 0.999), every tick from U-1 to
    U+2 within 0.6%. On the code before the fix: with the old hand-over (it fell back to a stop at action
    U-1 in one direction of the sleeping model) 0.967 at U and 0.905 around it in that direction's chunks;
    with the old action clock too (an action due exactly at a tick, U = 4 at 200 ms, started there or a tick
    later by sleep jitter) 0.94-1.07 at U, median 1.046."""
    vanilla = speeds_around_the_boundary(tmp_path / "vanilla", "vanilla", monkeypatch)
    uad = speeds_around_the_boundary(tmp_path / "uad", "uad", monkeypatch)
    common, why = [], {}
    for c in sorted(set(vanilla) & set(uad)):
        why[c] = vanilla[c][3] or uad[c][3]
        if not why[c] and abs(uad[c][2] / vanilla[c][2] - 1) > 0.01:
            why[c] = f"reached U-2 at {uad[c][2] / vanilla[c][2]:.3f} of vanilla's speed"
        if not why[c]:
            common.append(c)
    if len(common) < 3:
        pytest.skip(f"too loaded a machine to compare the modes' speeds: {why}")
    at_u = {c: round(float(uad[c][1] / vanilla[c][1]), 4) for c in common}
    median = float(np.median([uad[c][1] for c in common]) / np.median([vanilla[c][1] for c in common]))
    worst = {}  # per chunk, the tick from U-1 to U+2 where UAD's speed is furthest from vanilla's
    for c in common:
        n = min(len(uad[c][0]), len(vanilla[c][0]))
        ratio = uad[c][0][:n] / vanilla[c][0][:n]
        worst[c] = round(float(ratio[np.argmax(np.abs(ratio - 1))]), 4)
    figures = {"median at U": round(median, 4), "at U": at_u, "worst U-1..U+2": worst, "left out": why}
    assert abs(median - 1) <= MATCH, figures
    assert all(abs(r - 1) <= MATCH for r in at_u.values()), figures
    assert sum(abs(r - 1) > MATCH for r in worst.values()) <= len(common) // 4, figures  # one glitch in 4 allowed


@pytest.mark.parametrize("machine", ["aarch64", "arm64", "riscv64"])
def test_the_controller_refuses_a_machine_whose_stores_may_be_reordered(monkeypatch, machine):
    import platform

    from app.errors import UserError
    from app.servo.controller_process import ControllerProcess

    monkeypatch.setattr(platform, "machine", lambda: machine)
    with pytest.raises(UserError, match=f"this machine is {machine}: .* correct only on x86-64"):
        ControllerProcess(sim_cfg()).start()


@pytest.mark.parametrize("fault", ["dies", "hangs", "Ctrl-C"])
def test_a_start_that_fails_ends_its_child_and_frees_the_pipe_the_pidfd_and_the_block(monkeypatch, fault):
    """The child is replaced (pickled by reference, it runs in the forked process) by one that raises at once, or
    one that never says it is ready: the start raises its error in one line, or the Ctrl-C that interrupted it,
    and leaves no process, no open descriptor and no shared-memory block behind."""
    import threading

    from app.servo import controller_process as cp
    from tests.runtime import controller_faults

    stand_in = controller_faults.dies_before_ready if fault == "dies" else controller_faults.never_ready
    monkeypatch.setattr(cp, "controller_main", stand_in)
    monkeypatch.setattr(cp, "READY_TIMEOUT_S", 2.0 if fault == "hangs" else 30.0)
    watched = []

    class RecordedExitWatch(cp.ExitWatch):
        def __init__(self, pid):
            super().__init__(pid)
            watched.append((pid, self._pidfd))

    monkeypatch.setattr(cp, "ExitWatch", RecordedExitWatch)
    arm = cp.ControllerProcess(sim_cfg())
    if fault == "Ctrl-C":
        # SIGINT to the main thread, blocked in the wait for "ready", as a Ctrl-C at the terminal comes, and handled
        # as the CLI handles it: a suite started as a shell's background job inherits SIGINT ignored
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        try:
            threading.Timer(2.0, signal.pthread_kill, args=(threading.main_thread().ident, signal.SIGINT)).start()
            with pytest.raises(KeyboardInterrupt):
                arm.start()
        finally:
            signal.signal(signal.SIGINT, previous)
    else:
        expected = "exited before it was ready" if fault == "dies" else "did not start within 2.0 s"
        with pytest.raises(cp.ControllerDied, match=expected):
            arm.start()
    ((pid, pidfd),) = watched
    deadline = time.monotonic() + 5.0
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:  # reaped by the fork server
        time.sleep(0.01)
    assert not Path(f"/proc/{pid}").exists(), f"the controller process {pid} outlived its failed start"
    assert arm._conn.closed and not arm.exchange_open
    assert not Path(f"/dev/shm/{arm.ex.name.lstrip('/')}").exists()
    fd = Path(f"/proc/self/fd/{pidfd}")
    assert not (fd.exists() and os.readlink(fd) == "anon_inode:[pidfd]"), "the pidfd was left open"
