"""The mock as an independent model of the Nova 2 controller: its own tables, its joint model, its faults."""

import ast
import socket
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.control.kinematics import Nova2Kinematics
from drivers.dobot import protocol as p
from drivers.mock import nova2_model
from drivers.mock.controller import OVERSPEED_ALARM
from tests.drivers.conftest import robot_cfg
from tests.drivers.test_driver_mock import wait_until

MOCK_DIR = Path(nova2_model.__file__).parent
HOME = np.array([0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, 0.0])


def test_the_mock_imports_nothing_of_the_app_but_the_packet_layout():
    for path in sorted(MOCK_DIR.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
                if node.module == "drivers.dobot.protocol":
                    assert [a.name for a in node.names] == ["FEEDBACK_DTYPE"], f"{path.name}: {ast.unparse(node)}"
                    continue
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                assert top not in ("app", "calibration", "tasks"), f"{path.name} imports {name}"
                if top == "drivers":
                    assert name.startswith("drivers.mock"), f"{path.name} imports {name}"


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6))
def test_mock_dh_kinematics_agree_with_the_app_urdf_kinematics(q):
    q = np.asarray(q)
    mine = nova2_model.forward_kinematics(q)
    app = Nova2Kinematics().fk(q)
    assert np.allclose(mine[:3, 3], app.translation, atol=2e-5)
    assert np.linalg.norm(pin.log3(mine[:3, :3].T @ app.rotation)) < 1e-4


def stream(arm, targets, t=0.008):
    ids = []
    for q in targets:
        ids.append(arm.servo_j(q, t, 50, 500))
        time.sleep(t)
    return ids


def test_joints_lag_the_commanded_ones_under_the_speed_and_acceleration_limits(arm, mock):
    arm.enable()
    speed = 1.0  # rad/s on joint 1, under the mock's limit
    targets = [HOME + np.array([speed * 0.008 * i, 0, 0, 0, 0, 0]) for i in range(1, 51)]
    # All 50 queued at once: the controller runs them one per t by its own clock, so the lag read
    # mid-motion does not depend on when this thread gets the CPU (streamed one by one, a late send
    # let the queue run dry and the joints catch up on a loaded machine).
    for q in targets:
        assert arm.motion.request(p.servo_j(q, 0.008, 50, 500)).code == 0
    mid_motion = HOME[0] + 0.15  # past the 33 ms acceleration transient, 0.25 rad before the end
    deadline = time.monotonic() + 3.0
    while (state := arm.state()).q_target_rad[0] < mid_motion and time.monotonic() < deadline:
        time.sleep(0.002)
    assert mid_motion <= state.q_target_rad[0] < targets[-1][0], "sampled while the queue still runs"
    lag = state.q_target_rad[0] - state.q_rad[0]
    assert 0.002 < lag < 0.05, f"measured joint 1 lags the reference by {lag} rad"
    assert 0.5 < state.qd_rad_s[0] <= 1.05
    assert wait_until(lambda: abs(arm.state().q_rad[0] - targets[-1][0]) < 1e-4)
    assert mock.snapshot()["overspeed_alarms"] == 0


def test_an_overspeed_target_is_queued_then_raises_the_alarm_and_is_never_executed(arm, mock):
    arm.enable()
    jump = HOME + np.array([0.1, 0, 0, 0, 0, 0])  # 0.1 rad in 8 ms: 12.5 rad/s, over the 3.14 rad/s limit
    reply = arm.motion.request(p.servo_j(jump, 0.008, 50, 500))
    assert reply.code == 0 and reply.values  # queued: the fault shows later, in the feedback
    assert wait_until(lambda: arm.state().mode == p.MODE_ERROR)
    assert arm.state().error
    alarms = mock.alarms()
    assert len(alarms) == 1 and alarms[0]["alarm"] == OVERSPEED_ALARM and alarms[0]["joint"] == 1
    assert wait_until(lambda: np.abs(arm.state().qd_rad_s).max() < 1e-9)
    assert abs(arm.state().q_rad[0] - HOME[0]) < 0.01  # stopped near where it was, not at the jump
    with pytest.raises(p.RobotAlarmError):
        arm.servo_j(HOME, 0.008, 50, 500)
    arm.clear_error()
    with pytest.raises(p.QueueFullError):
        arm.servo_j(HOME, 0.008, 50, 500)  # disabled after ClearError until EnableRobot
    arm.enable()
    arm.servo_j(arm.state().q_rad, 0.008, 50, 500)


def test_servoj_below_the_firmware_minimum_t_is_refused_by_the_mock_own_table(mock):
    assert nova2_model.SERVOJ_MIN_T_S == {"v3": 0.02, "v4": 0.02, "v4.6": 0.004}
    mock.handle("EnableRobot()")
    assert mock.handle("ServoJ(0,0,-90,0,90,0,t=0.003)").startswith("-60001,")
    assert mock.handle("ServoJ(0,0,-90,0,90,0,t=0.004)").startswith("0,{1}")


def test_protective_stop_and_the_drag_button_show_in_the_feedback(arm, mock):
    arm.enable()
    mock.set_protective_stop(True)
    assert wait_until(lambda: not (int(arm.feedback.latest()[0]["SafetyState"]) >> p.SAFETY_PROTECTIVE_STOP_BIT) & 1)
    with pytest.raises(p.QueueFullError):
        arm.servo_j(HOME, 0.008, 50, 500)
    mock.set_protective_stop(False)
    mock.set_button("drag", True)
    assert wait_until(lambda: arm.state().mode == p.MODE_BACKDRIVE)
    record, _ = arm.feedback.latest()
    assert int(record["DragButtonSignal"]) == 1 and int(record["DragStatus"]) == 1
    mock.set_joints(HOME + 0.05)  # the hand moves the arm
    assert wait_until(lambda: np.allclose(arm.state().q_rad, HOME + 0.05, atol=1e-6))
    mock.set_button("drag", False)
    assert wait_until(lambda: arm.state().mode == p.MODE_ENABLE)
    with pytest.raises(ValueError, match="unknown button"):
        mock.set_button("turbo", True)


def test_enabled_but_not_running_accepts_servoj_and_never_moves(arm, mock):
    arm.enable()
    mock.set_not_running(True)
    target = HOME + np.array([0.001, 0, 0, 0, 0, 0])
    for _ in range(5):
        arm.motion.request(p.servo_j(target, 0.008, 50, 500))
    time.sleep(0.1)
    state = arm.state()
    assert state.mode == p.MODE_ENABLE and state.enabled and not state.error
    assert np.allclose(state.q_rad, HOME, atol=1e-9) and state.current_command_id == 0


def test_reboot_drops_connections_and_comes_back_disabled_with_ids_from_zero(mock):
    from drivers.dobot.arm import NovaArm

    arm = NovaArm(robot_cfg(mock), stale_after_s=0.3)
    arm.connect()
    arm.enable()
    stream(arm, [HOME] * 3)
    assert arm.last_queue_id == 3
    mock.reboot(down_s=0.3)
    assert wait_until(lambda: arm.feedback.lost_reason is not None, 1.0)
    arm.close()
    time.sleep(0.35)
    arm = NovaArm(robot_cfg(mock), stale_after_s=0.3)
    arm.connect()
    try:
        assert arm.state().mode == p.MODE_DISABLED and arm.state().current_command_id == 0
        arm.enable()
        assert arm.servo_j(HOME, 0.008, 50, 500) == 1
    finally:
        arm.close()


def raw_dashboard(mock):
    sock = socket.create_connection(("127.0.0.1", mock.dashboard_port), timeout=1.0)
    return sock


def read_until(sock, count):
    data = b""
    while data.count(b";") < count:
        data += sock.recv(4096)
    return data.decode()


def test_duplicated_and_unsolicited_replies_go_out_on_the_wire(mock):
    with raw_dashboard(mock) as sock:
        mock.duplicate_replies(1)
        sock.sendall(b"RobotMode()")
        assert read_until(sock, 2) == "0,{4},RobotMode();0,{4},RobotMode();"
        time.sleep(0.05)
        mock.send_unsolicited_reply("0,{},GetErrorID();")
        assert read_until(sock, 1) == "0,{},GetErrorID();"


def test_wrong_message_size_packets_are_rejected_by_the_driver(arm, mock):
    before = arm.feedback.invalid_packets
    mock.wrong_message_size(3)
    assert wait_until(lambda: arm.feedback.invalid_packets >= before + 3)


def test_every_command_is_timestamped_on_arrival(arm, mock):
    arm.enable()
    start = time.monotonic_ns()
    stream(arm, [HOME] * 5)
    arm.stop()
    servoj = mock.arrivals("servoj", since_ns=start)
    assert len(servoj) == 5 and all(start <= t <= time.monotonic_ns() for t in servoj)
    assert np.all(np.diff(servoj) > 0)
    assert len(mock.arrivals("Stop", since_ns=start)) == 1


def test_a_shove_while_the_servo_holds_moves_the_joints_not_the_reference(arm, mock):
    """Pushed 0.3 rad while enabled, the arm's joints move but the controller's reference (QTarget) stays: a
    ServoJ along the old path afterwards is an ordinary command, not a jump the controller must refuse, and
    the servo brings the joints back. In drag mode the hand's placing is where the arm stays (above)."""
    arm.enable()
    assert wait_until(lambda: arm.state().enabled)
    mock.set_joints(HOME + 0.3)
    assert wait_until(lambda: np.allclose(arm.state().q_rad, HOME + 0.3, atol=0.05))
    assert np.allclose(arm.state().q_target_rad, HOME, atol=1e-6)
    arm.servo_j(HOME, 0.008, 50, 500)
    assert wait_until(lambda: np.allclose(arm.state().q_rad, HOME, atol=1e-3))
    assert mock.snapshot(1)["overspeed_alarms"] == 0
