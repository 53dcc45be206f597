"""The gripper's own thread: the newest target in a slot, the newest status out; never blocks control.

Any exception in the thread ends it with a one-line ``error``, which the servo loop's watchdogs
turn into a faulted controlled stop.
"""

from __future__ import annotations

import threading

from drivers.gripper.base import GripperFault, GripperTimeout

MIN_CHANGE = 0.02  # fraction of the stroke worth a new command
STATUS_EVERY_S = 0.1
STALE_MARGIN_S = 0.001  # checked just after the newest status goes stale


class GripperWorker:
    def __init__(self, gripper, initial_position: float = 1.0):
        self.gripper = gripper
        self.position = initial_position
        self.error: str | None = None
        self._target: float | None = None
        self._sent: float | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="gripper")

    def start(self) -> GripperWorker:
        on_bus_error = getattr(self.gripper, "on_bus_error", None)
        if on_bus_error is not None:  # a failed bus is reported at once, not at the next status poll
            on_bus_error(self._wake.set)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2)

    def set_target(self, fraction_open: float) -> None:
        self._target = min(max(fraction_open, 0.0), 1.0)
        self._wake.set()

    def _next_check_s(self) -> float:
        """Until the next status poll: STATUS_EVERY_S, or sooner when the newest status goes stale before then
        (a silent bus is reported at its timeout, not up to a poll later)."""
        stale_in = getattr(self.gripper, "stale_in_s", lambda: None)()
        return STATUS_EVERY_S if stale_in is None else min(STATUS_EVERY_S, stale_in + STALE_MARGIN_S)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self._next_check_s())
            self._wake.clear()
            try:
                target = self._target
                if target is not None and (self._sent is None or abs(target - self._sent) >= MIN_CHANGE):
                    status = self.gripper.move(target)
                    self._sent = target
                elif hasattr(self.gripper, "status"):
                    status = self.gripper.status()
                else:
                    continue
                if status is not None:
                    self.position = status.position
            except (GripperTimeout, GripperFault) as exc:
                self.error = f"gripper: {_first_line(exc)}"
                return
            except Exception as exc:  # bus-off, a garbled frame, a driver bug: never a silent death
                self.error = f"gripper: {type(exc).__name__}: {_first_line(exc)}"
                return


def _first_line(exc: BaseException) -> str:
    return str(exc).strip().split("\n", 1)[0]
