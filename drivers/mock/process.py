"""The controller mock in a child process, with its fault-injection API over a pipe.

End-to-end tests and `make run` use it so the mock's 8 ms feedback loop does not share a GIL
with the application under test.
"""

from __future__ import annotations

import multiprocessing as mp
import os

from drivers.mock.controller import MockController, MockSettings


def _serve(settings: MockSettings, conn) -> None:
    if settings.realtime_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.realtime_priority))
        except OSError:
            pass  # runs with normal scheduling; the bench says what the controller process got
    mock = MockController(settings).start()
    conn.send((mock.dashboard_port, mock.feedback_port, mock.motion_port))
    try:
        while True:
            message = conn.recv()
            if message is None:
                break
            name, args = message
            try:
                conn.send(("ok", getattr(mock, name)(*args)))
            except Exception as exc:  # reported to the caller
                conn.send(("error", repr(exc)))
    except (EOFError, KeyboardInterrupt):
        pass
    finally:
        mock.stop()


class MockProcess:
    def __init__(self, settings: MockSettings | None = None):
        self.settings = settings or MockSettings()
        self._proc = None
        self._conn = None
        self.dashboard_port = self.feedback_port = self.motion_port = 0

    def start(self) -> MockProcess:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(self.settings, child), daemon=True, name="nova-uad-mock")
        self._proc.start()
        if not self._conn.poll(60):
            self._proc.kill()
            raise RuntimeError("the mock controller process did not start")
        self.dashboard_port, self.feedback_port, self.motion_port = self._conn.recv()
        return self

    def call(self, method: str, *args):
        """Run a MockController method (fault injection, set_joints, ...) in the child."""
        self._conn.send((method, args))
        status, value = self._conn.recv()
        if status != "ok":
            raise RuntimeError(f"mock {method}: {value}")
        return value

    def stop(self) -> None:
        if self._proc is None:
            return
        try:
            self._conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        self._proc.join(5)
        if self._proc.is_alive():
            self._proc.kill()
        self._proc = None

    def kill(self) -> None:
        """Kill the mock outright (a controller that disappears)."""
        if self._proc is not None:
            self._proc.kill()
            self._proc.join(5)
            self._proc = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
