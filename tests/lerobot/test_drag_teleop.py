"""`--teleop.type=nova2_drag`: drag teaching as a LeRobot teleoperator. The robot enters and leaves drag mode itself
and commands nothing to the arm while dragging; the teleoperator reads the feedback port only (its own connection)
and returns the pose the hand holds the arm at, with the robot's action names; the jaw button toggles the gripper."""

import time

import numpy as np
import pinocchio as pin
import pytest
from lerobot_robot_dobot_nova2 import DobotNova2, DobotNova2Config
from lerobot_teleoperator_nova2_drag import Nova2Drag, Nova2DragConfig

from app.config import CONFIG_DIR, load_config
from app.control.kinematics import Nova2Kinematics
from drivers.mock.controller import HandScript, MockController, MockSettings
from tests.headroom import TIMING_HEADROOM

NAMES = ["x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad", "gripper"]
SCRIPT = HandScript(translation_m=(0.10, 0.0, 0.0), rotation_rad=0.2, duration_s=1.2, delay_s=0.2,
                    jaw_presses_s=(0.5,))  # fmt: skip


def test_lerobot_builds_the_teleoperator_and_lerobot_teleoperate_lists_it_beside_the_robot(lerobot_discovery):
    assert f"teleoperator: lerobot_teleoperator_nova2_drag.nova2_drag Nova2Drag {NAMES}" in lerobot_discovery
    choices = [line for line in lerobot_discovery.splitlines() if "--teleop.type {" in line or "--robot.type {" in line]
    assert any("nova2_drag" in line for line in choices) and any("dobot_nova2" in line for line in choices)


def test_drag_teaching_commands_nothing_and_the_teleoperator_follows_the_hand(tmp_path):
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    with MockController(MockSettings(initial_joints_rad=tuple(cfg.robot.home_joints_rad), hand=SCRIPT)) as mock:
        ports = {"feedback_port": mock.feedback_port}
        robot = DobotNova2(DobotNova2Config(dashboard_port=mock.dashboard_port, calibration_dir=tmp_path, drag=True,
                                            overrides=["robot.connect_timeout_s=1.0", *TIMING_HEADROOM],
                                            **ports))  # fmt: skip
        teleop = Nova2Drag(Nova2DragConfig(calibration_dir=tmp_path, **ports))
        robot.connect()
        try:
            teleop.connect()
            assert list(teleop.action_features) == list(robot.action_features) == NAMES
            assert robot.dragging and mock.arrivals("startdrag")
            servoj_before = len(mock.arrivals("servoj"))
            first = teleop.get_action()
            obs = robot.get_observation()
            assert [first[n] for n in NAMES[:6]] == pytest.approx([obs[n] for n in NAMES[:6]], abs=1e-6)
            assert first["gripper"] == 1.0
            period = 1.0 / robot.deployment.policy.action_rate_hz
            end = time.monotonic() + 2.2
            while time.monotonic() < end:  # LeRobot's teleoperation loop
                robot.get_observation()
                robot.send_action(teleop.get_action())
                time.sleep(period)
            last = teleop.get_action()
            assert len(mock.arrivals("servoj")) == servoj_before  # nothing commanded the arm while dragging
            moved = np.array([last[n] for n in NAMES[:3]]) - [first[n] for n in NAMES[:3]]
            assert moved == pytest.approx([0.10, 0.0, 0.0], abs=1e-4)
            start_rot = pin.exp3(np.array([first[n] for n in NAMES[3:6]]))
            end_rot = pin.exp3(np.array([last[n] for n in NAMES[3:6]]))
            assert pin.log3(start_rot.T @ end_rot) == pytest.approx([0.0, 0.0, 0.2], abs=1e-4)
            assert teleop.presses == 1 and last["gripper"] == 0.0  # one press: closed
            deadline = time.monotonic() + 3.0
            while robot.get_observation()["gripper"] > 0.05 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert robot.get_observation()["gripper"] <= 0.05  # the gripper followed the command
            robot.stop_drag()  # a new servo session: actions move the arm again
            held = robot.get_observation()
            action = {n: held[n] for n in NAMES}
            for _ in range(10):
                robot.send_action(action)
                time.sleep(period)
            assert len(mock.arrivals("servoj")) > servoj_before
            assert robot.stop_reason is None and mock.alarms() == []
            robot.start_drag()
        finally:
            if teleop.is_connected:
                teleop.disconnect()
            robot.disconnect()
        assert mock.arrivals("stopdrag") and mock.snapshot()["mode"] != 6  # left drag mode on disconnect


def test_a_recorder_s_observation_is_the_arm_at_the_frame_s_time_not_the_newest_packet(tmp_path):
    """`get_observation(at_ns=...)` (what `nova-uad record` asks for each frame): the pose the hand held the arm at
    that instant, from the packets either side of it, where the newest packet is up to a feedback period old."""
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    kin = Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad)
    with MockController(MockSettings(initial_joints_rad=tuple(cfg.robot.home_joints_rad), hand=SCRIPT)) as mock:
        robot = DobotNova2(DobotNova2Config(dashboard_port=mock.dashboard_port, feedback_port=mock.feedback_port,
                                            calibration_dir=tmp_path, drag=True))  # fmt: skip
        robot.connect()
        try:
            samples = []
            first = time.monotonic_ns() + 300_000_000  # the hand moves 0.2 s after drag mode began
            for k in range(24):  # 20 fps over the hand's 1.2 s
                frame_ns = first + k * 50_000_000
                time.sleep(max(0.0, (frame_ns - time.monotonic_ns()) / 1e9))
                newest = robot.get_observation()
                samples.append((frame_ns, robot.get_observation(at_ns=frame_ns), newest))
        finally:
            robot.disconnect()
        truth = mock.motion()
    times = np.array([t for t, _, _ in truth], dtype=float)
    joints = np.array([q for _, q, _ in truth])
    at_frame, newest_error = [], []
    for frame_ns, obs, newest in samples:
        q = np.array([np.interp(frame_ns, times, joints[:, j]) for j in range(6)])
        x = kin.fk(q).translation
        at_frame.append(np.linalg.norm([obs[n] - v for n, v in zip(("x_m", "y_m", "z_m"), x)]))
        newest_error.append(np.linalg.norm([newest[n] - v for n, v in zip(("x_m", "y_m", "z_m"), x)]))
    assert max(newest_error) > 5e-4  # sampled whenever the loop ran: up to 8 ms behind at up to 0.16 m/s
    assert max(at_frame) < 2e-4, np.round(np.array(at_frame) * 1000, 3)


def test_a_jaw_press_while_the_teleoperator_waits_for_the_gil_is_still_a_press(tmp_path):
    """A press is seen in every packet it spans, however late the packets are read: a process busy elsewhere (LeRobot
    writing a frame) must not turn a 150 ms press into none. The mock runs in its own process, so its packets keep
    coming while this one holds the GIL."""
    import sys

    from drivers.dobot.dashboard import DashboardClient
    from drivers.mock.process import MockProcess

    script = HandScript(translation_m=(0.0, 0.0, 0.0), rotation_rad=0.0, duration_s=1.0, delay_s=0.1,
                        jaw_presses_s=(0.5,))  # fmt: skip
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    mock = MockProcess(MockSettings(initial_joints_rad=tuple(cfg.robot.home_joints_rad), hand=script)).start()
    dashboard = DashboardClient("127.0.0.1", mock.dashboard_port, 2.0, 2.0)
    teleop = Nova2Drag(Nova2DragConfig(calibration_dir=tmp_path, feedback_port=mock.feedback_port))
    interval = sys.getswitchinterval()
    try:
        dashboard.connect()
        teleop.connect()
        dashboard.request("EnableRobot()")
        dashboard.request("StartDrag()")
        started = time.monotonic()
        time.sleep(0.4)
        sys.setswitchinterval(5.0)  # no other thread of this process runs until this one waits
        while time.monotonic() < started + 0.9:  # over the whole press (0.5 to 0.65 s)
            pass
        sys.setswitchinterval(interval)
        time.sleep(0.5)
        assert teleop.presses == 1 and teleop.get_action()["gripper"] == 0.0
    finally:
        sys.setswitchinterval(interval)
        if teleop.is_connected:
            teleop.disconnect()
        dashboard.close()
        mock.stop()
