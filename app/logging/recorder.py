"""One Rerun recording per episode, written by its own thread.

Other threads hand records to a bounded queue and never wait: when the logger falls behind, new
records are dropped and counted (``dropped``). Everything is on the ``episode`` timeline
(seconds since the episode started). Entities (action series are named after the action
layout: ``x_m y_m z_m`` translation, ``rx_rad ry_rad rz_rad`` axis-angle, ``j1_rad``... joints,
``gripper``; other dimensions ``d<i>``):

* ``cameras/<name>``: JPEG frames, sampled at ``logging.camera_rate_hz`` (each new frame of the
  camera's own stream, at most that often);
* ``joints/actual/jN``, ``joints/commanded/jN`` (rad), every 4th servo tick;
* ``tool/measured``, ``tool/commanded``: the tool position (FK of the measured and commanded
  joints) as 3-D points, and as series ``tool_position/measured/x_m``... (m);
* ``actions/executed/<name>``: each executed action at the tick it started (one row per executed
  action), ``actions/executed/kind`` urgent or tail;
* ``actions/urgent|tail|ghost/<name>``: each chunk's released actions, logged once at their
  release time, one row per chunk holding all of that part's actions (one point each);
* ``gripper/target`` (the executed actions' gripper command), ``gripper/measured`` (the
  gripper's reported opening, at the camera sampling rate);
* ``latency/aal_ms``, ``latency/dbl_ms``, ``latency/wait_ms``, ``latency/tick_delay_ms`` per
  chunk, at its tail release; ``events``: stops and warnings; ``episode/parameters``: mode and
  parameters (static).

The file is flushed every second, so a recording stays readable after a crash of the episode loop.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from app.config import ActionLayout, FeatureMapping

QUEUE_DEPTH = 256
FLUSH_EVERY_S = 1.0
FLUSH_TIMEOUT_S = 5.0
CLOSE_TIMEOUT_S = 10.0  # for the writer thread to drain the queue

SERIES = ("x_m", "y_m", "z_m")


STATE_NAMES = {
    "joint_positions": [f"joint{i}_rad" for i in range(1, 7)],
    "joint_velocities": [f"joint{i}_rad_s" for i in range(1, 7)],
    "tool_position": ["x_m", "y_m", "z_m"],
    "tool_rotation": ["rx_rad", "ry_rad", "rz_rad"],
    "gripper": ["gripper"],
}


def state_names(features: FeatureMapping) -> list[str]:
    """A name per element of observation.state (LeRobot's feature names), in order: name and unit."""
    return [name for comp in features.state for name in STATE_NAMES[comp.name]]


def action_names(layout: ActionLayout, action_dim: int) -> list[str]:
    """Series names for the action dimensions, from the layout."""
    names = [f"d{i}" for i in range(action_dim)]
    for i, name in zip(layout.translation, SERIES):
        names[i] = name
    for i, name in zip(layout.rotation, ("rx_rad", "ry_rad", "rz_rad")):
        names[i] = name
    for n, i in enumerate(layout.joints):
        names[i] = f"j{n + 1}_rad"
    for n, i in enumerate(layout.gripper):
        names[i] = "gripper" if len(layout.gripper) == 1 else f"gripper{n + 1}"
    return names


def blueprint(camera_names: list[str]) -> rrb.Blueprint:
    whole_episode = rrb.VisibleTimeRange(
        "episode", start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative()
    )
    released = [rrb.TimeSeriesView(origin=f"actions/{kind}", name=f"{kind} actions at release") for kind in
                ("urgent", "tail", "ghost")]  # fmt: skip
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                *[rrb.Spatial2DView(origin=f"cameras/{n}", name=n) for n in camera_names],
                rrb.Spatial3DView(
                    origin="tool", name="tool path: measured and commanded (m)", time_ranges=[whole_episode]
                ),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="actions/executed", name="executed actions (at their start tick)"),
                rrb.Tabs(*released, name="released actions"),
                rrb.TimeSeriesView(origin="joints", name="joints: actual and commanded (rad)"),
                rrb.TimeSeriesView(origin="tool_position", name="tool position: measured and commanded (m)"),
                rrb.TimeSeriesView(origin="gripper", name="gripper: target and measured"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="latency", name="latency per chunk (ms)"),
                rrb.TextDocumentView(origin="episode/parameters", name="parameters"),
                rrb.TextLogView(origin="events", name="events"),
            ),
            column_shares=[2, 3, 1],
        ),
        collapse_panels=True,
    )


class EpisodeRecorder:
    def __init__(self, path: Path, episode_id: str, camera_names: list[str], start_ns: int, jpeg_quality: int = 80,
                 names: list[str] | None = None, kinematics=None):  # fmt: skip
        self.path = Path(path)
        self.start_ns = start_ns
        self.jpeg_quality = jpeg_quality
        self.names = names  # action series names (action_names); None: d<i>
        self.kinematics = kinematics  # Nova2Kinematics for the tool position; None: not logged
        self._sampler: threading.Thread | None = None
        self._sampling = threading.Event()
        self.dropped = 0
        self.written = 0
        self.error: str | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_DEPTH)
        self._rec = rr.RecordingStream("nova-uad", recording_id=episode_id)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec.save(str(self.path), default_blueprint=blueprint(camera_names))
        for kind in ("urgent", "tail", "ghost"):  # a chunk's actions share one time: points, not lines
            for name in self.names or ():
                self._rec.log(f"actions/{kind}/{name}", rr.SeriesPoints(marker_sizes=2.0), static=True)
        self._thread = threading.Thread(target=self._run, daemon=True, name="rerun-logger")
        self._thread.start()

    # ---------------------------------------------------------------- producers (never block)
    def _put(self, item) -> None:
        try:
            self._queue.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def frame(self, name: str, image: np.ndarray, stamp_ns: int) -> None:
        self._put(("frame", stamp_ns, name, image))

    def joints(self, stamp_ns: int, actual: np.ndarray | None, commanded: np.ndarray | None) -> None:
        self._put(("joints", stamp_ns, actual, commanded))

    def actions(self, stamp_ns: int, kind: str, actions: np.ndarray) -> None:
        self._put(("actions", stamp_ns, kind, np.array(actions)))

    def executed(self, stamp_ns: int, action: np.ndarray, kind: str) -> None:
        self._put(("executed", stamp_ns, np.array(action), kind))

    def latency(self, stamp_ns: int, aal_ms: float, dbl_ms: float, wait_ms: float, tick_delay_ms: float = 0.0) -> None:
        self._put(("latency", stamp_ns, aal_ms, dbl_ms, wait_ms, tick_delay_ms))

    def event(self, stamp_ns: int, text: str, level: str = "INFO") -> None:
        self._put(("event", stamp_ns, text, level))

    def parameters(self, text: str) -> None:
        self._put(("parameters", 0, text))

    def gripper(self, stamp_ns: int, measured: float) -> None:
        self._put(("gripper", stamp_ns, measured))

    def sample(self, cameras: dict, gripper, rate_hz: float) -> None:
        """Log each camera's newest frame (when it is new) and the gripper's opening, ``rate_hz`` times a
        second, from a thread of its own until close()."""
        period = 1.0 / rate_hz

        def run() -> None:
            seen: dict[str, int] = {}
            next_t = time.monotonic()
            while not self._sampling.wait(max(0.0, next_t - time.monotonic())):
                next_t += period
                for name, cam in cameras.items():
                    try:
                        frame, stamp = cam.latest()
                    except Exception:  # a stalled camera is the conductor's to report, not the logger's
                        continue
                    if seen.get(name) != stamp:
                        seen[name] = stamp
                        self.frame(name, frame, stamp)
                if gripper is not None:
                    self.gripper(time.monotonic_ns(), float(gripper.position))

        self._sampler = threading.Thread(target=run, daemon=True, name="rerun-sampler")
        self._sampler.start()

    # ---------------------------------------------------------------- writer thread
    def _name(self, d: int) -> str:
        return self.names[d] if self.names is not None and d < len(self.names) else f"d{d}"

    def _time(self, stamp_ns: int) -> None:
        self._rec.set_time("episode", duration=max(0, stamp_ns - self.start_ns) / 1e9)

    def _write(self, item) -> None:
        kind, stamp = item[0], item[1]
        rec = self._rec
        self._time(stamp)
        if kind == "frame":
            _, _, name, image = item
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])  # fmt: skip
            if ok:
                rec.log(f"cameras/{name}", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        elif kind == "joints":
            _, _, actual, commanded = item
            for label, q in (("actual", actual), ("commanded", commanded)):
                if q is not None:
                    for j, v in enumerate(q):
                        rec.log(f"joints/{label}/j{j + 1}", rr.Scalars(float(v)))
            if self.kinematics is not None:
                for label, q in (("measured", actual), ("commanded", commanded)):
                    if q is not None:
                        self._tool(label, self.kinematics.fk(np.asarray(q, dtype=float)).translation)
        elif kind == "actions":
            _, _, label, actions = item
            for d in range(actions.shape[1] if actions.ndim == 2 else 0):
                rec.log(f"actions/{label}/{self._name(d)}", rr.Scalars(actions[:, d].astype(float)))
        elif kind == "executed":
            _, _, action, label = item
            for d, v in enumerate(action):
                name = self._name(d)
                rec.log(f"actions/executed/{name}", rr.Scalars(float(v)))
                if name.startswith("gripper"):
                    rec.log(f"gripper/target{name.removeprefix('gripper')}", rr.Scalars(float(v)))
            rec.log("actions/executed/kind", rr.TextLog(label))
        elif kind == "gripper":
            rec.log("gripper/measured", rr.Scalars(item[2]))
        elif kind == "latency":
            _, _, aal, dbl, wait, tick = item
            rec.log("latency/aal_ms", rr.Scalars(aal))
            rec.log("latency/dbl_ms", rr.Scalars(dbl))
            rec.log("latency/wait_ms", rr.Scalars(wait))
            rec.log("latency/tick_delay_ms", rr.Scalars(tick))
        elif kind == "event":
            rec.log("events", rr.TextLog(item[2], level=item[3]))
        elif kind == "parameters":
            rec.log("episode/parameters", rr.TextDocument(item[2], media_type="text/markdown"), static=True)

    def _tool(self, label: str, position: np.ndarray) -> None:
        self._rec.log(f"tool/{label}", rr.Points3D([position], radii=0.003))
        for name, v in zip(SERIES, position):
            self._rec.log(f"tool_position/{label}/{name}", rr.Scalars(float(v)))

    def _run(self) -> None:
        last_flush = time.monotonic()
        while True:
            item = self._queue.get()
            if item is None:
                break
            if self.error is not None:  # after a failure: drained and discarded, so that close() never waits
                self.dropped += 1
                continue
            try:
                self._write(item)
                self.written += 1
                if time.monotonic() - last_flush > FLUSH_EVERY_S:
                    self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
                    last_flush = time.monotonic()
            except Exception as exc:  # a failing disk: reported to the watchdog, never raised into control
                self.error = f"recording {self.path}: {exc}"

    def close(self) -> None:
        """Returns within about CLOSE_TIMEOUT_S + FLUSH_TIMEOUT_S whatever the writer thread or the disk do."""
        self._sampling.set()
        if self._sampler is not None:
            self._sampler.join(timeout=5)
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=CLOSE_TIMEOUT_S)
        self._thread.join(timeout=CLOSE_TIMEOUT_S)
        try:
            self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            self._rec.disconnect()
        except Exception as exc:
            self.error = self.error or f"recording {self.path}: {exc}"
