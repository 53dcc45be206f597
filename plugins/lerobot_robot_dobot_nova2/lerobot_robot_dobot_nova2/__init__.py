"""The Dobot Nova 2 as a LeRobot robot (``--robot.type=dobot_nova2``), on nova-uad's control path."""

from lerobot_robot_dobot_nova2.config_dobot_nova2 import DobotNova2Config
from lerobot_robot_dobot_nova2.dobot_nova2 import DobotNova2

__all__ = ["DobotNova2", "DobotNova2Config"]
