"""`nova-uad bringup` end to end on the mock, and its steps against the mock's firmware and buttons."""

import dataclasses
import time

import pytest
import yaml

from app.commands.bringup import Guide, StepFailed, step_drag_button, step_estop, step_joint_moves, step_servoj_t
from app.config import CONFIG_DIR, load_config
from drivers.dobot.arm import NovaArm
from drivers.mock.controller import MockController, MockSettings


def test_bringup_runs_end_to_end_on_the_mock_and_writes_its_record(calibrated_copy):
    # The README's `bringup --mock` line, run once as printed in the suite's calibrated copy.
    proc = calibrated_copy.result("bringup")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    record = yaml.safe_load((calibrated_copy.calibration_dir / "nova2-sim.bringup.yaml").read_text())
    assert record["passed"] and record["robot_id"] == "nova2-sim"
    steps = record["steps"]
    assert steps["identity"]["robot_type"] == 101
    assert steps["estop"]["seen_pressed"] and steps["estop"]["seen_released"]
    assert steps["estop"]["safety_state_pressed"] & 1 == 0 and steps["estop"]["safety_state_released"] & 1 == 1
    assert [m["joint"] for m in steps["joint_moves"]["moves"]] == [1, 2, 3, 4, 5, 6]
    assert all(abs(m["measured_deg"] - 2.0) < 0.2 for m in steps["joint_moves"]["moves"])
    # The mock's servo lags 10 ms. At the sim's 8 ms period the fit of it gave 8.0-10.7 ms over six bring-ups (a
    # least-squares estimate, not a bound): half the lag is the floor of a fit that sees it at all.
    assert 0.005 <= steps["joint_moves"]["tracking_lag_s"] < 0.1, steps["joint_moves"]["tracking_lag_s"]
    assert steps["servoj_t"]["smallest_t_s"] == 0.004  # the sim emulates firmware v4.6
    assert steps["gripper"]["checked"] and steps["gripper"]["status_updates"] >= 3
    assert not list(calibrated_copy.calibration_dir.glob(".*"))  # written atomically: no temporary left behind


class InProcess:
    """MockProcess.call's interface over an in-process MockController."""

    def __init__(self, mock):
        self.mock = mock

    def call(self, method, *args):
        return getattr(self.mock, method)(*args)


@pytest.fixture
def arm_on_mock(request):
    firmware = getattr(request, "param", "v4.6")
    with MockController(MockSettings(firmware=firmware)) as mock:
        cfg = load_config(CONFIG_DIR / "sim.yaml", [f"robot.firmware={firmware}", "robot.servo_period_s=0.02"])
        robot = dataclasses.replace(cfg.robot, dashboard_port=mock.dashboard_port, feedback_port=mock.feedback_port,
                                    motion_port=mock.motion_port or cfg.robot.motion_port)  # fmt: skip
        cfg = dataclasses.replace(cfg, robot=robot)
        arm = NovaArm(robot, stale_after_s=0.5)
        arm.connect()
        arm.enable()
        try:
            yield cfg, arm, mock
        finally:
            arm.close()


@pytest.mark.parametrize("arm_on_mock", ["v4"], indirect=True)
def test_smallest_servoj_t_is_the_smallest_the_controller_accepts(arm_on_mock):
    cfg, arm, mock = arm_on_mock
    result = step_servoj_t(arm, cfg, Guide(InProcess(mock), say=lambda _: None))
    assert result["smallest_t_s"] == 0.02  # firmware before 4.6 refuses 0.016 with -60001
    assert result["tried"]["0.016"].startswith("refused (-60001)") and "0.012" not in result["tried"]


@pytest.mark.skipif(not hasattr(MockController, "set_button"), reason="needs the mock's arm buttons")
def test_drag_button_is_seen_pressed_and_released(arm_on_mock):
    cfg, arm, mock = arm_on_mock
    result = step_drag_button(arm, cfg, Guide(InProcess(mock), say=lambda _: None))
    assert result["checked"] and result["seen_pressed"] and result["seen_released"]
    assert result["signal"] in ("level", "pulse")


class LateObserver(Guide):
    """A guide whose process is preempted for 50 ms right after each physical action (a loaded machine)."""

    def act(self, instruction, on_mock):
        super().act(instruction, on_mock)
        time.sleep(0.05)


@pytest.mark.skipif(not hasattr(MockController, "set_button"), reason="needs the mock's arm buttons")
def test_the_simulated_hand_holds_the_drag_button_while_the_app_watches(arm_on_mock):
    # Before: the mock's hand pressed and released within the action, before the step looked, so the press was
    # seen only when no new packet had arrived yet ("did not see the drag button pressed" in `bringup --mock`).
    cfg, arm, mock = arm_on_mock
    result = step_drag_button(arm, cfg, LateObserver(InProcess(mock), say=lambda _: None))
    assert result["seen_pressed"] and result["seen_released"] and result["signal"] == "level"


class NoHands:
    """An operator who never presses anything."""

    def call(self, method, *args):
        return None


def test_an_estop_press_the_app_does_not_see_fails_the_step(arm_on_mock):
    cfg, arm, mock = arm_on_mock
    guide = Guide(NoHands(), say=lambda _: None)
    guide.timeout_s = 0.5
    with pytest.raises(StepFailed, match="did not see the E-stop pressed"):
        step_estop(arm, cfg, guide)


def test_the_tracking_lag_measured_in_the_joint_moves_is_the_mock_s_lag_and_its_queue(arm_on_mock):
    """The mock's servo lags 10 ms behind its reference; what the app's tracking check sees adds the ServoJ queued
    ahead and the feedback's age: measured on the joint moves, written with them."""
    cfg, arm, mock = arm_on_mock
    result = step_joint_moves(arm, cfg, Guide(InProcess(mock), say=lambda _: None))
    assert 0.01 <= result["tracking_lag_s"] < 0.15, result["tracking_lag_s"]  # 20 ms ServoJ here, 4 queued at most
    assert result["configured_tracking_lag_s"] == cfg.safety.tracking_lag_s
