"""`--robot.type=dobot_nova2`: LeRobot finds it as an installed plugin, and every action it sends goes through
nova-uad's IK, streamer, safety checker and watchdogs (judged on the mock's side of the wire)."""

import threading
import time

import numpy as np
import pinocchio as pin
import pytest
from lerobot_robot_dobot_nova2 import DobotNova2, DobotNova2Config

from app.config import CONFIG_DIR, load_config
from app.control.kinematics import Nova2Kinematics
from app.runtime.action_stream import StreamStopped
from drivers.mock.controller import MockSettings
from tests.headroom import TIMING_HEADROOM
from tests.mock_child import MockInChild

STATE = ["x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad", "gripper"]


@pytest.fixture
def controller():
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    with MockInChild(MockSettings(initial_joints_rad=tuple(cfg.robot.home_joints_rad))) as m:
        yield m


@pytest.fixture
def robot(controller, tmp_path):
    config = DobotNova2Config(dashboard_port=controller.dashboard_port, feedback_port=controller.feedback_port,
                              calibration_dir=tmp_path,
                              overrides=["robot.connect_timeout_s=1.0", *TIMING_HEADROOM])  # fmt: skip
    robot = DobotNova2(config)
    robot.connect()
    yield robot
    if robot.is_connected:
        robot.disconnect()


def pose_action(obs, dx=0.0, dz=0.0, gripper=None):
    action = {name: obs[name] for name in STATE}
    action["x_m"] += dx
    action["z_m"] += dz
    if gripper is not None:
        action["gripper"] = gripper
    return action


def tool_of(q):
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    return Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad).fk(np.asarray(q)).translation


def send_for(robot, action, seconds):
    """Send the same action every action period, as LeRobot's loop does (an action is a target for one period)."""
    period = 1.0 / robot.deployment.policy.action_rate_hz
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            robot.send_action(action)
        except StreamStopped:
            return
        time.sleep(period)


def send_line(robot, controller, obs, actions):
    """``actions`` actions 2 mm apart along base x, one per action period, then the arm left to settle; the tool's
    displacement (m) on the controller's side."""
    period = 1.0 / robot.deployment.policy.action_rate_hz
    for i in range(1, actions + 1):
        robot.send_action(pose_action(obs, dx=0.002 * i))
        time.sleep(period)
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline and not robot.stream.drained():
        robot.stream.flush()
        time.sleep(0.05)
    time.sleep(0.5)
    return tool_of(controller.snapshot()["q"]) - [obs["x_m"], obs["y_m"], obs["z_m"]]


def servoj_targets(controller):
    return [c for c in controller.snapshot(100000)["commands"] if c.lower().startswith("servoj")]


def test_lerobot_discovers_the_installed_plugin_distribution(lerobot_discovery):
    (line,) = [line for line in lerobot_discovery.splitlines() if line.startswith("robot: ")]
    assert line.startswith("robot: lerobot_robot_dobot_nova2.dobot_nova2 DobotNova2 ")
    assert "'x_m'" in line and "'gripper'" in line


def test_features_are_named_after_the_feature_mapping(tmp_path):
    robot = DobotNova2(DobotNova2Config(calibration_dir=tmp_path))
    assert list(robot.action_features) == STATE
    features = robot.observation_features
    assert [k for k, v in features.items() if v is float] == STATE
    assert features["front"] == (224, 224, 3) and features["wrist"] == (224, 224, 3)


def test_actions_move_the_tool_through_the_control_path_without_alarms(robot, controller):
    obs = robot.get_observation()
    assert set(robot.observation_features) <= set(obs)
    assert obs["front"].shape == (224, 224, 3)
    assert send_line(robot, controller, obs, 20) == pytest.approx([0.04, 0.0, 0.0], abs=1e-3)
    assert controller.alarms() == []
    assert robot.stop_reason is None


def test_a_jump_is_smoothed_within_the_limits_not_sent_as_one_servoj(robot, controller):
    obs = robot.get_observation()
    before = len(servoj_targets(controller))
    send_for(robot, pose_action(obs, dx=0.15), 2.5)
    time.sleep(0.5)
    targets = servoj_targets(controller)[before:]
    assert len(targets) > 50  # streamed over many servo periods
    q = np.array([[float(v) for v in t[t.index("(") + 1 : t.index(")")].split(",")[:6]] for t in targets])
    step = np.abs(np.diff(np.radians(q), axis=0)).max(axis=0)
    limit = np.asarray(robot.deployment.robot.max_velocity_rad_s) * robot.deployment.robot.servo_period_s
    assert np.all(step <= limit * 1.001)
    assert controller.alarms() == [] and robot.stop_reason is None
    assert tool_of(controller.snapshot()["q"])[0] == pytest.approx(obs["x_m"] + 0.15, abs=2e-3)


def test_an_action_below_the_box_floor_ends_in_stop_before_it_and_refuses_further_actions(robot, controller):
    obs = robot.get_observation()
    box_min_z = robot.deployment.safety.workspace_box_m[0][2]
    send_for(robot, pose_action(obs, dz=box_min_z - obs["z_m"] - 0.05), 10.0)  # 5 cm below the box floor
    time.sleep(0.2)
    # refused when it arrives, before the arm moves towards it
    assert "outside the workspace box: refused before it executes" in (robot.stop_reason or ""), robot.stop_reason
    assert controller.arrivals("stop"), "Stop() never reached the controller"
    with pytest.raises(StreamStopped, match="workspace box"):
        robot.send_action(pose_action(obs))
    for t in servoj_targets(controller):
        q = np.radians([float(v) for v in t[t.index("(") + 1 : t.index(")")].split(",")[:6]])
        assert tool_of(q)[2] >= box_min_z - 1e-9


def test_a_non_finite_or_incomplete_action_is_refused_and_nothing_moves(robot, controller):
    obs = robot.get_observation()
    with pytest.raises(ValueError, match="non-finite"):
        robot.send_action(pose_action(obs, dx=float("nan")))
    with pytest.raises(ValueError, match="lacks gripper"):
        robot.send_action({k: v for k, v in pose_action(obs).items() if k != "gripper"})
    time.sleep(0.3)
    assert tool_of(controller.snapshot()["q"]) == pytest.approx([obs["x_m"], obs["y_m"], obs["z_m"]], abs=1e-5)
    assert robot.stop_reason is None and robot.stream.pushed == 0


def test_disconnect_brakes_and_sends_stop(robot, controller):
    obs = robot.get_observation()
    send_for(robot, pose_action(obs, dx=0.1), 0.4)  # moving now
    assert controller.snapshot()["speed_rad_s"] > 0.05
    robot.disconnect()
    assert not robot.is_connected
    assert controller.arrivals("stop")
    assert controller.snapshot()["speed_rad_s"] < 1e-3
    rot = pin.exp3(np.array([obs["rx_rad"], obs["ry_rad"], obs["rz_rad"]]))
    assert np.allclose(rot @ rot.T, np.eye(3))


def test_the_arm_stops_at_the_last_action_sent_not_past_it(robot, controller):
    obs = robot.get_observation()
    period = 1.0 / robot.deployment.policy.action_rate_hz
    for i in range(1, 8):  # 0.1 m/s along x, then nothing more
        robot.send_action(pose_action(obs, dx=0.005 * i))
        time.sleep(period)
    time.sleep(1.5)
    assert robot.stream.drained() and robot.stop_reason is None
    rest = tool_of(controller.snapshot()["q"])
    assert rest == pytest.approx([obs["x_m"] + 0.035, obs["y_m"], obs["z_m"]], abs=1e-3)
    assert controller.snapshot()["speed_rad_s"] < 1e-3


def test_a_path_towards_the_table_stops_early_enough_that_the_flange_keeps_its_clearance(robot, controller):
    """Each target inside the box, the path going down towards the table: the braking margin stops the arm
    where its stop still ends with the flange 5 cm above the table (the sim's tool point is the flange)."""
    obs = robot.get_observation()
    period = 1.0 / robot.deployment.policy.action_rate_hz
    for i in range(1, 200):  # 0.1 m/s down, to 2 cm above the box floor at z = 0
        try:
            robot.send_action(pose_action(obs, dz=-min(0.005 * i, obs["z_m"] - 0.02)))
        except StreamStopped:
            break
        time.sleep(period)
    assert "braking from here: flange" in (robot.stop_reason or ""), robot.stop_reason
    assert controller.arrivals("stop")
    assert tool_of(controller.snapshot()["q"])[2] >= 0.05 - 1e-4


def test_a_chunk_offered_while_its_slot_is_being_written_is_taken_a_tick_later_not_lost(robot, controller):
    """The controller reads an offered chunk on its next tick. A main process preempted in the middle of writing
    that chunk's slot (its sequence counter odd for longer than the reader retries) must delay the chunk by a
    tick or two, not drop it: the arm would then wait for it until the stream times out."""
    from app.servo import exchange as x

    session = robot.session
    offer = session.offer_chunk
    released = []

    def offer_with_a_preempted_writer(handle, q_reference, request_ns, skip=0):
        slot = session.ex["chunks"][session._offers % x.CHUNK_SLOTS]
        if not released:
            slot["seq"] += 1  # the writer holds the slot (odd) from before the offer is visible ...
        offer(handle, q_reference, request_ns, skip)
        if not released:

            def let_go():
                with session.controller.publish_lock:
                    slot["seq"] += 1  # ... until 0.1 s later, several servo ticks

            released.append(threading.Timer(0.1, let_go))
            released[0].start()

    session.offer_chunk = offer_with_a_preempted_writer
    obs = robot.get_observation()
    moved = send_line(robot, controller, obs, 10)  # fewer actions than a chunk holds, so nothing waits
    assert robot.stream.drained() and robot.stop_reason is None
    assert moved == pytest.approx([0.02, 0.0, 0.0], abs=1e-3)
