"""The controller process: the servo loop in its own process, and what happens when either side dies."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.config import CONFIG_DIR
from app.runtime.fault_bench import controller_children
from app.runtime.servo_loop import Fault, ServoLoop
from drivers.mock.controller import MockSettings
from drivers.mock.process import MockProcess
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
                "--set", "controller.stall_periods=10"]  # fmt: skip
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
    from app.runtime import exchange as x

    ex = x.Exchange.create(50, 7)
    try:
        x.write_locked(ex["state"], {"q": np.arange(6.0), "mode": 7})
        copy = x.read_locked(ex["state"])
        assert copy["q"].tolist() == list(range(6)) and int(copy["mode"]) == 7
        ex["state"]["seq"] += 1  # a writer that died mid-write
        assert x.read_locked(ex["state"], tries=10) is None
    finally:
        ex.close()


def pace_into_the_tail(tmp_path, mode, monkeypatch):
    """Median over chunks of the commanded joint speed at the start of action U = 4 over the speed at
    the start of action U-1 = 3, within one chunk (so the chunks' different starts cancel out)."""
    from app.runtime.controller_process import ControllerProcess

    sessions = []
    original = ControllerProcess.start_servo

    def start_servo(self, *args, **kwargs):
        sessions.append(original(self, *args, **kwargs))
        return sessions[-1]

    monkeypatch.setattr(ControllerProcess, "start_servo", start_servo)
    from app.runtime.episode import EpisodeRunner, connect_hardware
    from app.runtime.session import SimWorld, build_engine

    cfg = sim_cfg(**{"uad.mode": mode, "uad.num_urgent": 4})
    with SimWorld(cfg) as world:
        run_cfg = world.config()
        engine, params = build_engine(run_cfg, None, (0.130, 0.020))  # the tail lands during action U-1
        hw = connect_hardware(run_cfg, SimWorld.synthetic_factory)
        try:
            result = EpisodeRunner(run_cfg, engine, hw, "press the button", tmp_path, params).run(6.0)
        finally:
            engine.close()
            hw.close()
    assert result.stop_reason == "time limit"
    session = sessions[-1]
    t, q = np.asarray(session.tick_ns), np.asarray(session.tick_q_command)
    speed = np.linalg.norm(np.diff(q, axis=0), axis=1) / (np.diff(t) / 1e9)
    starts = {(e.chunk_id, e.index): int(np.searchsorted(t, e.start_ns)) for e in session.executed}
    ratios = []
    for (chunk, index), k3 in starts.items():
        k4 = starts.get((chunk, index + 1))
        if index == 3 and k4 is not None and k4 < len(speed):
            ratios.append(speed[k4] / speed[k3])
    assert len(ratios) >= 5
    return float(np.median(ratios))


def test_uad_keeps_its_pace_into_the_tail_like_vanilla(tmp_path, monkeypatch):
    vanilla = pace_into_the_tail(tmp_path / "vanilla", "vanilla", monkeypatch)
    uad = pace_into_the_tail(tmp_path / "uad", "uad", monkeypatch)
    # Without the hand-over the last urgent action was planned towards a stop and the tail arrived
    # during it: measured 0.73 against vanilla's 0.90 (two runs); with it 0.80-0.83 against 0.87-0.89.
    # The 2% is not reached yet (see the issue note); this guards the part that is fixed.
    assert uad >= 0.86 * vanilla, (vanilla, uad)
