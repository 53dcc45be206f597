"""Synthetic cameras: frames rendered from the simulated arm, behind LeRobot's Camera interface.

The front view projects the arm's joint chain (from the kinematics) onto the base x-z plane;
the wrist view draws a table grid seen from the tool frame, so both change when the arm moves.
With ``calibration_board`` set they render the calibration scene (drivers/mock/scene.py) instead.
``find_cameras`` lists the mock's cameras as `nova-uad calibrate cameras --mock` shows them: each
is the source ``synthetic`` and renders the view of the role it is bound to.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin
from lerobot.cameras.camera import Camera
from lerobot.cameras.configs import CameraConfig

MOCK_CAMERAS = 2  # what the sim config uses: front and wrist


@CameraConfig.register_subclass("nova_uad_synthetic")
@dataclass
class SyntheticCameraConfig(CameraConfig):
    view: str = "front"  # front | wrist
    # "" (or False): the arm scene; "mounted" (or True): the checkerboard fixed on the table for the wrist view,
    # held by the gripper for the front view; "waved": a hand waves it in front of the camera.
    calibration_board: str | bool = ""


class SyntheticCamera(Camera):
    def __init__(self, config: SyntheticCameraConfig, joints_source, kinematics):
        super().__init__(config)
        self.config = config
        self.joints_source = joints_source  # callable -> q (rad)
        self.kinematics = kinematics
        self._connected = False
        self._last_ns = 0
        self.stalled = False  # fault injection: stop delivering
        self._lock = threading.Lock()

    @property
    def is_connected(self) -> bool:
        return self._connected

    @staticmethod
    def find_cameras() -> list[dict]:
        return [{"id": "synthetic", "name": f"nova-uad mock camera {i}", "type": "synthetic"}
                for i in range(MOCK_CAMERAS)]  # fmt: skip

    def connect(self, warmup: bool = True) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def read(self) -> np.ndarray:
        q = np.asarray(self.joints_source(), dtype=float)
        if self.config.calibration_board:
            from drivers.mock.scene import render_board_view

            scene = "waved" if self.config.calibration_board == "waved" else "mounted"
            return render_board_view(self.config.view, scene, q, self.kinematics, self.width or 224, self.height or 224)
        return self.render_front(q) if self.config.view == "front" else self.render_wrist(q)

    def async_read(self, timeout_ms: float = 200) -> np.ndarray:
        if not self._connected:
            raise ConnectionError("synthetic camera not connected")
        period = 1.0 / (self.fps or 30)
        with self._lock:
            wait = self._last_ns / 1e9 + period - time.monotonic()
            if self.stalled or wait > timeout_ms / 1000:
                time.sleep(timeout_ms / 1000)
                raise TimeoutError("no synthetic frame")
            if wait > 0:
                time.sleep(wait)
            self._last_ns = time.monotonic_ns()
        return self.read()

    def read_latest(self, max_age_ms: int = 500) -> np.ndarray:
        return self.read()

    def _joint_points(self, q: np.ndarray) -> np.ndarray:
        model, data = self.kinematics.model, self.kinematics.data
        pin.framesForwardKinematics(model, data, q)
        points = [data.oMi[j].translation for j in range(1, model.njoints)]
        return np.array([np.zeros(3), *points, self.kinematics.fk(q).translation])

    def render_front(self, q: np.ndarray) -> np.ndarray:
        w, h = self.width or 224, self.height or 224
        img = np.full((h, w, 3), 235, np.uint8)
        scale = min(w, h) / 1.6
        pts = self._joint_points(q)
        uv = np.stack([w / 2 + pts[:, 0] * scale + pts[:, 1] * scale * 0.4, h * 0.9 - pts[:, 2] * scale], 1)
        cv2.line(img, (0, int(h * 0.9)), (w, int(h * 0.9)), (120, 120, 120), 2)
        for a, b in zip(uv[:-1], uv[1:]):
            cv2.line(img, tuple(int(v) for v in a), tuple(int(v) for v in b), (40, 70, 200), max(2, w // 60))
        cv2.circle(img, tuple(int(v) for v in uv[-1]), max(3, w // 40), (220, 60, 40), -1)
        return img

    def render_wrist(self, q: np.ndarray) -> np.ndarray:
        w, h = self.width or 224, self.height or 224
        img = np.full((h, w, 3), 60, np.uint8)
        tool = self.kinematics.fk(q)
        focal = 0.8 * w
        grid = np.array([[x, y, 0.0] for x in np.linspace(-0.6, 0.6, 13) for y in np.linspace(-0.6, 0.6, 13)])
        cam = (grid - tool.translation) @ tool.rotation  # points in the tool frame
        for p in cam[cam[:, 2] > 0.02]:
            u, v = w / 2 + focal * p[0] / p[2], h / 2 + focal * p[1] / p[2]
            if 0 <= u < w and 0 <= v < h:
                cv2.circle(img, (int(u), int(v)), 3, (200, 220, 80), -1)
        return img
