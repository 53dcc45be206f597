"""Absolute actions one at a time (a LeRobot robot's ``send_action``, a replayed dataset) into a servo session.

Each action reaches the controller process the way a policy's released action does, so it takes the
same path to the arm: IK, the Ruckig streamer (velocity, acceleration and jerk limits), the safety
checker (joint limits, workspace box, jump and speed checks) and every watchdog of the servo loop,
ending in a controlled stop and ``Stop()`` on any fault. Actions are grouped into chunks of
``policy.executed_actions``, each released one action at a time as it arrives, so that the servo loop
keeps the pace while the next action is on its way and brakes to rest when none comes.

The stream keeps ``LEAD_ACTIONS`` actions in hand before it starts (and after it ran dry), for at
most ``LEAD_ACTIONS`` action periods: an action that arrived just after the servo loop's action
clock needed it would otherwise make the arm slow down for every action the caller sends on its
own clock. That is the stream's latency. With the next action in hand each one is passed through
towards it; the last one sent (nothing after it) is a target the arm stops at.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from app.servo.interfaces import ReleaseTimes

LEAD_ACTIONS = 2


class StreamedChunk:
    """A chunk whose actions arrive one by one: a PublishedChunk a servo session publishes from."""

    model_actions = None  # no model-space actions (RTC's left-over): nothing here is a policy's output
    streamed = True  # nothing is computed for the actions not yet sent: each one is planned to stop at its
    # target unless the next is already there (the stream's lead keeps it there while actions keep coming)

    def __init__(self, chunk_id: int, size: int):
        self.chunk_id, self.size = chunk_id, size
        self.num_urgent = size  # every action is final when it arrives
        self.times = ReleaseTimes()
        self._actions: list[np.ndarray] = []
        self._listeners: list = []
        self._lock = threading.Lock()

    @property
    def count(self) -> int:
        return len(self._actions)

    def add_listener(self, listener) -> None:
        with self._lock:
            self._listeners.append(listener)
            ready = bool(self._actions)
        if ready:
            listener(self)

    def snapshot(self) -> tuple[np.ndarray | None, str | None]:
        with self._lock:
            return (np.array(self._actions) if self._actions else None), None

    def append(self, actions: list[np.ndarray]) -> None:
        with self._lock:
            self._actions.extend(actions)
            self.times.urgent_release_ns = self.times.tail_release_ns = time.monotonic_ns()
            listeners = list(self._listeners)
        for listener in listeners:
            listener(self)


class StreamStopped(RuntimeError):
    """The servo session ended (a fault, a stop request): no action is accepted any more."""


class ActionStream:
    """Feeds absolute actions (in the config's action layout) to a running servo session, in order."""

    def __init__(self, session, per_chunk: int, action_period_s: float, reference):
        """``reference()`` gives the joints a new chunk starts from (absolute actions do not use it, but every
        chunk carries one); ``per_chunk`` is policy.executed_actions."""
        self.session, self.per_chunk, self.period_s = session, per_chunk, action_period_s
        self.reference = reference
        self.pushed = 0  # actions handed to the session
        self._held: list[np.ndarray] = []  # actions kept back until LEAD_ACTIONS are in hand
        self._held_since = 0.0
        self._chunk: StreamedChunk | None = None
        self._next_id = 1
        self._lock = threading.Lock()

    def executed(self) -> int:
        return self.session.progress()[2]

    def _check_running(self) -> None:
        if self.session.finished.is_set():
            raise StreamStopped(f"the arm stopped: {self.session.stop_reason}")

    def push(self, action: np.ndarray, timeout_s: float = 5.0) -> None:
        """Queue one action; waits while more than one chunk's worth is queued ahead of the arm (the caller is
        paced to the action rate). Raises StreamStopped once the session has ended, TimeoutError if the arm
        does not take actions any more."""
        action = np.asarray(action, dtype=float)
        deadline = time.monotonic() + timeout_s
        with self._lock:
            while self.pushed + len(self._held) - self.executed() >= self.per_chunk:
                self._check_running()
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no action executed for {timeout_s} s: the servo loop does not take actions")
                time.sleep(self.period_s / 10)
            self._check_running()
            if not self._held and self.pushed == self.executed():
                self._held_since = time.monotonic()  # ran dry (or first action): gather a lead again
                timer = threading.Timer(LEAD_ACTIONS * self.period_s, self._release_held)
                timer.daemon = True
                timer.start()  # what is held is sent after the lead time even if nothing more comes
            self._held.append(action)
            if len(self._held) > LEAD_ACTIONS or time.monotonic() - self._held_since > LEAD_ACTIONS * self.period_s:
                self._release()

    def flush(self) -> None:
        """Hand over the actions still held back (the last ones of a replay)."""
        with self._lock:
            self._check_running()
            self._release()

    def _release_held(self) -> None:
        with self._lock:
            if self._held and not self.session.finished.is_set():
                self._release()

    def drained(self) -> bool:
        """Every action pushed has started."""
        return not self._held and self.executed() >= self.pushed

    def _release(self) -> None:
        while self._held:
            if self._chunk is None or self._chunk.count >= self._chunk.size:
                self._chunk = StreamedChunk(self._next_id, self.per_chunk)
                self._next_id += 1
                self.session.offer_chunk(self._chunk, self.reference(), time.monotonic_ns())
            room = self._chunk.size - self._chunk.count
            part, self._held = self._held[:room], self._held[room:]
            self._chunk.append(part)
            self.pushed += len(part)
