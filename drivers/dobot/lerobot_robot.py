"""A LeRobot ``Robot`` over NovaArm (config type ``dobot_nova2``), so LeRobot tooling can use the arm.

Observations are the six joint positions (``joint1.pos`` ... in rad) and, when cameras are
configured, their frames; an action is six joint targets in rad, sent as one ServoJ with the
configured servo period. The Nova's encoders are absolute, so there is nothing to calibrate.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from lerobot.robots.config import RobotConfig as LeRobotRobotConfig
from lerobot.robots.robot import Robot

from app.config import RobotConfig
from drivers.dobot.arm import NovaArm

JOINT_KEYS = tuple(f"joint{i}.pos" for i in range(1, 7))


@LeRobotRobotConfig.register_subclass("dobot_nova2")
@dataclass
class DobotNova2Config(LeRobotRobotConfig):
    robot: RobotConfig = field(default_factory=RobotConfig)
    stale_after_s: float = 0.024
    max_queue_lag: int = 8
    enable_on_connect: bool = True


class DobotNova2(Robot):
    config_class = DobotNova2Config
    name = "dobot_nova2"

    def __init__(self, config: DobotNova2Config):
        super().__init__(config)
        self.config = config
        self.arm = NovaArm(config.robot, config.stale_after_s, config.max_queue_lag)
        self._connected = False

    @property
    def observation_features(self) -> dict:
        return dict.fromkeys(JOINT_KEYS, float)

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(JOINT_KEYS, float)

    @property
    def is_connected(self) -> bool:
        return self._connected

    def connect(self, calibrate: bool = True) -> None:
        self.arm.connect()
        self._connected = True
        self.configure()

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Absolute encoders: nothing to calibrate."""

    def configure(self) -> None:
        if self.config.enable_on_connect:
            payload = self.config.robot.payload
            self.arm.enable(payload.mass_kg, payload.center_of_mass_m)

    def get_observation(self) -> dict:
        if not self._connected:
            raise ConnectionError("dobot_nova2 is not connected")
        q = self.arm.state().q_rad
        return {k: float(v) for k, v in zip(JOINT_KEYS, q)}

    def send_action(self, action: dict) -> dict:
        if not self._connected:
            raise ConnectionError("dobot_nova2 is not connected")
        q = np.array([float(action[k]) for k in JOINT_KEYS])
        r = self.config.robot
        self.arm.servo_j(q, r.servo_period_s, r.servoj_aheadtime, r.servoj_gain)
        return {k: float(v) for k, v in zip(JOINT_KEYS, q)}

    def disconnect(self) -> None:
        if self._connected:
            try:
                self.arm.stop()
            finally:
                self.arm.close()
                self._connected = False
