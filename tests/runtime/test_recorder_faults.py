"""The Rerun writer thread under a failing disk: the error is reported, producers and close() never hang."""

import threading
import time

from app.logging import recorder as recorder_module
from app.logging.recorder import QUEUE_DEPTH, EpisodeRecorder


def test_a_failing_flush_is_reported_and_close_returns(tmp_path, monkeypatch):
    monkeypatch.setattr(recorder_module, "FLUSH_EVERY_S", 0.0)  # flush after every record
    rec = EpisodeRecorder(tmp_path / "episode-x.rrd", "x", ["wrist"], time.monotonic_ns())

    def disk_gone(**_):
        raise RuntimeError("No space left on device")

    rec._rec.flush = disk_gone
    rec.event(time.monotonic_ns(), "first")
    deadline = time.monotonic() + 5
    while rec.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert rec.error is not None and "No space left on device" in rec.error
    for i in range(3 * QUEUE_DEPTH):  # producers go on after the failure; they never wait
        rec.event(time.monotonic_ns(), f"event {i}")
    closing = threading.Thread(target=rec.close, daemon=True)
    closing.start()
    closing.join(timeout=15)
    assert not closing.is_alive(), "close() blocked on the writer thread's full queue"
