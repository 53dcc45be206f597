"""End-to-end episodes on the mock (controller in a child process) through sockets and threads."""

import os
import signal
import subprocess
import threading
import time

import numpy as np
import pytest

from app.benches.faults import child_processes
from app.benches.mock_episode import mock_episodes
from app.benches.sleeping_engine import SleepingEngine, SleepingStandIn
from app.config import CONFIG_DIR, load_config
from app.runtime import episode as episode_module
from app.runtime.episode import EpisodeRunner, connect_hardware
from app.runtime.session import SimWorld, build_engine

FAST = (0.03, 0.005)  # T_VLM, T_D of the sleeping stand-in: quick episodes
RERUN = str(__import__("pathlib").Path(__import__("sys").executable).parent / "rerun")


def sim_cfg(**sets):
    overrides = [
        "safety.inference_stall_s=1.0",
        "safety.camera_stale_s=1.0",
        "safety.feedback_stale_s=0.3",
        "controller.stall_periods=10",  # 80 ms: headroom for a loaded 2-core machine; the default is 2
        "controller.max_consecutive_overruns=25",  # the same headroom; the overrun tests set their own limit
        "uad.num_urgent=2",
        *[f"{k}={v}" for k, v in sets.items()],
    ]
    return load_config(CONFIG_DIR / "sim.yaml", overrides)


def run_episode(tmp_path, cfg, seconds=2.0, fault=None, fault_after_s=0.8, engine=None, world_hook=None,
                after_hook=None):  # fmt: skip
    """One episode on a fresh simulated world; ``world_hook(world)`` runs before it, ``after_hook(world)`` after it
    while the mock still runs (what it received)."""
    with SimWorld(cfg) as world:
        if world_hook:
            world_hook(world)
        run_cfg = world.config()
        if engine is None:
            engine, params = build_engine(run_cfg, None, SleepingStandIn(*FAST))
        else:
            params = {"mode": run_cfg.uad.mode}
        hw = connect_hardware(run_cfg, SimWorld.synthetic_factory)
        runner = EpisodeRunner(run_cfg, engine, hw, "press the button", tmp_path, params)
        if fault is not None:
            timer = threading.Timer(fault_after_s, fault, args=(world, hw, runner))
            timer.start()
        try:
            result = runner.run(seconds)
        finally:
            engine.close()
            hw.close()
        snapshot = world.mock.call("snapshot", 1000)
        if after_hook:
            after_hook(world)
    # The app never commands what the arm cannot do: no overspeed alarm from the mock, whatever the fault.
    assert snapshot["overspeed_alarms"] == 0, world_alarms(snapshot)
    return result, snapshot


def world_alarms(snapshot) -> str:
    return f"the mock raised {snapshot['overspeed_alarms']} overspeed alarms"


def assert_stopped(result, snapshot, reason_part, at_rest=True, measured=True):
    """``measured``: the app could confirm rest from the feedback (not when the feedback is what failed)."""
    assert reason_part.lower() in result.stop_reason.lower(), result.stop_reason
    assert result.faulted
    if at_rest:
        assert result.stopped_at_rest or not measured
        assert "Stop()" in snapshot["commands"]
        assert snapshot["speed_rad_s"] < 1e-6


def verify_recording(path):
    proc = subprocess.run([RERUN, "rrd", "verify", path], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("mode", ["uad", "vanilla", "n1", "rtc"])
def test_episode_in_each_mode_ends_at_rest_with_a_readable_recording(tmp_path, mode):
    result, snapshot = run_episode(tmp_path, sim_cfg(**{"uad.mode": mode}), seconds=2.0)
    assert result.stop_reason == "time limit" and not result.faulted and result.stopped_at_rest
    assert result.chunks >= 2 and result.executed_actions >= 10
    assert snapshot["speed_rad_s"] < 1e-6 and "Stop()" in snapshot["commands"]
    assert any(c.startswith("ServoJ(") for c in snapshot["commands"])
    assert result.aal_ms > 0 and result.dbl_ms > 0
    verify_recording(result.recording)
    assert (tmp_path / f"episode-{result.episode_id}.json").exists()


def test_the_fork_server_ending_mid_episode_is_not_the_controller_ending(tmp_path):
    """The controller process is forked from a server, whose pipe to the main process also carries the
    controller's exit status; the server killed mid-episode leaves the controller streaming to the time limit."""

    def kill_fork_server(world, hw, runner):
        (server,) = [pid for pid, cmdline in child_processes(os.getpid()) if b"multiprocessing.forkserver" in cmdline]
        os.kill(server, signal.SIGKILL)

    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=2.0, fault=kill_fork_server)
    assert result.stop_reason == "time limit" and not result.faulted and result.stopped_at_rest, result.stop_reason
    # and the next episode's controller comes from a fork server started again
    result, _ = run_episode(tmp_path, sim_cfg(), seconds=1.0)
    assert result.stop_reason == "time limit" and not result.faulted, result.stop_reason


def test_uad_with_the_tiny_network(tmp_path):
    from app.policy.loading import load_policy
    from app.policy.tiny import make_tiny_policy

    ckpt = make_tiny_policy(tmp_path / "tiny", load_config(CONFIG_DIR / "sim.yaml"))
    cfg = sim_cfg(**{"policy.checkpoint_dir": str(ckpt), "policy.tokenizer_dir": str(ckpt / "tokenizer")})
    loaded = load_policy(cfg.policy)
    with mock_episodes(cfg, tmp_path, loaded) as episodes:
        result = episodes.run(2.0)
    assert result.stop_reason == "time limit" and result.stopped_at_rest and result.chunks >= 2
    verify_recording(result.recording)


MOCK_FAULTS = {
    "stale feedback": (lambda w, hw, r: w.mock.call("stall_feedback", True), "no valid feedback for"),
    "robot error": (lambda w, hw, r: w.mock.call("enter_error", 22), "robot error"),
    "collision": (lambda w, hw, r: w.mock.call("enter_collision"), "collision"),
    "e-stop": (lambda w, hw, r: w.mock.call("press_estop", True), "emergency stop"),
    "queue full": (lambda w, hw, r: w.mock.call("set_queue_full", True), "QueueFullError"),
    "queue lag": (lambda w, hw, r: w.mock.call("set_queue_lag", True), "queue"),
    "camera stalled": (lambda w, hw, r: setattr(hw.cameras["front"].camera, "stalled", True), "camera front"),
    "gripper silent": (lambda w, hw, r: setattr(hw.simulated_gripper, "silent", True), "gripper"),
    "operator stop": (lambda w, hw, r: r.request_stop("operator stop (Ctrl-C)"), "operator"),
}


@pytest.mark.parametrize("name", list(MOCK_FAULTS))
def test_each_watchdog_fires_and_stops_the_arm(tmp_path, name):
    fault, reason = MOCK_FAULTS[name]
    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=6.0, fault=fault)
    if name == "operator stop":
        assert "operator" in result.stop_reason and result.stopped_at_rest and "Stop()" in snapshot["commands"]
        return
    # the robot refuses commands in these states, so the stop can only be delivered as far as it accepts
    at_rest = name not in ("robot error", "collision", "e-stop", "queue full", "queue lag")
    assert_stopped(result, snapshot, reason, at_rest=at_rest, measured=name != "stale feedback")
    assert result.duration_s < 5.0
    verify_recording(result.recording)


def test_dropped_dashboard_is_reported_and_reconnected_only_to_send_stop(tmp_path):
    # The gripper's status allowance raised (sim: 0.5 s): this test is about the dashboard, and a fresh clone's run
    # once ended it on "no status PDO for 0.52 s" from the in-process gripper before the drop was reported.
    cfg = sim_cfg(**{"gripper.reply_timeout_s": 2.0})
    result, snapshot = run_episode(tmp_path, cfg, seconds=6.0, fault=lambda w, hw, r: w.mock.call("drop_dashboard"))
    assert "connection lost" in result.stop_reason and result.faulted and result.duration_s < 5.0
    assert "Stop() not delivered" not in result.stop_reason
    assert snapshot["commands"][-1] == "Stop()"  # the one command sent on the new connection


class FailingEngine(SleepingEngine):
    """Fails (or stalls) from its third chunk on."""

    def __init__(self, cfg, settings, stall=False):
        super().__init__(cfg, settings, *FAST)
        self.stall = stall

    def _chunk(self, chunk_id):
        if chunk_id >= 2:
            if self.stall:
                time.sleep(30)
            raise RuntimeError("CUDA error: an illegal memory access")
        return super()._chunk(chunk_id)

    def _run(self):
        while (handle := self._jobs.get()) is not None:
            try:
                handle.times.prefix_done_ns = time.monotonic_ns()
                chunk = self._chunk(handle.chunk_id)
                handle.times.urgent_release_ns = handle.times.tail_release_ns = time.monotonic_ns()
                handle.model_actions = chunk
                handle._release_all(chunk)
            except RuntimeError as exc:
                handle._fail(exc)


@pytest.mark.parametrize("stall", [False, True])
def test_failing_or_stalled_inference_stops_the_arm(tmp_path, stall):
    from app.policy.engine import EngineSettings

    cfg = sim_cfg(**{"uad.mode": "vanilla"})
    engine = FailingEngine(cfg, EngineSettings.from_config(cfg), stall=stall)
    result, snapshot = run_episode(tmp_path, cfg, seconds=6.0, engine=engine)
    assert_stopped(result, snapshot, "stalled" if stall else "illegal memory access")


def test_ik_failure_and_safety_violation_stop_the_arm(tmp_path, monkeypatch):
    huge = lambda self, chunk_id: np.tile([1.5, 0, 0, 0, 0, 0, 0.5], (self.cfg.policy.chunk_size, 1))  # noqa: E731
    monkeypatch.setattr(SleepingEngine, "_chunk", huge)
    everywhere = {"safety.workspace_box_m": "[[-3, -3, -3], [3, 3, 3]]"}  # out of reach, not out of the box
    result, snapshot = run_episode(tmp_path, sim_cfg(**everywhere), seconds=4.0)
    assert_stopped(result, snapshot, "IKError")

    monkeypatch.undo()
    kin = __import__("app.control.kinematics", fromlist=["Nova2Kinematics"]).Nova2Kinematics()
    home = kin.fk(np.array(load_config(CONFIG_DIR / "sim.yaml").robot.home_joints_rad)).translation
    box = [
        [float(v) for v in home - 0.004],
        [float(v) for v in home + 0.004],
    ]  # SleepingEngine moves 1 mm per action: leaves it soon
    result, snapshot = run_episode(tmp_path, sim_cfg(**{"safety.workspace_box_m": str(box)}), seconds=4.0)
    # Refused when the chunk whose targets leave the box arrives, before any of them executes: at rest inside.
    assert_stopped(result, snapshot, "outside the workspace box: refused before it executes")
    rest = kin.fk(np.array(snapshot["q"])).translation
    assert np.all(rest >= np.array(box[0])) and np.all(rest <= np.array(box[1])), rest


def test_full_disk_stops_the_episode(tmp_path, monkeypatch):
    real = episode_module.shutil.disk_usage
    full_at = time.monotonic() + 1.5

    def disk_usage(path):  # the disk fills up after a while
        usage = real(path)
        return usage if time.monotonic() < full_at else type(usage)(usage.total, usage.total - 1, 1)

    monkeypatch.setattr(episode_module.shutil, "disk_usage", disk_usage)
    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=6.0)
    assert_stopped(result, snapshot, "disk")


def test_recording_readable_after_a_crash_of_the_episode_loop(tmp_path, monkeypatch):
    real = episode_module.build_observation
    calls = {"n": 0}

    def crashing(*args):
        calls["n"] += 1
        if calls["n"] == 3:
            raise ZeroDivisionError("a bug in the conductor")
        return real(*args)

    monkeypatch.setattr(episode_module, "build_observation", crashing)
    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=6.0)
    assert_stopped(result, snapshot, "internal error ZeroDivisionError")
    verify_recording(result.recording)


class SidewaysEngine(SleepingEngine):
    """Chunks that move the tool sideways (base y) at ``pace_m_s``, reversing chunk by chunk: from rest after
    each inference wait in vanilla, through a reversal at each chunk's start in every mode. A chunk whose
    observation saw the tool more than half a chunk's travel from the episode's starting y heads back: at a pace
    the arm cannot catch up with, a chunk that starts from the measured pose may only slow the arm down, and
    alternation alone walked the tool out of reach (an IKError on a loaded machine)."""

    pace_m_s = 0.1

    def __init__(self, cfg, settings):
        super().__init__(cfg, settings, *FAST)
        self._start_y = None
        self._heading = {}  # chunk id -> +1 or -1 (base y)

    def start_chunk(self, observation, *args, **kwargs):
        y = float(observation["observation.state"][1])  # tool_position comes first in the state
        self._start_y = y if self._start_y is None else self._start_y
        p = self.cfg.policy
        half_chunk_m = self.pace_m_s * p.executed_actions / p.action_rate_hz / 2
        alternate = 1.0 if self._next_id % 2 == 0 else -1.0
        offset = y - self._start_y
        self._heading[self._next_id] = -float(np.sign(offset)) if abs(offset) > half_chunk_m else alternate
        return super().start_chunk(observation, *args, **kwargs)

    def _chunk(self, chunk_id):
        p = self.cfg.policy
        actions = np.zeros((p.chunk_size, p.features.action_dim))
        sign = self._heading[chunk_id]
        steps = np.arange(1, p.chunk_size + 1)
        actions[:, p.features.action_layout.translation[1]] = sign * self.pace_m_s / p.action_rate_hz * steps
        actions[:, list(p.features.action_layout.gripper)] = 0.5
        return actions


def servoj_tool_speeds(cfg, commands) -> np.ndarray:
    """The tool speed each ServoJ the mock received implies from the one before it (FK here, over its t)."""
    from app.control.kinematics import Nova2Kinematics

    kin = Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad)
    servoj = [c for c in commands if c.startswith("ServoJ(")]
    joints = np.radians([[float(v) for v in c[len("ServoJ("):].split(",")[:6]] for c in servoj])
    tool = np.array([kin.fk(q).translation for q in joints])
    return np.linalg.norm(np.diff(tool, axis=0), axis=1) / cfg.robot.servo_period_s


@pytest.mark.parametrize("scale, pace", [(0.25, 0.10), (1.0, 0.45)], ids=["scale 0.25, 0.10 m per s",
                                                                          "scale 1.0, 0.45 m per s"])  # fmt: skip
@pytest.mark.parametrize("mode", ["vanilla", "n1", "rtc", "uad"])
def test_a_steady_sideways_pace_below_the_tool_speed_limit_is_planned_within_it(tmp_path, monkeypatch, mode, scale,
                                                                                  pace):  # fmt: skip
    from app.policy.engine import EngineSettings

    cfg = sim_cfg(**{"uad.mode": mode, "safety.speed_scale": scale})
    monkeypatch.setattr(SidewaysEngine, "pace_m_s", pace)
    engine = SidewaysEngine(cfg, EngineSettings.from_config(cfg))
    result, snapshot = run_episode(tmp_path, cfg, seconds=2.0, engine=engine)
    assert result.stop_reason == "time limit" and not result.faulted, result.stop_reason
    speeds = servoj_tool_speeds(cfg, snapshot["commands"])
    assert len(speeds) > 100
    limit = cfg.safety.max_tool_speed_m_s * scale
    # Every segment is planned at or below the planning margin of the limit, in every mode: also in RTC, whose next
    # chunk takes over mid-motion with the pace reversed (its hand-over re-plans above the margin are refused, the plan
    # being followed kept). Before that, beside a busy core, 14 of 20 RTC runs followed 1 to 3 plans above the margin,
    # up to 0.933 of the limit. 1e-3: ServoJ's joint values are rounded on the wire.
    figures = result.controller
    assert figures["over_margin_plans"] == 0, (figures, result.chunks)
    assert speeds.max() <= cfg.safety.tool_speed_planning_margin * limit * (1 + 1e-3), (speeds.max() / limit, figures)
