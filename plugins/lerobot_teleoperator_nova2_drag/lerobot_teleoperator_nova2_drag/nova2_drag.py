"""Drag teaching on the Dobot Nova 2 as a LeRobot ``Teleoperator``: the hand that guides the arm is the leader.

The teleoperator only reads the controller's real-time feedback port (its own connection; the port takes
several clients) and commands nothing. Its action is the pose the hand holds the arm at, with the robot's
action names (``--robot.type=dobot_nova2``): FK of the measured joints (QActual) with the config's tool
offset, base frame, m and axis-angle rad (the joints in rad for a joint layout), plus the gripper command,
which the arm's jaw button toggles (open <-> closed on each press: a rising edge of the feedback's jaw
button signal, seen in every 8 ms packet as the feedback client reads it, so that a short press is not missed
even when this process was busy and the packets waited in the socket).

The robot side enters and leaves drag mode itself (``DobotNova2Config(drag=True)``: StartDrag() after
enabling with the payload, StopDrag() on disconnect) and commands only the gripper while dragging, so
``lerobot-teleoperate --robot.type=dobot_nova2 --robot.drag=true --teleop.type=nova2_drag`` is drag teaching.
"""

from __future__ import annotations

import numpy as np
from lerobot.teleoperators.teleoperator import Teleoperator
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from app.config import load_config
from app.control.actions import absolute_action
from app.control.kinematics import Nova2Kinematics
from app.logging.recorder import action_names
from drivers.dobot.feedback import FeedbackClient
from lerobot_teleoperator_nova2_drag.config_nova2_drag import Nova2DragConfig

CONNECT_TIMEOUT_S = 2.0


class Nova2Drag(Teleoperator):
    config_class = Nova2DragConfig
    name = "nova2_drag"

    def __init__(self, config: Nova2DragConfig):
        super().__init__(config)
        self.config = config
        sets = list(config.overrides)
        for key, value in (("address", config.address), ("feedback_port", config.feedback_port)):
            if value is not None:
                sets.append(f"robot.{key}={value}")
        self.deployment = load_config(config.config, sets)
        features = self.deployment.policy.features
        self.layout, self.action_dim = features.action_layout, features.action_dim
        self.action_names = action_names(self.layout, self.action_dim)
        r = self.deployment.robot
        self.kinematics = Nova2Kinematics(r.tool_offset, r.joint_limits_rad)
        self.feedback: FeedbackClient | None = None
        self.gripper = float(config.initial_gripper)
        self.presses = 0
        self._jaw: int | None = None  # the jaw button in the last packet (None: no packet yet)

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(self.action_names, float)

    @property
    def feedback_features(self) -> dict:
        return {}

    @property
    def is_connected(self) -> bool:
        return self.feedback is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Nothing to calibrate: the arm's encoders are absolute, the tool offset is the config's."""

    def configure(self) -> None:
        """Nothing to configure: the teleoperator only listens."""

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        r = self.deployment.robot
        self.feedback = FeedbackClient(r.address, r.feedback_port, self.config.stale_s, r.connect_timeout_s)
        self._jaw = None
        self.feedback.add_listener(self._on_packet)
        self.feedback.start()
        try:
            self.feedback.wait_for_packet(CONNECT_TIMEOUT_S)
        except BaseException:
            self.feedback.stop()
            self.feedback = None
            raise

    def _on_packet(self, record) -> None:
        """Each press of the jaw button (a rising edge: a level or a pulse alike) toggles the gripper command; a
        button already held in the first packet is not a press."""
        pressed = int(record["JawButtonSignal"])
        if pressed and self._jaw == 0:
            self.gripper = 0.0 if self.gripper >= 0.5 else 1.0
            self.presses += 1
        self._jaw = pressed

    def joints(self) -> np.ndarray:
        """The measured joints (rad) of the newest valid packet; raises when the feedback is lost or stale."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        if self.feedback.lost_reason:
            raise ConnectionError(self.feedback.lost_reason)
        stale = self.feedback.stale  # first: packets waiting in the socket count (LeRobot's loop may hold the GIL)
        record, _ = self.feedback.latest()
        if record is None or stale:
            raise TimeoutError(f"nova2_drag: no valid feedback packet for {self.feedback.age_s():.3f} s")
        return np.radians(np.asarray(record["QActual"], dtype=float))

    def get_action(self) -> dict:
        vector = absolute_action(self.layout, self.action_dim, self.kinematics, self.joints(), self.gripper)
        return dict(zip(self.action_names, vector.tolist()))

    def send_feedback(self, feedback: dict) -> None:
        """No force feedback: the hand feels the arm itself."""

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        self.feedback.stop()
        self.feedback = None
