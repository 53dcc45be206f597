"""A capture thread per camera: the newest frame with its timestamp, and stall detection.

It drives any LeRobot ``Camera`` (``OpenCVCamera`` for V4L2 devices and video files, the
mock's ``SyntheticCamera``), so the rest of the app cannot tell real from synthetic.
"""

from __future__ import annotations

import threading
import time

import numpy as np


class CameraStalled(RuntimeError):
    """A camera that stopped delivering frames."""


def open_camera(name: str, source: str, width: int, height: int, fps: int, synthetic_factory=None):
    """A LeRobot camera for a config entry; ``synthetic`` sources come from ``synthetic_factory``."""
    if source == "synthetic":
        if synthetic_factory is None:
            raise ValueError(f"camera {name}: source 'synthetic' needs a synthetic camera factory")
        return synthetic_factory(name, width, height, fps)
    from lerobot.cameras.opencv import OpenCVCamera, OpenCVCameraConfig

    return OpenCVCamera(OpenCVCameraConfig(index_or_path=source, fps=fps, width=width, height=height))


class CameraStream:
    def __init__(self, name: str, camera, stale_after_s: float):
        self.name = name
        self.camera = camera
        self.stale_after_s = stale_after_s
        self._lock = threading.Lock()
        self._frame: np.ndarray | None = None
        self._stamp_ns = 0
        self.frames = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"camera-{name}")

    def start(self) -> CameraStream:
        self.camera.connect()
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        try:
            self.camera.disconnect()
        except Exception:  # already gone: nothing left to release
            pass

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                frame = self.camera.async_read(timeout_ms=200)
            except TimeoutError:
                continue
            except Exception as exc:  # a camera that fails is reported as stalled, not raised here
                self.error = f"camera {self.name}: {exc}"
                time.sleep(0.05)
                continue
            with self._lock:
                self._frame, self._stamp_ns = frame, time.monotonic_ns()
                self.frames += 1

    def latest(self) -> tuple[np.ndarray, int]:
        """(newest frame HxWx3 RGB uint8, its capture time in monotonic ns); raises CameraStalled."""
        with self._lock:
            frame, stamp = self._frame, self._stamp_ns
        age = (time.monotonic_ns() - stamp) / 1e9 if frame is not None else float("inf")
        if age > self.stale_after_s:
            detail = f" ({self.error})" if self.error else ""
            raise CameraStalled(f"camera {self.name}: no new frame for {age:.2f} s{detail}")
        return frame, stamp
