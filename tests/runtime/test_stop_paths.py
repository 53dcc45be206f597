"""Stop paths judged on the wire (issue: every stop path controlled): what the mock received is the truth."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from app.config import CONFIG_DIR
from app.control.streamer import ServoStreamer
from drivers.dobot import protocol as p
from drivers.dobot.arm import NovaArm
from drivers.dobot.dashboard import ReplyTimeoutError
from drivers.mock.controller import MockController, MockSettings
from drivers.mock.process import MockProcess
from tests.drivers.conftest import robot_cfg
from tests.headroom import TIMING_HEADROOM_ARGS
from tests.runtime.test_episode_e2e import assert_stopped, run_episode, sim_cfg

NOVA_UAD = str(Path(sys.executable).parent / "nova-uad")
RERUN = str(Path(sys.executable).parent / "rerun")
HOME = np.array([0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, 0.0])


@pytest.fixture
def controller():
    with MockController(MockSettings()) as m:
        yield m


# ---------------------------------------------------------------- replies matched to their command


def test_an_unsolicited_or_duplicated_reply_does_not_shift_later_replies(controller):
    arm = NovaArm(robot_cfg(controller), stale_after_s=0.3)
    arm.connect()
    try:
        controller.send_unsolicited_reply("0,{},GetErrorID();")
        time.sleep(0.05)
        assert arm.robot_mode() == p.MODE_DISABLED  # not the GetErrorID line
        controller.duplicate_replies(1)
        assert arm.robot_mode() == p.MODE_DISABLED
        assert np.allclose(arm.get_angle(), HOME, atol=1e-4)  # not the duplicated RobotMode reply
        assert arm.dashboard.skipped_replies == 2
    finally:
        arm.close()


def test_a_duplicated_servoj_reply_is_skipped_by_its_queue_id(controller):
    arm = NovaArm(robot_cfg(controller), stale_after_s=0.3)
    arm.connect()
    try:
        arm.enable()
        first = arm.servo_j(HOME, 0.008, 50, 500)
        controller.duplicate_replies(1)
        ids = [arm.servo_j(HOME, 0.008, 50, 500) for _ in range(3)]  # the same command text each time
        assert ids == [first + 1, first + 2, first + 3]  # each its own reply, not the one before it
        assert arm.dashboard.skipped_replies == 1
    finally:
        arm.close()


# ---------------------------------------------------------------- a slow controller


def test_a_slow_servoj_reply_is_a_fault_within_its_deadline_and_stop_still_arrives(controller):
    arm = NovaArm(robot_cfg(controller, servoj_reply_timeout_s=0.032), stale_after_s=0.3)
    arm.connect()
    try:
        arm.enable()
        controller.delay_replies(0.3)
        start = time.monotonic()
        with pytest.raises(ReplyTimeoutError):
            arm.servo_j(HOME, 0.008, 50, 500)
        assert time.monotonic() - start < 0.2  # a few servo periods, not the 1 s dashboard timeout
        controller.delay_replies(0.0)
        before = time.monotonic_ns()
        arm.stop_reconnecting()  # the timed-out link was closed: reconnect once to deliver Stop()
        assert len(controller.arrivals("stop", before)) == 1
    finally:
        arm.close()


def test_after_one_slow_servoj_reply_the_next_command_still_goes_out_on_the_same_link(controller):
    """The controlled stop that follows a late reply brakes along its plan: its first ServoJ is sent and answered
    on the link the late reply came on (that reply is skipped); a reply that does not come closes the link, and
    nothing more is queued behind it."""
    arm = NovaArm(robot_cfg(controller, servoj_reply_timeout_s=0.032), stale_after_s=0.3)
    arm.connect()
    try:
        arm.enable()
        first = arm.servo_j(HOME, 0.008, 50, 500)
        controller.delay_replies(0.1)
        with pytest.raises(ReplyTimeoutError):
            arm.servo_j(HOME, 0.008, 50, 500)
        controller.delay_replies(0.0)
        before = time.monotonic_ns()
        assert arm.motion.settle(0.2)  # what the controlled stop does first: the late reply came
        assert arm.servo_j(HOME, 0.008, 50, 500) == first + 2  # its own reply, not the late one
        assert len(controller.arrivals("servoj", before)) == 1 and arm.dashboard.connected
        controller.delay_replies(0.3)
        with pytest.raises(ReplyTimeoutError):
            arm.servo_j(HOME, 0.008, 50, 500)
        before = time.monotonic_ns()
        assert not arm.motion.settle(0.05) and not arm.dashboard.connected  # it did not come: nothing queued
        assert not controller.arrivals("servoj", before)
    finally:
        controller.delay_replies(0.0)
        arm.close()


@pytest.mark.parametrize("delay_s", [0.4, 2.0])
def test_slow_replies_during_an_episode_end_in_a_delivered_stop(tmp_path, delay_s):
    cfg = sim_cfg(**{"robot.servoj_reply_timeout_s": 0.1})
    result, snapshot = run_episode(tmp_path, cfg, seconds=8.0,
                                   fault=lambda w, hw, r: w.mock.call("delay_replies", delay_s))  # fmt: skip
    assert result.faulted and "ReplyTimeoutError" in result.stop_reason, result.stop_reason
    assert "Stop() not delivered" not in result.stop_reason
    assert "Stop()" in snapshot["commands"] and result.duration_s < 7.0


# ---------------------------------------------------------------- what the controller says


CONTROLLER_FAULTS = {
    "protective stop": (lambda w, hw, r: w.mock.call("set_protective_stop", True), "protective stop"),
    "drag button": (lambda w, hw, r: w.mock.call("set_button", "drag", True), "BACKDRIVE"),
    "tracking error": (lambda w, hw, r: w.mock.call("set_joints", list(HOME + 0.3)), "tracking error"),
    "enabled, not running": (lambda w, hw, r: w.mock.call("set_not_running", True), "queue"),
}


@pytest.mark.parametrize("name", list(CONTROLLER_FAULTS))
def test_mode_protective_stop_and_tracking_error_stop_the_episode(tmp_path, name):
    fault, reason = CONTROLLER_FAULTS[name]
    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=6.0, fault=fault)
    assert reason.lower() in result.stop_reason.lower(), result.stop_reason
    assert result.faulted and result.duration_s < 5.0
    assert "Stop()" in snapshot["commands"]
    if name == "tracking error":  # pushed 0.3 rad off its command: Stop() where it is, not dragged back along the plan
        assert np.abs(np.asarray(snapshot["q"]) - (HOME + 0.3)).max() < 0.03, snapshot["q"]


def test_a_stalled_feedback_is_not_reported_as_at_rest(tmp_path):
    # The command generator is at rest after braking, but with no feedback nothing says the arm is.
    result, snapshot = run_episode(tmp_path, sim_cfg(), seconds=6.0,
                                   fault=lambda w, hw, r: w.mock.call("stall_feedback", True))  # fmt: skip
    assert_stopped(result, snapshot, "no valid feedback", measured=False)
    assert not result.stopped_at_rest


# ---------------------------------------------------------------- braking always ends in Stop()


class _BadReplyArm:
    """A NovaArm whose ServoJ fails with an unexpected error once braking has started."""

    def __init__(self, arm):
        self._arm, self.braking = arm, False

    def __getattr__(self, name):
        return getattr(self._arm, name)

    def servo_j(self, *args):
        if self.braking:
            raise p.ProtocolError("malformed reply '0,{'")
        return self._arm.servo_j(*args)


@contextlib.contextmanager
def enabled_arm(controller):
    """A NovaArm connected to ``controller`` and enabled (the mock reports it within 2 s); closed afterwards."""
    arm = NovaArm(robot_cfg(controller), stale_after_s=0.3)
    arm.connect()
    arm.enable()
    try:
        deadline = time.monotonic() + 2.0
        while not arm.state().enabled and time.monotonic() < deadline:
            time.sleep(0.01)
        yield arm
    finally:
        arm.close()


def test_an_unexpected_error_while_braking_still_ends_in_stop_and_finished(controller):
    from app.control.motion import MotionController
    from app.servo.loop import ServoLoop

    cfg = sim_cfg()
    with enabled_arm(controller) as arm:
        wrapped = _BadReplyArm(arm)
        loop = ServoLoop(cfg, wrapped, MotionController(cfg))
        threading.Thread(target=loop.run, daemon=True).start()
        time.sleep(0.2)
        wrapped.braking = True
        loop.request_stop("operator stop")
        assert loop.finished.wait(5.0)
        assert "braking ended early: ProtocolError" in loop.stop_reason
        assert controller.commands_received[-1] == "Stop()"


@pytest.mark.parametrize("age_s", [0.0, 1.5])
def test_a_chunk_whose_observation_is_too_old_is_refused_before_its_first_action(controller, age_s):
    from app.benches.control import CirclePath, ReleasedChunk
    from app.control.motion import MotionController
    from app.servo.loop import ServoLoop

    cfg = sim_cfg()
    with enabled_arm(controller) as arm:
        loop = ServoLoop(cfg, arm, MotionController(cfg))
        threading.Thread(target=loop.run, daemon=True).start()
        path = CirclePath(cfg)
        actions = np.array([path.action(k) for k in range(cfg.policy.chunk_size)])
        loop.offer_chunk(ReleasedChunk(1, actions, 2), arm.state().q_rad, time.monotonic_ns() - int(age_s * 1e9))
        time.sleep(0.3)
        loop.request_stop("test over")
        assert loop.finished.wait(5.0)
    if age_s:
        assert loop.faulted and "chunk 1: its observation is 1.5" in loop.stop_reason, loop.stop_reason
        assert "controller.max_chunk_age_s 1.0 s" in loop.stop_reason and not loop.executed
    else:
        assert not loop.faulted and len(loop.executed) >= 3, loop.stop_reason
    assert controller.commands_received[-1] == "Stop()"


def test_a_target_the_streamer_cannot_plan_is_refused_not_executed():
    lower, upper = np.full(6, -1.0), np.full(6, 1.0)
    s = ServoStreamer(lower, upper, np.full(6, 1.57), np.full(6, 4.0), np.full(6, 40.0), 0.008, 0.05)
    s.reset(np.full(6, 0.9))
    for _ in range(5):  # moving fast towards the upper limit
        s.set_target(np.full(6, 1.0), np.full(6, 1.0))
        s.step()
    s._inp.current_velocity = np.full(6, 1.5)  # faster than it can brake before the limit
    assert not s.set_target(np.full(6, 1.0))
    assert s.rejected_targets >= 1


# ---------------------------------------------------------------- signals to the main process


def episode_process(mock_process, tmp_path, seconds=30, sigint_ignored=False, own_group=False):
    """``sigint_ignored``: started as a shell's background job is, with SIGINT ignored (inherited through exec).
    ``own_group``: in a process group of its own, as a shell's job is; its parent (this test) is in another group
    of the same session, so the group is never orphaned, where the kernel would discard SIGTSTP (as it does for
    the test's own group once whatever started the suite has exited)."""
    ignore = [sys.executable, "-c", "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
              "os.execv(sys.argv[1], sys.argv[1:])"] if sigint_ignored else []  # fmt: skip
    args = [*ignore, NOVA_UAD, "episode", "--config", str(CONFIG_DIR / "sim.yaml"), "--sleeping-policy", "--seconds",
            str(seconds), "--runs-dir", str(tmp_path), "--set", f"robot.dashboard_port={mock_process.dashboard_port}",
            "--set", f"robot.feedback_port={mock_process.feedback_port}", "--set", "uad.num_urgent=2",
            "--set", "safety.feedback_stale_s=0.3", "--set", "safety.camera_stale_s=1.0",
            "--set", "controller.stall_periods=10", *TIMING_HEADROOM_ARGS]  # fmt: skip
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            process_group=0 if own_group else None)  # fmt: skip


def wait_streaming(mock_process, proc, servoj=150):
    deadline = time.monotonic() + 90
    while len(mock_process.call("arrivals", "servoj")) < servoj:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the episode never started streaming"
        time.sleep(0.1)


@pytest.mark.parametrize(("sig", "to_group"), [(signal.SIGTERM, False), (signal.SIGHUP, False), (signal.SIGINT, False),
                                              (signal.SIGHUP, True)],
                         ids=["SIGTERM", "SIGHUP", "SIGINT", "SIGHUP to the group"])  # fmt: skip
def test_a_signal_to_the_main_process_ends_in_a_controlled_stop_with_the_record_kept(tmp_path, sig, to_group):
    """``to_group``: as a closed terminal sends it, to every process of the job: the main process, the controller
    process and the fork server it was forked from, which dies of it; the controller still brakes the arm while
    streaming and sends Stop(), and the main process does not take the fork server's end for the controller's."""
    with MockProcess(MockSettings()) as mock_process:
        # SIGINT: as from a background job, which inherits it ignored; a SIGINT to the app must still stop the arm
        proc = episode_process(mock_process, tmp_path, sigint_ignored=sig == signal.SIGINT, own_group=to_group)
        try:
            wait_streaming(mock_process, proc)
            sent_ns = time.monotonic_ns()
            if to_group:
                os.killpg(proc.pid, sig)
            else:
                proc.send_signal(sig)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        stops = mock_process.call("arrivals", "stop", sent_ns)
        servoj_after = mock_process.call("arrivals", "servoj", sent_ns)
        snapshot = mock_process.call("snapshot", 5)
    assert len(stops) >= 1 and all(t <= stops[0] for t in servoj_after)
    assert len(servoj_after) >= 2  # braked while streaming, not an abrupt Stop()
    assert snapshot["speed_rad_s"] < 1e-6 and snapshot["overspeed_alarms"] == 0
    records = list(tmp_path.glob("*/episode-*.json"))
    assert len(records) == 1, (out, err)
    record = json.loads(records[0].read_text())
    assert record["stopped_at_rest"], record["stop_reason"]
    recording = subprocess.run([RERUN, "rrd", "verify", record["recording"]], capture_output=True, timeout=60)
    assert recording.returncode == 0
    if sig == signal.SIGINT:
        assert proc.returncode == 0 and "operator stop (Ctrl-C)" in record["stop_reason"]
    else:  # to the group: "SIGHUP received" or "SIGHUP to the controller process", whichever took it first
        assert proc.returncode == 128 + sig and sig.name in record["stop_reason"], (proc.returncode, err)


def test_ctrl_z_brakes_the_arm_then_suspends_the_app_and_fg_ends_it(tmp_path):
    """Ctrl-Z signals the whole foreground group: the controller process ignores it (frozen, it would leave the arm
    on a stale stream), the main process brings the arm to a controlled stop, keeps the record, then suspends
    itself; continued (`fg`), it exits with 128 + SIGTSTP."""
    with MockProcess(MockSettings()) as mock_process:
        proc = episode_process(mock_process, tmp_path, own_group=True)
        try:
            wait_streaming(mock_process, proc)
            sent_ns = time.monotonic_ns()
            # as the terminal sends it: to the job's whole group (the controller process and its fork server too)
            os.killpg(proc.pid, signal.SIGTSTP)
            deadline = time.monotonic() + 30
            while process_state(proc.pid) != "T":
                assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
                time.sleep(0.05)
            stops = mock_process.call("arrivals", "stop", sent_ns)
            servoj_after = mock_process.call("arrivals", "servoj", sent_ns)
            snapshot = mock_process.call("snapshot", 5)
            os.killpg(proc.pid, signal.SIGCONT)  # `fg` continues the whole group
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert len(stops) >= 1 and all(t <= stops[0] for t in servoj_after) and len(servoj_after) >= 2
    assert snapshot["speed_rad_s"] < 1e-6 and snapshot["overspeed_alarms"] == 0
    assert proc.returncode == 128 + signal.SIGTSTP, (proc.returncode, err)
    (record,) = [json.loads(path.read_text()) for path in tmp_path.glob("*/episode-*.json")]
    assert record["stopped_at_rest"] and "SIGTSTP" in record["stop_reason"]


def process_state(pid: int) -> str:
    return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]


# ---------------------------------------------------------------- silence watched continuously


class _VanishingCamera:
    """A camera at ~100 fps that stops delivering once ``gone`` is set (each read times out)."""

    def __init__(self):
        self.gone = False
        self.last_ns = 0

    def connect(self):
        pass

    def disconnect(self):
        pass

    def async_read(self, timeout_ms=200):
        time.sleep(0.01)
        if self.gone:
            time.sleep(timeout_ms / 1000)
            raise TimeoutError("no frame")
        self.last_ns = time.monotonic_ns()
        return np.zeros((4, 4, 3), dtype=np.uint8)


def test_a_camera_that_vanishes_is_reported_at_its_timeout_not_at_the_next_observation():
    from drivers.cameras.stream import CameraStream, CameraWatchdog

    camera = _VanishingCamera()
    stream = CameraStream("front", camera, stale_after_s=0.3).start()
    fired = []
    watchdog = CameraWatchdog([stream], lambda reason: fired.append((time.monotonic_ns(), reason))).start()
    try:
        time.sleep(0.5)
        assert not fired  # delivering: nothing to report
        camera.gone = True
        deadline = time.monotonic() + 2.0
        while not fired and time.monotonic() < deadline:
            time.sleep(0.005)
    finally:
        watchdog.stop()
        stream.stop()
    assert fired and "camera front: no new frame" in fired[0][1]
    after_last_frame = (fired[0][0] - camera.last_ns) / 1e9
    assert 0.3 <= after_last_frame <= 0.3 + 2 * 0.008, after_last_frame  # the timeout + 2 servo periods


def test_a_camera_that_vanishes_mid_episode_stops_the_arm_at_its_timeout(tmp_path):
    cfg = sim_cfg(**{"safety.camera_stale_s": 0.5})
    streams = []

    def vanish(world, hw, runner):
        streams.append(hw.cameras["front"])
        hw.cameras["front"].camera.stalled = True

    result, snapshot = run_episode(tmp_path, cfg, seconds=6.0, fault=vanish)
    assert_stopped(result, snapshot, "camera front: no new frame")
    # from the last frame (a read already under way when the camera vanished may still deliver one)
    detected_s = (result.controller["stop_started_ns"] - streams[0].last_frame_ns) / 1e9
    assert 0.5 <= detected_s <= 0.5 + 2 * cfg.robot.servo_period_s, detected_s  # was up to a chunk later


def test_a_gripper_that_falls_silent_during_a_set_point_is_reported_at_its_timeout():
    import dataclasses
    import uuid

    from app.config import load_config
    from app.runtime.gripper_worker import GripperWorker
    from drivers.gripper.cia402 import Cia402Gripper
    from drivers.mock.gripper import MockCia402Gripper

    cfg = dataclasses.replace(load_config(CONFIG_DIR / "sim.yaml").gripper, reply_timeout_s=0.3,
                              can_channel=f"test-{uuid.uuid4().hex[:8]}")  # fmt: skip
    with MockCia402Gripper(cfg.can_channel, cfg.node_id, cfg.eds_path()) as node:
        gripper = Cia402Gripper(cfg)
        try:
            gripper.enable()
            worker = GripperWorker(gripper, gripper.status().position).start()
            try:
                time.sleep(0.1)
                node.silent = True
                last_status_ns = gripper.status().received_ns  # the last one before the silence
                time.sleep(0.2)  # still within the timeout: the next set-point waits for its acknowledge
                worker.set_target(0.2)
                deadline = time.monotonic() + 2.0
                while worker.error is None and time.monotonic() < deadline:
                    time.sleep(0.002)
                reported_ns = time.monotonic_ns()
            finally:
                worker.stop()
        finally:
            gripper.close()
    assert worker.error is not None and "no status PDO" in worker.error, worker.error
    silent_s = (reported_ns - last_status_ns) / 1e9
    # the timeout + 2 servo periods from the last status, not the acknowledge wait's own timeout after it began
    assert silent_s <= 0.3 + 2 * 0.008, (silent_s, worker.error)


# ---------------------------------------------------------------- the fault bench's own model


def test_the_allowed_stop_is_the_time_optimal_jerk_limited_one():
    from ruckig import ControlInterface, InputParameter, Ruckig, Trajectory

    from app.benches.faults import stop_distance

    cases = [(1.0, 0.0), (1.0, 3.0), (1.0, -3.0), (0.1, -4.0), (0.2, 2.0), (-1.2, 1.0), (0.0, 0.0), (-0.015, 3.98),
             (0.126, 4.0), (0.0, -2.0)]  # fmt: skip
    for v0, a0 in cases:
        inp = InputParameter(1)
        inp.control_interface = ControlInterface.Velocity
        inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [v0], [a0]
        inp.target_velocity, inp.target_acceleration = [0.0], [0.0]
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.57], [4.0], [40.0]
        trajectory = Trajectory(1)
        Ruckig(1).calculate(inp, trajectory)
        extremum = trajectory.position_extrema[0]
        expected = max(abs(extremum.max), abs(extremum.min))  # either way: a reversal overshoots zero speed
        assert float(stop_distance(v0, a0, 4.0, 40.0)[0]) == pytest.approx(expected, abs=1e-5), (v0, a0)
    # accelerating when the stop begins needs more room than the same speed at zero acceleration
    assert stop_distance(1.0, 3.0, 4.0, 40.0)[0] > stop_distance(1.0, 0.0, 4.0, 40.0)[0]


def test_the_commanded_state_is_ruckig_s_at_the_command_while_the_jerk_acts():
    """The bench brakes from the commanded state it reads off the wire: while the acceleration still ramps (jerk
    limit), it is the acceleration at the command, not a period earlier."""
    from ruckig import InputParameter, Ruckig, Trajectory

    from app.benches.faults import commanded_state

    inp = InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position = [0.5]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [1.57], [4.0], [40.0]
    trajectory = Trajectory(1)
    Ruckig(1).calculate(inp, trajectory)
    period = 0.008
    # as the mock receives them: degrees to four decimals
    targets = np.array([[np.radians(round(np.degrees(trajectory.at_time(i * period)[0][0]), 4))] for i in range(12)])
    for k in (4, 6, 8):  # the acceleration ramps for the first 0.1 s
        _, v, a = commanded_state(targets, k, period)
        _, v_true, a_true = (x[0] for x in trajectory.at_time(k * period))
        assert a[0] == pytest.approx(a_true, abs=0.15), k  # 0.15: the wire's rounding, third-differenced
        assert v[0] == pytest.approx(v_true, abs=2e-3), k


def test_the_readme_fault_table_is_the_generated_one():
    from app.benches.faults import markdown_table

    readme = (Path(__file__).parents[2] / "README.md").read_text()
    assert markdown_table() in readme
