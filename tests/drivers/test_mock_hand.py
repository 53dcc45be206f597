"""The mock's scripted hand: in drag mode it moves the tool along a known path and presses the jaw button."""

import time

import numpy as np
import pinocchio as pin
import pytest

from app.config import CONFIG_DIR, load_config
from drivers.dobot import protocol as p
from drivers.dobot.dashboard import DashboardClient
from drivers.dobot.feedback import FeedbackClient
from drivers.mock.controller import DEMONSTRATOR, HandScript, MockController, MockSettings
from drivers.mock.process import MockProcess
from tests.drivers.test_driver_mock import wait_until

HOME = np.array([0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, 0.0])
SCRIPT = HandScript(translation_m=(0.10, 0.0, 0.0), rotation_rad=0.2, duration_s=1.0, delay_s=0.2,
                    jaw_presses_s=(0.4,), press_hold_s=0.15)  # fmt: skip


def tool(q):
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    from app.control.kinematics import Nova2Kinematics

    return Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad).fk(np.asarray(q))


def test_the_hand_moves_the_tool_in_drag_mode_and_presses_the_jaw_button_seen_by_two_feedback_clients():
    with MockController(MockSettings(initial_joints_rad=tuple(HOME), hand=SCRIPT)) as mock:
        first = FeedbackClient("127.0.0.1", mock.feedback_port, stale_after_s=0.3).start()
        second = FeedbackClient("127.0.0.1", mock.feedback_port, stale_after_s=0.3).start()  # several clients
        try:
            assert mock.handle("EnableRobot()").startswith("0,")
            assert mock.handle("StartDrag()").startswith("0,")
            jaw_seen = []
            deadline = time.monotonic() + 2.5
            while time.monotonic() < deadline:
                record = second.wait_for_packet(1.0)
                jaw_seen.append(int(record["JawButtonSignal"]))
                assert int(record["DragStatus"]) == 1 and int(record["RobotMode"]) == p.MODE_BACKDRIVE
            assert 1 in jaw_seen and jaw_seen[-1] == 0  # pressed once, released
            assert first.packets > 100
            q_end = np.radians(np.asarray(first.latest()[0]["QActual"], dtype=float))
            start, end = tool(HOME), tool(q_end)
            assert end.translation - start.translation == pytest.approx([0.10, 0.0, 0.0], abs=1e-6)
            relative = start.rotation.T @ end.rotation  # in the tool frame
            assert pin.log3(relative) == pytest.approx([0.0, 0.0, 0.2], abs=1e-6)
            assert mock.handle("StopDrag()").startswith("0,")
            time.sleep(0.2)  # the servo holds the arm where the hand left it, no spring back
            assert np.allclose(mock.snapshot()["q"], q_end, atol=1e-9)
            assert mock.snapshot()["mode"] == p.MODE_ENABLE
        finally:
            first.stop()
            second.stop()


def test_script_hand_at_run_time_and_its_keys_are_checked():
    with MockController(MockSettings(initial_joints_rad=tuple(HOME))) as mock:
        with pytest.raises(ValueError, match="unknown hand script keys"):
            mock.script_hand({"speed": 1.0})
        mock.handle("EnableRobot()")
        mock.handle("StartDrag()")
        time.sleep(0.3)
        assert np.allclose(mock.snapshot()["q"], HOME)  # nobody touches the arm
        mock.script_hand({"translation_m": (0.0, 0.0, -0.05), "rotation_rad": 0.0, "duration_s": 0.5, "delay_s": 0.0})
        assert wait_until(lambda: tool(mock.snapshot()["q"]).translation[2] < tool(HOME).translation[2] - 0.0499)


def test_the_feedback_keeps_its_period_while_the_hand_plans_its_path():
    """Planning the hand's path (about 0.1 s of Python in the mock's process) at StartDrag held the feedback
    thread back for 100-250 ms: the drag teleoperator's 0.2 s staleness check ended `record --mock` runs."""
    with MockProcess(MockSettings(initial_joints_rad=tuple(HOME))) as mock:  # as `record --mock` runs it
        mock.call("script_hand", DEMONSTRATOR)
        client = FeedbackClient("127.0.0.1", mock.feedback_port, stale_after_s=0.3).start()
        dashboard = DashboardClient("127.0.0.1", mock.dashboard_port, 1.0, 1.0)
        try:
            dashboard.connect()
            client.wait_for_packet(1.0)
            dashboard.request("EnableRobot()")
            time.sleep(0.2)
            dashboard.request("StartDrag()")
            arrivals = []
            while len(arrivals) < 40:  # 0.3 s: the planning and the first moves of the hand
                client.wait_for_packet(1.0)
                arrivals.append(time.monotonic())
            longest = float(np.diff(arrivals).max())
            assert longest < 0.06, f"no feedback for {longest * 1e3:.0f} ms while the hand planned (period 8 ms)"
        finally:
            dashboard.close()
            client.stop()
