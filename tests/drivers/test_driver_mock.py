"""The driver against the mock over real loopback sockets."""

import math
import socket
import time

import numpy as np
import pytest

from app.control.kinematics import Nova2Kinematics
from drivers.dobot import protocol as p
from drivers.dobot.arm import NovaArm, QueueLagError, StaleFeedbackError
from drivers.dobot.dashboard import ConnectionLostError, DashboardClient, ReplyTimeoutError
from drivers.dobot.feedback import FeedbackClient
from drivers.mock.controller import MockController, MockSettings
from tests.drivers.conftest import robot_cfg

HOME = np.array([0.0, 0.0, -math.pi / 2, 0.0, math.pi / 2, 0.0])


def wait_until(predicate, timeout=3.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_enable_stream_servoj_and_qactual_follows(arm, mock):
    assert arm.robot_mode() == p.MODE_DISABLED
    arm.enable(0.5, (0.0, 0.0, 0.06))
    assert arm.robot_mode() == p.MODE_ENABLE and mock.enabled_load == (0.5, 0.0, 0.0, 60.0)
    target = HOME + np.array([0.05, -0.05, 0.05, 0.0, 0.0, 0.1])
    for i in range(1, 21):
        arm.servo_j(HOME + (target - HOME) * i / 20, 0.008, 50, 500)
        time.sleep(0.008)
    # the joints lag the reference (the mock's tracking model): wait until they have settled on the target
    assert wait_until(lambda: np.allclose(arm.state().q_rad, target, atol=1e-7))
    state = arm.state()
    assert state.mode in (p.MODE_RUNNING, p.MODE_ENABLE) and state.enabled and not state.error
    # the tool pose in the feedback is the kinematics' fk, in metres here
    assert np.allclose(state.tool_position_m, Nova2Kinematics().fk(state.q_rad).translation, atol=2e-5)
    assert np.allclose(arm.get_angle(), state.q_rad, atol=1e-5)
    assert mock.commands_received[-1].startswith("GetAngle")
    assert wait_until(lambda: arm.robot_mode() == p.MODE_ENABLE)  # RUNNING ends when the stream stops


def test_error_codes_reach_the_driver_as_exceptions(arm, mock):
    with pytest.raises(p.UnknownCommandError):
        arm.dashboard.request("Fly()")
    with pytest.raises(p.ParameterCountError):
        arm.dashboard.request("SpeedFactor()")
    with pytest.raises(p.ParameterError, match="required parameter 1 out of range"):
        arm.dashboard.request("SpeedFactor(500)")
    arm.enable()
    with pytest.raises(p.ParameterError, match="optional parameter 1 out of range"):
        arm.motion.request(p.servo_j(HOME, 0.001, 50, 500))  # t below the firmware's minimum
    with pytest.raises(p.ParameterError, match="required parameter 3 out of range"):
        arm.motion.request(p.servo_j(HOME + [0, 0, 4.5, 0, 0, 0], 0.008, 50, 500))  # joint3 limit is 2.79 rad
    with pytest.raises(ValueError, match="below firmware"):
        arm.servo_j(HOME, 0.002, 50, 500)


def test_error_collision_and_estop_states(arm, mock):
    arm.enable()
    mock.enter_error(22)
    assert wait_until(lambda: arm.state().error)
    with pytest.raises(p.RobotAlarmError):
        arm.enable()
    assert arm.get_error_id()[0] == [22]
    arm.clear_error()
    arm.enable()
    mock.enter_collision()
    assert wait_until(lambda: arm.state().collision)
    assert arm.state().mode_name == "COLLISION"
    arm.clear_error()
    arm.emergency_stop(True)
    assert wait_until(lambda: arm.state().estop)
    with pytest.raises(p.EmergencyStopError):
        arm.servo_j(HOME, 0.008, 50, 500)
    with pytest.raises(p.EmergencyStopError):
        arm.clear_error()
    arm.emergency_stop(False)
    arm.clear_error()
    arm.enable()
    assert wait_until(lambda: not arm.state().estop and arm.state().enabled)


def test_queue_full_and_queue_lag(arm, mock):
    arm.enable()
    mock.set_queue_full()
    with pytest.raises(p.QueueFullError):
        arm.servo_j(HOME, 0.008, 50, 500)
    mock.set_queue_full(False)
    mock.set_queue_lag()
    with pytest.raises(QueueLagError, match="behind"):
        for _ in range(20):
            arm.servo_j(HOME, 0.008, 50, 500)
            time.sleep(0.01)
    mock.set_queue_lag(False)
    assert wait_until(lambda: arm.queue_lag() == 0)


def test_replies_split_and_merged_across_reads(mock):
    with socket.create_connection(("127.0.0.1", mock.dashboard_port), timeout=2) as s:
        s.sendall(b"RobotMo")
        time.sleep(0.05)
        s.sendall(b"de()GetErrorID()")
        data = b""
        reader = p.ReplyReader()
        replies = []
        deadline = time.monotonic() + 2
        while len(replies) < 2 and time.monotonic() < deadline:
            data = s.recv(4096)
            replies += reader.feed(data)
    assert [r.command for r in replies] == ["RobotMode()", "GetErrorID()"]


def test_not_tcp_mode(arm, mock):
    mock.set_tcp_mode(False)
    with pytest.raises(p.NotTcpModeError, match="TCP"):
        arm.robot_mode()


def test_dropped_dashboard_raises_and_does_not_reconnect(arm, mock):
    mock.drop_dashboard()
    with pytest.raises(ConnectionLostError):
        arm.robot_mode()
    with pytest.raises(ConnectionLostError):  # stays lost until connect() is called
        arm.robot_mode()
    arm.dashboard.connect()
    assert arm.robot_mode() == p.MODE_DISABLED


def test_delayed_reply_times_out(mock):
    client = DashboardClient("127.0.0.1", mock.dashboard_port, 0.5, 0.1)
    client.connect()
    mock.delay_replies(0.3)
    with pytest.raises(ReplyTimeoutError):
        client.request("RobotMode()")
    assert client.connected  # one late reply is owed (skipped when it comes), not a lost link
    with pytest.raises(ReplyTimeoutError):
        client.request("RobotMode()")
    assert not client.connected  # a second one missing while the first is owed: out of step, closed


def test_one_dashboard_client_at_a_time(arm, mock):
    second = DashboardClient("127.0.0.1", mock.dashboard_port, 0.5, 0.3)
    second.connect()
    with pytest.raises((ConnectionLostError, ReplyTimeoutError)):
        second.request("RobotMode()")
    assert arm.robot_mode() == p.MODE_DISABLED


def test_feedback_staleness_corruption_and_loss(mock):
    fb = FeedbackClient("127.0.0.1", mock.feedback_port, stale_after_s=0.1).start()
    try:
        fb.wait_for_packet(2)
        assert not fb.stale
        mock.corrupt_packets(2)
        assert wait_until(lambda: fb.invalid_packets >= 2)
        before = fb.invalid_packets
        mock.truncate_packets(1)
        assert wait_until(lambda: fb.invalid_packets > before)
        count = fb.packets
        assert wait_until(lambda: fb.packets > count + 5)  # resynchronised on the stream
        mock.stall_feedback()
        assert wait_until(lambda: fb.stale, 2)
        mock.stall_feedback(False)
        assert wait_until(lambda: not fb.stale, 2)
        mock.drop_feedback()
        assert wait_until(lambda: fb.lost_reason is not None)
    finally:
        fb.stop()


def test_arm_state_raises_when_feedback_stalls(arm, mock):
    mock.stall_feedback()
    assert wait_until(lambda: _raises(arm.state, StaleFeedbackError), 2)


def test_packets_that_arrived_on_time_are_fresh_after_the_reader_thread_was_kept_out():
    """Another thread holding the GIL (here a long C call; in `record --mock`, LeRobot's loop) keeps the feedback
    thread from reading: the packets wait in the socket, and state() takes them in rather than report the
    controller stale (on main this raised "no valid feedback for 0.3 s" with 41 packets waiting)."""
    from drivers.mock.process import MockProcess

    with MockProcess(MockSettings()) as mock:  # the controller sends on, whatever this process does
        arm = NovaArm(robot_cfg(mock), stale_after_s=0.2)
        arm.connect()
        try:
            arm.state()
            start_ns = time.monotonic_ns()
            math.factorial(150_000)  # holds the GIL throughout: the feedback thread cannot run
            end_ns = time.monotonic_ns()
            held_s = (end_ns - start_ns) / 1e9
            assert held_s > 0.25, f"the GIL was held only {held_s:.3f} s: nothing tested"
            # What state() promises: no raise, and a packet within the staleness limit of when it was judged, so one
            # that arrived during the hold. Not the newest sent by then: the feedback thread, running again, may be
            # taking in the waiting packets one at a time when state() is called, and state() needs no packet newer
            # than the limit asks for (a bound on the newest failed so, twice on a loaded machine).
            called_ns = time.monotonic_ns()
            received_ns = arm.state().received_ns
            assert received_ns > start_ns and received_ns >= called_ns - 0.2e9
            mock.call("stall_feedback")
            assert wait_until(lambda: _raises(arm.state, StaleFeedbackError), 2)  # a silent controller still is
        finally:
            arm.close()


def _raises(fn, exc):
    try:
        fn()
    except exc:
        return True
    return False


def test_drag_and_movj(arm, mock):
    arm.enable()
    arm.start_drag()
    assert wait_until(lambda: arm.state().mode == p.MODE_BACKDRIVE)
    arm.stop_drag()
    target = HOME + [0.1, 0, 0, 0, 0, 0]
    arm.mov_j(target, velocity_pct=50)
    assert wait_until(lambda: np.allclose(arm.state().q_rad, target, atol=1e-4))
    arm.tool_do(1, True)
    assert mock.tool_do == {1: 1}
    arm.stop()


def test_v3_emulation_takes_motion_on_its_own_port():
    with MockController(MockSettings(firmware="v3")) as mock:
        cfg = robot_cfg(mock, firmware="v3", servo_period_s=0.02)
        arm = NovaArm(cfg, stale_after_s=0.3)
        arm.connect()
        try:
            arm.enable()
            arm.servo_j(HOME + [0.01, 0, 0, 0, 0, 0], 0.02, 50, 500)
            assert "lookahead_time=50" in mock.commands_received[-1]
            with pytest.raises(p.UnknownCommandError):  # V3 refuses motion on the dashboard port
                arm.dashboard.request(p.servo_j(HOME, 0.02, 50, 500, firmware="v3"))
            with pytest.raises(p.ParameterError):  # V3's minimum t is 0.02 s
                arm.motion.request(p.servo_j(HOME, 0.008, 50, 500, firmware="v3"))
        finally:
            arm.close()


def test_a_packet_read_late_is_stamped_with_its_arrival_not_the_read():
    """The reader thread (or refresh) may run late: a packet is stamped when the kernel received it, so the age of
    the feedback, and a recorder's frame-time interpolation between packets, do not take in the reader's delay."""
    server = socket.create_server(("127.0.0.1", 0))
    fb = FeedbackClient("127.0.0.1", server.getsockname()[1], stale_after_s=1.0).start()
    conn, _ = server.accept()
    try:
        with fb._read_lock:  # the reader kept from running (another thread holding the GIL, a loaded core)
            sent_ns = time.monotonic_ns()
            conn.sendall(p.empty_packet().tobytes())
            time.sleep(0.1)
        assert wait_until(lambda: fb.packets == 1)
        _, received_ns = fb.latest()
        assert sent_ns <= received_ns < sent_ns + 20_000_000, (received_ns - sent_ns) / 1e6
    finally:
        fb.stop()
        conn.close()
        server.close()
