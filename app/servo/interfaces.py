"""What the servo core takes in and what it offers, as declared interfaces.

A chunk reaches the servo loop as a :class:`ChunkHandle`: the engine's handle (`app.policy.engine`),
a streamed chunk (`app.runtime.action_stream`) and, inside the controller process, the shared-memory
slot (`app.servo.controller_process.SharedChunk`) all satisfy it. The conductor drives a
:class:`ServoRunner` (one episode's loop) that a :class:`ServoArm` starts.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from app.metrics.timeline import ExecutedAction
from drivers.dobot.arm import ArmState


@dataclass
class ReleaseTimes:
    """When a chunk's urgent actions and its tail were released (monotonic ns; 0: not yet)."""

    urgent_release_ns: int = 0
    tail_release_ns: int = 0


class ChunkHandle(Protocol):
    """One chunk as the servo core reads it: its actions released so far, and when they were."""

    chunk_id: int
    num_urgent: int  # the first num_urgent actions are released first (the urgent release)
    streamed: bool  # actions arrive one by one and nothing is computed for the rest (no tail in flight)
    model_actions: object | None  # model-space actions (RTC's left-over), where the handle holds them
    times: ReleaseTimes

    def snapshot(self) -> tuple[np.ndarray | None, str | None]:
        """(the actions released so far or None, the error or None)."""
        ...


class PublishedChunk(ChunkHandle, Protocol):
    """A chunk the main process publishes to the controller process as its actions are released."""

    def add_listener(self, listener: Callable[[PublishedChunk], None]) -> None:
        """Call ``listener(chunk)`` on every release and on failure (at once if something is there)."""
        ...


class Flag(Protocol):
    def is_set(self) -> bool: ...


class ServoRunner(Protocol):
    """One episode's servo loop, as the conductor drives it."""

    action_period_ns: int
    need_chunk: Flag  # set while the loop's action clock needs the next chunk
    finished: Flag
    executed: list[ExecutedAction]
    tick_ns: list[int]
    tick_q_command: list[np.ndarray]
    stop_reason: str | None
    faulted: bool
    stopped_at_rest: bool
    overruns: int
    rebases: int  # ticks after a gap that went on from the arm's measured state
    stop_started_ns: int

    @property
    def need_since_ns(self) -> int: ...

    def offer_chunk(self, handle: PublishedChunk, q_reference: np.ndarray, request_ns: int, skip: int = 0) -> None: ...

    def progress(self) -> tuple[int | None, int, int]:
        """(the executing chunk's id or None, its actions left, actions executed so far)."""
        ...

    def current_left_over(self): ...

    def chunk_reference(self, q_measured: np.ndarray) -> np.ndarray: ...

    def request_stop(self, reason: str, fault: bool = False) -> None: ...

    def stop_now(self) -> None: ...

    def join(self, timeout: float | None = None) -> None: ...

    def controller_figures(self) -> dict:
        """Where the loop ran and how it kept time (the episode result's ``controller``)."""
        ...


class ServoArm(Protocol):
    """The arm during an episode: its measured state, and the servo loop it starts."""

    def state(self) -> ArmState: ...

    def start_servo(self, recorder=None, gripper=None) -> ServoRunner: ...

    def close(self) -> None: ...
