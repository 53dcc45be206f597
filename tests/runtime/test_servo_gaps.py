"""Gaps in the servo loop (a stall, a stopped process, a suspend), judged on the wire: a short one goes on from
the arm's measured state, never along the plan it left; one longer than ``controller.max_gap_s`` is a Stop() where
the arm is."""

import os
import signal
import time

import numpy as np
import pytest

from app.benches.faults import FAULTS, _servoj_targets, _sweep_engine
from app.config import CONFIG_DIR, load_config
from app.control.motion import MotionController
from app.control.safety import SafetyLimits
from app.servo.loop import Fault, ServoLoop
from tests.runtime.test_episode_e2e import run_episode, sim_cfg

JOINT_SWEEP = {  # the bench's sweep of joint 1 at 80 % of what the limits allow, back and forth every chunk
    "policy.action_representation": "joint_chunk_relative",
    "policy.features.action_layout": "{translation: [], rotation: [], joints: [0, 1, 2, 3, 4, 5], gripper: [6]}",
}
STREAMING_BEFORE = 60  # ServoJ the mock received before the stall: ~0.5 s into the sweep
MEASURED_WINDOW_NS = 24_000_000  # the feedback the loop re-bases on is up to the staleness limit old: 3 packets


def stop_and_continue(pause_s):
    """A fault hook: SIGSTOP the controller process mid-sweep, SIGCONT it ``pause_s`` later."""

    def fault(world, hw, runner):
        deadline = time.monotonic() + 30
        while len(world.mock.call("arrivals", "servoj")) < STREAMING_BEFORE and time.monotonic() < deadline:
            time.sleep(0.01)  # mid-sweep: half a second into the stream
        fault.session = hw.arm._session  # its executed actions, as the controller started them
        fault.stopped_ns = time.monotonic_ns()
        os.kill(hw.arm.pid, signal.SIGSTOP)
        time.sleep(pause_s)
        os.kill(hw.arm.pid, signal.SIGCONT)
        fault.continued_ns = time.monotonic_ns()

    return fault


def sweep_episode(tmp_path, pause_s, **sets):
    cfg = sim_cfg(**JOINT_SWEEP, **sets)
    engine, _ = _sweep_engine(cfg, next(c for c in FAULTS if c.name == "controller process hangs"))
    fault, wire = stop_and_continue(pause_s), {}

    def received(world):
        mock = world.mock
        wire["servoj"] = _servoj_targets(mock.call("snapshot", 1000)["commands"], mock.call("arrivals", "servoj"))
        wire["motion"] = mock.call("motion", fault.stopped_ns - int(0.2e9))
        wire["stops"] = mock.call("arrivals", "stop", fault.stopped_ns)

    result, _ = run_episode(tmp_path, cfg, seconds=2.5, fault=fault, fault_after_s=0.0, engine=engine,
                            after_hook=received)  # fmt: skip
    return cfg, result, fault, *wire["servoj"], wire["motion"], wire["stops"]


def test_a_short_stall_of_the_controller_process_goes_on_from_the_measured_state(tmp_path):
    """50 ms stopped (under the hung limit): the arm had come to rest on the last ServoJ. The first ServoJ after it
    moves no faster than the arm measured then plus what the acceleration limit adds in a servo period, and the
    actions after it start one action period apart: the plan is re-based, not caught up tick by tick."""
    cfg, result, fault, servoj_ns, targets, motion, _ = sweep_episode(tmp_path, 0.05)
    assert result.stop_reason == "time limit" and not result.faulted, result.stop_reason
    period = cfg.robot.servo_period_s
    after = int(np.searchsorted(servoj_ns, fault.stopped_ns))
    gaps = np.diff(servoj_ns[after - 1 :])
    k = after + int(np.argmax(gaps))  # the first ServoJ after the gap
    assert gaps.max() > 0.04e9 and np.abs(targets[k - 1] - targets[k - 2]).max() > 0.002, "not stopped mid-sweep"
    commanded = np.abs(targets[k] - targets[k - 1]) / period
    times = np.array([m[0] for m in motion])
    recent = (times <= servoj_ns[k]) & (times >= servoj_ns[k] - MEASURED_WINDOW_NS)
    measured = np.abs(np.array([m[2] for m, keep in zip(motion, recent) if keep])).max(axis=0)
    allowed = measured + SafetyLimits.from_config(cfg).max_acceleration_rad_s2 * period + 1e-3
    assert np.all(commanded <= allowed), (np.round(commanded, 3).tolist(), np.round(allowed, 3).tolist())
    starts = np.array([a.start_ns for a in fault.session.executed if a.start_ns > fault.continued_ns][:6])
    action_period_ns = 1e9 / cfg.policy.action_rate_hz
    assert len(starts) >= 3 and np.diff(starts).min() >= action_period_ns - 1.5 * period * 1e9, np.diff(starts) / 1e6


def test_a_stall_longer_than_max_gap_s_stops_the_arm_where_it_is(tmp_path):
    """0.5 s stopped, with the main process told to wait longer for a silent controller than that (as when both
    processes are stopped together, or the machine suspends): the controller's first tick after it sends nothing
    but Stop()."""
    cfg, result, fault, servoj_ns, targets, motion, stops = sweep_episode(
        tmp_path, 0.5, **{"controller.stall_periods": 200}
    )
    assert result.faulted and "servo loop gap" in result.stop_reason, result.stop_reason
    assert "controller.max_gap_s 0.1 s" in result.stop_reason and "Stop() where the arm is" in result.stop_reason
    assert stops and stops[0] >= fault.continued_ns - int(0.01e9)
    assert not np.any(servoj_ns > fault.stopped_ns + int(0.1e9)), "ServoJ streamed after the gap"


def bare_loop(**sets):
    loop = ServoLoop.__new__(ServoLoop)
    loop.cfg = load_config(CONFIG_DIR / "sim.yaml", [f"{k}={v}" for k, v in sets.items()])
    loop._sent_boot_ns, loop._last_packet_ms, loop._stop_in_place = 0, None, False
    return loop


def test_a_suspend_since_the_last_servoj_is_a_gap_that_stops_where_the_arm_is(monkeypatch):
    """CLOCK_BOOTTIME, made up: the machine suspended after a ServoJ, which CLOCK_MONOTONIC does not count."""
    boot_ns = [10**12]
    real = time.clock_gettime_ns
    monkeypatch.setattr(time, "clock_gettime_ns",
                        lambda clock: boot_ns[0] if clock == time.CLOCK_BOOTTIME else real(clock))  # fmt: skip
    loop = bare_loop()
    assert loop._send_gap_ns() == 0  # nothing sent yet
    loop._sent_boot_ns = boot_ns[0]
    boot_ns[0] += 60_000_000  # a short gap: re-based, not a fault
    assert loop._send_gap_ns() == 60_000_000 and not loop._stop_in_place
    boot_ns[0] += 30 * 10**9  # the lid closed for 30 s
    with pytest.raises(Fault, match=r"servo loop gap: 30060.0 ms without a ServoJ"):
        loop._send_gap_ns()
    assert loop._stop_in_place


def test_a_gap_the_feedback_packets_clock_saw_stops_where_the_arm_is():
    class Packet:
        def __init__(self, ms):
            self.timestamp_ms = ms

    class Arm:
        class feedback:
            stale_after_s = 0.024

    loop = bare_loop()
    loop.arm = Arm()
    for ms in (1000, 1008, 1100):  # a 92 ms step is within the limit plus the packets' own age
        loop._check_packet_clock(Packet(ms))
    assert not loop._stop_in_place
    with pytest.raises(Fault, match="the feedback packets' clock moved 400 ms"):
        loop._check_packet_clock(Packet(1500))
    assert loop._stop_in_place


def test_after_a_gap_the_streamer_goes_on_from_the_command_sent_at_the_measured_speed():
    """The streamer itself: re-based mid-segment from rest at the last command, its next step starts from rest
    (jerk-limited) and its segment still ends on its target, in the time the segment had left."""
    cfg = load_config(CONFIG_DIR / "sim.yaml", [f"{k}={v}" for k, v in JOINT_SWEEP.items()])
    motion = MotionController(cfg)
    streamer = motion.streamer
    home = np.asarray(cfg.robot.home_joints_rad, dtype=float)
    motion.reset(home)
    target = home + [0.05, 0, 0, 0, 0, 0]
    streamer.set_target(target, None, False, 0.05)
    sent = [motion.tick() for _ in range(3)]
    motion.tick()  # computed for the tick that does not come
    motion.rebase(sent[-1], np.zeros(6))
    first = motion.tick()
    jerk = SafetyLimits.from_config(cfg).max_jerk_rad_s3[0]
    assert abs(first[0] - sent[-1][0]) <= jerk * cfg.robot.servo_period_s**3 / 6 + 1e-12
    for _ in range(200):
        last = motion.tick()
        if streamer.at_rest:
            break
    assert streamer.at_rest and np.allclose(last, target, atol=1e-6)


def test_a_measured_speed_above_the_tool_speed_planning_limit_is_not_taken_over():
    """The arm measured faster than the planning limit allows at the tool (a servo that overshot): the stream goes
    on at that limit, not above it, so the checker is never what ends the episode."""
    cfg = load_config(CONFIG_DIR / "sim.yaml", [f"{k}={v}" for k, v in JOINT_SWEEP.items()])
    motion = MotionController(cfg)
    streamer, kin = motion.streamer, motion.kinematics
    home = np.asarray(cfg.robot.home_joints_rad, dtype=float)
    motion.reset(home)
    radius = float(np.hypot(*kin.fk(home).translation[:2]))
    too_fast = np.array([2.0 * streamer.max_tool_speed_m_s / radius, 0, 0, 0, 0, 0])
    motion.rebase(home, too_fast)
    dt = cfg.robot.servo_period_s
    tool_speed = np.linalg.norm(kin.fk(home + streamer.velocity * dt).translation - kin.fk(home).translation) / dt
    assert tool_speed <= streamer.max_tool_speed_m_s * (1 + 1e-9) and streamer.velocity[0] > 0
