"""A capture thread per camera: the newest frame with its timestamp, and stall detection.

Staleness is checked where a frame is used (:meth:`CameraStream.latest`) and, while the arm moves,
continuously by :class:`CameraWatchdog`, which wakes when the oldest camera's newest frame reaches
its ``stale_after_s``: a camera that vanishes is reported at its timeout, not when the next
observation is taken (up to a chunk later).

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
        self._started_ns = time.monotonic_ns()
        self.frames = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"camera-{name}")

    def start(self) -> CameraStream:
        self.camera.connect()
        self._started_ns = time.monotonic_ns()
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

    @property
    def last_frame_ns(self) -> int:
        """When the newest frame arrived (monotonic ns; 0: none yet)."""
        with self._lock:
            return self._stamp_ns

    def stale_in_ns(self, now_ns: int | None = None) -> int:
        """Nanoseconds until the newest frame (before the first: the stream's start) is older than
        ``stale_after_s``; negative once it is."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        with self._lock:
            since = self._stamp_ns if self._frame is not None else self._started_ns
        return since + int(self.stale_after_s * 1e9) - now_ns

    def stale_reason(self, now_ns: int | None = None) -> str:
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        with self._lock:
            age = (now_ns - self._stamp_ns) / 1e9 if self._frame is not None else float("inf")
        detail = f" ({self.error})" if self.error else ""
        return f"camera {self.name}: no new frame for {age:.2f} s (limit {self.stale_after_s} s){detail}"

    def latest(self) -> tuple[np.ndarray, int]:
        """(newest frame HxWx3 RGB uint8, its capture time in monotonic ns); raises CameraStalled."""
        now = time.monotonic_ns()
        with self._lock:
            frame, stamp = self._frame, self._stamp_ns
        if frame is None or (now - stamp) / 1e9 > self.stale_after_s:
            raise CameraStalled(self.stale_reason(now))
        return frame, stamp


class CameraWatchdog:
    """A thread that calls ``on_stale(reason)`` once, as soon as a stream's newest frame is older than its
    ``stale_after_s``; it sleeps until the earliest such moment (at most ``max_sleep_s``), so it costs a
    few wake-ups a second, not one per servo tick."""

    def __init__(self, streams, on_stale, max_sleep_s: float = 0.1):
        self.streams = list(streams)
        self.on_stale = on_stale
        self.max_sleep_s = max_sleep_s
        self.fired: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="camera-watchdog")

    def start(self) -> CameraWatchdog:
        if self.streams:
            self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)

    def _run(self) -> None:
        delay = 0.0
        while not self._stop.wait(delay):
            now = time.monotonic_ns()
            stale_in = [(s.stale_in_ns(now), s) for s in self.streams]
            late = [s for left, s in stale_in if left < 0]
            if late:
                self.fired = late[0].stale_reason(now)
                self.on_stale(self.fired)
                return
            # just past the earliest deadline (a frame arriving meanwhile moves it on)
            delay = min(self.max_sleep_s, min(left for left, _ in stale_in) / 1e9 + 1e-4)
