import numpy as np

from drivers.dobot.lerobot_robot import JOINT_KEYS, DobotNova2, DobotNova2Config
from tests.drivers.conftest import robot_cfg
from tests.drivers.test_driver_mock import HOME, wait_until


def test_lerobot_robot_adapter_observes_and_acts(mock, tmp_path):
    robot = DobotNova2(DobotNova2Config(robot=robot_cfg(mock), stale_after_s=0.3, calibration_dir=tmp_path))
    assert robot.is_calibrated and set(robot.action_features) == set(JOINT_KEYS)
    robot.connect()
    try:
        obs = robot.get_observation()
        assert np.allclose([obs[k] for k in JOINT_KEYS], HOME, atol=1e-6)
        target = HOME + [0.002, 0, 0, 0, 0, 0]
        robot.send_action(dict(zip(JOINT_KEYS, target)))
        assert wait_until(lambda: abs(robot.get_observation()["joint1.pos"] - target[0]) < 1e-4)
    finally:
        robot.disconnect()
    assert not robot.is_connected
