"""The Dobot Nova 2 as a LeRobot ``Robot``, on nova-uad's own control path and nothing else.

``connect()`` starts the controller process (it owns the arm's connections and runs the servo loop with
its watchdogs), enables the arm with the configured payload, opens the cameras and the gripper and
starts a servo session. ``send_action()`` queues one absolute action on that session
(:class:`app.runtime.action_stream.ActionStream`): IK, the Ruckig streamer, the safety checker and the
watchdogs, exactly as a policy's action takes them; nothing reaches the arm any other way. A fault
ends the session with a controlled stop and ``Stop()``, after which ``send_action()`` raises with the
reason. LeRobot's loop is paced to ``policy.action_rate_hz`` by ``send_action`` (use that as its fps).

Features are named after the nova-uad config's feature mapping, with units in the names:
observation.state's elements (``x_m, y_m, z_m, rx_rad, ry_rad, rz_rad, gripper`` for the default
mapping), one image per policy image key, and the action layout's dimensions, which here are
absolute: the tool pose to reach (base frame, m, axis-angle rad) or the joints (rad), and the
gripper's fraction open.

Drag teaching (``drag=True``, or ``start_drag()`` / ``stop_drag()``): the servo session is ended with its
controlled stop first (a running session faults in drag mode), then StartDrag() goes out on the
controller process's dashboard connection (the arm was enabled with the configured payload at connect,
so it neither sags nor drifts in the hand); while dragging, ``send_action`` sends nothing to the arm and
only sets the gripper's target. StopDrag() is followed by a new servo session, so every arm motion
still goes through the session and its checks.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time

import numpy as np
from lerobot.cameras.utils import make_cameras_from_configs
from lerobot.robots.robot import Robot
from lerobot.utils.errors import DeviceAlreadyConnectedError, DeviceNotConnectedError

from app.config import Config, load_config, require_calibration, validate
from app.logging.recorder import action_names, state_names
from app.runtime import BRAKE_TIMEOUT_S, ActionStream, Hardware, arm_state_at, connect_hardware, state_vector
from drivers.dobot.protocol import MODE_BACKDRIVE
from lerobot_robot_dobot_nova2.config_dobot_nova2 import DobotNova2Config

DISCONNECT_WAIT_S = BRAKE_TIMEOUT_S + 5.0  # braking, then Stop() (which may reconnect once)
STATE_AT_TIMEOUT_S = 0.025  # get_observation(at_ns): three 8 ms feedback periods for the packet after at_ns
MODE_CHANGE_TIMEOUT_S = 2.0  # the feedback shows drag mode entered or left within a few packets


def deployment_config(config: DobotNova2Config) -> Config:
    """The nova-uad config this robot drives the arm with: the named file and overrides, actions absolute."""
    sets = list(config.overrides)
    for key, value in (("address", config.address), ("dashboard_port", config.dashboard_port),
                       ("feedback_port", config.feedback_port)):  # fmt: skip
        if value is not None:
            sets.append(f"robot.{key}={value}")
    cfg = load_config(config.config, sets)
    require_calibration(cfg)
    p = cfg.policy
    features = p.features
    if config.cameras:  # LeRobot's cameras replace the config's
        features = dataclasses.replace(features, images={})
        cfg = dataclasses.replace(cfg, cameras=())
    absolute = "joint_absolute" if features.action_layout.joints else "ee_absolute"
    cfg = dataclasses.replace(
        cfg,
        policy=dataclasses.replace(p, action_representation=absolute, features=features),
        uad=dataclasses.replace(cfg.uad, mode="vanilla", ghost_correction=False),  # no chunks of a policy here
    )
    validate(cfg)
    return cfg


class DobotNova2(Robot):
    config_class = DobotNova2Config
    name = "dobot_nova2"

    def __init__(self, config: DobotNova2Config):
        super().__init__(config)
        self.config = config
        self.deployment = deployment_config(config)
        features = self.deployment.policy.features
        self.state_names = state_names(features)
        self.action_names = action_names(features.action_layout, features.action_dim)
        self.hw: Hardware | None = None
        self.session = None
        self.stream: ActionStream | None = None
        self._world = None
        self._cameras: dict = {}
        self._cfg = self.deployment  # with the mock's ports once it runs
        self.dragging = False

    @property
    def observation_features(self) -> dict:
        features: dict = dict.fromkeys(self.state_names, float)
        cameras = {c.name: c for c in self.deployment.cameras}
        for key, name in self.deployment.policy.features.images.items():
            features[key] = (cameras[name].height, cameras[name].width, 3)
        for key, cam in self.config.cameras.items():
            features[key] = (cam.height, cam.width, 3)
        return features

    @property
    def action_features(self) -> dict:
        return dict.fromkeys(self.action_names, float)

    @property
    def is_connected(self) -> bool:
        return self.hw is not None

    @property
    def is_calibrated(self) -> bool:
        return True

    def calibrate(self) -> None:
        """Absolute encoders: nothing to calibrate (camera and tool calibration: `nova-uad calibrate`)."""

    def connect(self, calibrate: bool = True) -> None:
        if self.is_connected:
            raise DeviceAlreadyConnectedError(f"{self} is already connected")
        try:
            if self.config.mock:
                from app.runtime import SimWorld

                self._world = SimWorld(self.deployment).__enter__()
                self._cfg = self._world.config()
            self.hw = connect_hardware(self._cfg)
            self._cameras = make_cameras_from_configs(self.config.cameras)
            for cam in self._cameras.values():
                cam.connect()
            self.configure()
            if self.config.drag:
                self.start_drag()
        except BaseException:
            self._close()
            raise

    def configure(self) -> None:
        """Start the servo session that every action goes through."""
        p = self._cfg.policy
        self.session = self.hw.arm.start_servo(gripper=self.hw.gripper)
        self.stream = ActionStream(self.session, p.executed_actions, 1.0 / p.action_rate_hz,
                                   lambda: self.hw.arm.state().q_rad)  # fmt: skip

    def start_drag(self) -> None:
        """End the servo session (controlled stop), then StartDrag(): the hand moves the arm from here on."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        if self.dragging:
            return
        self._end_session("drag teaching")
        self.dragging = True  # from here on, disconnect() sends StopDrag()
        self.hw.arm.start_drag()
        self._wait_for_mode(lambda mode: mode == MODE_BACKDRIVE, "enter drag mode")

    def stop_drag(self) -> None:
        """StopDrag(), then a new servo session: actions move the arm again, through every check."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        if not self.dragging:
            return
        self.hw.arm.stop_drag()
        self._wait_for_mode(lambda mode: mode != MODE_BACKDRIVE, "leave drag mode")
        self.dragging = False
        self.configure()

    def move_to_joints(self, goal) -> None:
        """The slow set-up move (a reset to the home pose) in the controller process with its watchdogs, between
        servo sessions; not while dragging."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        if self.dragging:
            raise RuntimeError("dobot_nova2: stop_drag() first (the hand holds the arm)")
        self._end_session("set-up move")
        try:
            self.hw.arm.move_to_joints(np.asarray(goal, dtype=float))
        finally:
            self.configure()

    def _end_session(self, reason: str) -> None:
        if self.session is not None:
            self.session.request_stop(reason)
            self.session.join(DISCONNECT_WAIT_S)
            if not self.session.finished.is_set():
                raise TimeoutError(f"dobot_nova2: the servo session did not end within {DISCONNECT_WAIT_S} s")
        self.session, self.stream = None, None

    def _wait_for_mode(self, wanted, what: str) -> None:
        deadline = time.monotonic() + MODE_CHANGE_TIMEOUT_S
        while not wanted((state := self.hw.arm.state()).mode):
            if time.monotonic() > deadline:
                raise ConnectionError(f"dobot_nova2: the arm did not {what} (mode {state.mode_name})")
            time.sleep(0.01)

    @property
    def stop_reason(self) -> str | None:
        """Why the servo session ended (None while it runs)."""
        return self.session.stop_reason if self.session is not None and self.session.finished.is_set() else None

    def get_observation(self, at_ns: int | None = None) -> dict:
        """The state and camera frames now; with ``at_ns`` (a recorder's frame time, monotonic) the arm's state is
        the one measured at that instant (:func:`app.runtime.episode.arm_state_at`), waiting for the packet after
        it if need be."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        arm = None
        if at_ns is not None:
            arm = arm_state_at(self.hw.arm, at_ns, STATE_AT_TIMEOUT_S)
        vector, _ = state_vector(self._cfg, self.hw, arm)
        obs: dict = {name: float(v) for name, v in zip(self.state_names, vector)}
        for key, name in self._cfg.policy.features.images.items():
            obs[key] = self.hw.cameras[name].latest()[0]
        for key, cam in self._cameras.items():
            obs[key] = cam.async_read()
        return obs

    def send_action(self, action: dict) -> dict:
        """Queue one absolute action; raises ValueError (nothing sent) for a missing or non-finite value, and
        StreamStopped once a fault or a stop has ended the session."""
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        missing = [name for name in self.action_names if name not in action]
        if missing:
            raise ValueError(f"dobot_nova2: the action lacks {', '.join(missing)} (it has {', '.join(action)})")
        vector = np.array([float(action[name]) for name in self.action_names])
        if not np.all(np.isfinite(vector)):
            raise ValueError(f"dobot_nova2: non-finite action {dict(zip(self.action_names, vector.tolist()))} "
                             "refused, nothing sent")  # fmt: skip
        if self.dragging:  # the hand moves the arm: nothing goes to it, the gripper follows the command
            gripper = self.deployment.policy.features.action_layout.gripper
            if gripper and self.hw.gripper is not None:
                self.hw.gripper.set_target(float(vector[gripper[0]]))
            return dict(zip(self.action_names, vector.tolist()))
        self.stream.push(vector, self.config.send_timeout_s)
        return dict(zip(self.action_names, vector.tolist()))

    def disconnect(self) -> None:
        if not self.is_connected:
            raise DeviceNotConnectedError(f"{self} is not connected")
        self._close()

    def _close(self) -> None:
        """Controlled stop (braking within the limits, then Stop()), then everything closed."""
        try:
            if self.session is not None:
                self.session.request_stop("disconnect")
                self.session.join(DISCONNECT_WAIT_S)
            if self.dragging and self.hw is not None:
                with contextlib.suppress(Exception):  # leave the arm held by its servo, not limp
                    self.hw.arm.stop_drag()
                self.dragging = False
        finally:
            for cam in self._cameras.values():
                with contextlib.suppress(Exception):
                    cam.disconnect()
            try:
                if self.hw is not None:
                    self.hw.close()
            finally:
                if self._world is not None:
                    self._world.__exit__(None, None, None)
                self.hw, self.session, self.stream, self._world, self._cameras = None, None, None, None, {}
