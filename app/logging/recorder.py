"""One Rerun recording per episode, written by its own thread.

Other threads hand records to a bounded queue and never wait: when the logger falls behind, new
records are dropped and counted (``dropped``). Everything is on the ``episode`` timeline
(seconds since the episode started). Entities:

* ``cameras/<name>``: JPEG-encoded frames;
* ``joints/actual/jN``, ``joints/commanded/jN`` (rad); ``tool/position`` (m);
* ``actions/<kind>/dN``: every released action by kind (urgent, tail, ghost), at its release time,
  on the ``action_index`` timeline; ``actions/executed/dN``: the action being executed;
* ``latency/aal_ms``, ``latency/dbl_ms``, ``latency/wait_ms`` per chunk; ``events``: stops and warnings;
* ``episode/parameters``: mode and parameters.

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

QUEUE_DEPTH = 256
FLUSH_EVERY_S = 1.0
FLUSH_TIMEOUT_S = 5.0
CLOSE_TIMEOUT_S = 10.0  # for the writer thread to drain the queue


def blueprint(camera_names: list[str]) -> rrb.Blueprint:
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*[rrb.Spatial2DView(origin=f"cameras/{n}", name=n) for n in camera_names] or [rrb.Spacer()]),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="joints", name="joints: actual and commanded (rad)"),
                rrb.TimeSeriesView(origin="actions", name="actions: urgent / tail / ghost / executed"),
                rrb.TimeSeriesView(origin="latency", name="latency per chunk (ms)"),
            ),
            rrb.Vertical(
                rrb.TextDocumentView(origin="episode/parameters", name="parameters"),
                rrb.TextLogView(origin="events", name="events"),
            ),
            column_shares=[2, 3, 1],
        ),
        collapse_panels=True,
    )


class EpisodeRecorder:
    def __init__(self, path: Path, episode_id: str, camera_names: list[str], start_ns: int, jpeg_quality: int = 80):
        self.path = Path(path)
        self.start_ns = start_ns
        self.jpeg_quality = jpeg_quality
        self.dropped = 0
        self.written = 0
        self.error: str | None = None
        self._queue: queue.Queue = queue.Queue(maxsize=QUEUE_DEPTH)
        self._rec = rr.RecordingStream("nova-uad", recording_id=episode_id)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec.save(str(self.path), default_blueprint=blueprint(camera_names))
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

    def tool(self, stamp_ns: int, position: np.ndarray) -> None:
        self._put(("tool", stamp_ns, position))

    def actions(self, stamp_ns: int, kind: str, actions: np.ndarray, first_index: int) -> None:
        self._put(("actions", stamp_ns, kind, np.array(actions), first_index))

    def executed(self, stamp_ns: int, action: np.ndarray, kind: str) -> None:
        self._put(("executed", stamp_ns, np.array(action), kind))

    def latency(self, stamp_ns: int, aal_ms: float, dbl_ms: float, wait_ms: float) -> None:
        self._put(("latency", stamp_ns, aal_ms, dbl_ms, wait_ms))

    def event(self, stamp_ns: int, text: str, level: str = "INFO") -> None:
        self._put(("event", stamp_ns, text, level))

    def parameters(self, text: str) -> None:
        self._put(("parameters", 0, text))

    # ---------------------------------------------------------------- writer thread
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
        elif kind == "tool":
            rec.log("tool/position", rr.Points3D([item[2]]))
        elif kind == "actions":
            _, _, label, actions, first = item
            for i, row in enumerate(actions):
                rec.set_time("action_index", sequence=first + i)
                for d, v in enumerate(row):
                    rec.log(f"actions/{label}/d{d}", rr.Scalars(float(v)))
            rec.disable_timeline("action_index")
        elif kind == "executed":
            _, _, action, label = item
            for d, v in enumerate(action):
                rec.log(f"actions/executed/d{d}", rr.Scalars(float(v)))
            rec.log("actions/executed/kind", rr.TextLog(label))
        elif kind == "latency":
            _, _, aal, dbl, wait = item
            rec.log("latency/aal_ms", rr.Scalars(aal))
            rec.log("latency/dbl_ms", rr.Scalars(dbl))
            rec.log("latency/wait_ms", rr.Scalars(wait))
        elif kind == "event":
            rec.log("events", rr.TextLog(item[2], level=item[3]))
        elif kind == "parameters":
            rec.log("episode/parameters", rr.TextDocument(item[2], media_type="text/markdown"), static=True)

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
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=CLOSE_TIMEOUT_S)
        self._thread.join(timeout=CLOSE_TIMEOUT_S)
        try:
            self._rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            self._rec.disconnect()
        except Exception as exc:
            self.error = self.error or f"recording {self.path}: {exc}"
