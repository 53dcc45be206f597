"""The inference engine: observation in, released actions out, as early as each is ready.

One worker thread (and, on a GPU, its own CUDA stream) runs one chunk at a time. A
:class:`ChunkHandle` exposes the urgent actions as soon as K denoising steps are done and the
tail when all N are; everything is in robot units (through LeRobot's pi0.5 post-processor) and
checked finite before release. Modes:

* ``vanilla``: N steps (``uad.num_steps``), everything released at the end;
* ``n1``: one step;
* ``uad``: N, K, U, TR on/off, GAC on/off;
* ``rtc``: LeRobot's RTC guidance (``predict_action_chunk`` with the inference delay in actions
  and the previous chunk's left-over actions, in model space, as LeRobot's RTC runtime passes
  them).
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from app.config import Config
from app.errors import InferenceError
from app.policy.gac import ghost_action_correction
from app.policy.uad import ChunkTimes, UADSchedule, sample_chunk

if TYPE_CHECKING:  # the sleeping stand-in imports this module without LeRobot
    from app.policy.loading import LoadedPolicy


@dataclass(frozen=True)
class EngineSettings:
    mode: str
    schedule: UADSchedule
    ghost_correction: bool
    executed_actions: int
    action_representation: str
    action_frame: str = "base"

    @classmethod
    def from_config(cls, cfg: Config, num_urgent: int | None = None) -> EngineSettings:
        u = cfg.uad
        if u.mode == "uad":
            count = num_urgent if num_urgent is not None else u.num_urgent
            if count == "auto":
                raise ValueError("uad.num_urgent is 'auto': resolve it (tune-u) before building the engine")
            schedule = UADSchedule(u.num_steps, u.urgent_steps, int(count), reconcile=u.reconcile)
        elif u.mode == "n1":
            schedule = UADSchedule.vanilla(1)
        else:
            schedule = UADSchedule.vanilla(u.num_steps)
        return cls(
            mode=u.mode,
            schedule=schedule,
            ghost_correction=u.mode == "uad" and u.ghost_correction,
            executed_actions=cfg.policy.executed_actions,
            action_representation=cfg.policy.action_representation,
            action_frame=cfg.policy.action_frame,
        )


class ChunkHandle:
    """One chunk in flight. Thread-safe; ``wait_*`` raise :class:`InferenceError` on failure."""

    streamed = False  # the actions not yet released are being computed (the tail)

    def __init__(self, chunk_id: int, num_urgent: int):
        self.chunk_id = chunk_id
        self.num_urgent = num_urgent
        self.times = ChunkTimes(start_ns=time.monotonic_ns())
        self.model_actions: torch.Tensor | None = None  # [H, A] before post-processing (RTC left-over)
        self.ghost: np.ndarray | None = None
        self._urgent: np.ndarray | None = None
        self._all: np.ndarray | None = None
        self._error: BaseException | None = None
        self._cond = threading.Condition()
        self._listeners: list = []

    def add_listener(self, listener) -> None:
        """Call ``listener(handle)`` on every release and on failure (now, if something is already there);
        the controller process's feeder publishes released actions this way, without polling."""
        with self._cond:
            self._listeners.append(listener)
            ready = self._urgent is not None or self._error is not None
        if ready:
            listener(self)

    # -- worker side
    def _notify(self) -> None:
        for listener in list(self._listeners):
            listener(self)

    def _release_urgent(self, actions: np.ndarray) -> None:
        with self._cond:
            self._urgent = actions
            self._cond.notify_all()
        self._notify()

    def _release_all(self, actions: np.ndarray) -> None:
        with self._cond:
            if self._urgent is None:
                self._urgent = actions[: self.num_urgent]
            self._all = actions
            self._cond.notify_all()
        self._notify()

    def _fail(self, error: BaseException) -> None:
        with self._cond:
            self._error = error
            self._cond.notify_all()
        self._notify()

    # -- consumer side
    def _wait(self, ready, timeout: float | None):
        with self._cond:
            if not self._cond.wait_for(lambda: ready() or self._error is not None, timeout):
                raise InferenceError(f"chunk {self.chunk_id}: not ready after {timeout} s")
            if self._error is not None:
                raise InferenceError(f"chunk {self.chunk_id}: {self._error}") from self._error

    def wait_urgent(self, timeout: float | None = None) -> np.ndarray:
        """The U urgent actions [U, A] (for U = 0, blocks until the whole chunk is done)."""
        self._wait(lambda: self._urgent is not None, timeout)
        return self._urgent

    def wait_all(self, timeout: float | None = None) -> np.ndarray:
        """The whole chunk [H, A], urgent actions as released, tail refined (and GAC-corrected)."""
        self._wait(lambda: self._all is not None, timeout)
        return self._all

    def available(self) -> int:
        """How many leading actions of the chunk can be executed now."""
        with self._cond:
            if self._all is not None:
                return len(self._all)
            return 0 if self._urgent is None else len(self._urgent)

    def snapshot(self) -> tuple[np.ndarray | None, str | None]:
        """(the actions available now, whole chunk or urgent only; or None) and the failure, if any."""
        with self._cond:
            error = None if self._error is None else f"chunk {self.chunk_id}: {self._error}"
            return (self._all if self._all is not None else self._urgent), error

    @property
    def done(self) -> bool:
        with self._cond:
            return self._all is not None or self._error is not None


class InferenceEngine:
    def __init__(self, loaded: LoadedPolicy, settings: EngineSettings, layout):
        self.loaded = loaded
        self.settings = settings
        self.layout = layout
        policy = loaded.policy
        self.device = next(policy.parameters()).device
        if settings.mode == "rtc":
            from lerobot.policies.rtc.configuration_rtc import RTCConfig

            policy.config.rtc_config = RTCConfig(enabled=True, execution_horizon=settings.executed_actions)
        else:
            policy.config.rtc_config = None
        policy.init_rtc_processor()
        self._stream = torch.cuda.Stream(self.device) if self.device.type == "cuda" else None
        self._jobs: queue.Queue = queue.Queue(maxsize=1)
        self._next_id = 0
        self._closed = False
        self._worker = threading.Thread(target=self._run, name="uad-inference", daemon=True)
        self._worker.start()

    def start_chunk(
        self,
        observation: dict,
        noise: torch.Tensor | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: torch.Tensor | None = None,
    ) -> ChunkHandle:
        """Queue one chunk. ``observation`` is a LeRobot observation dict with ``task``."""
        if self._closed:
            raise InferenceError("engine is closed")
        schedule = self.settings.schedule
        handle = ChunkHandle(self._next_id, 0 if schedule.is_vanilla else schedule.num_urgent)
        self._next_id += 1
        try:
            self._jobs.put_nowait((handle, observation, noise, inference_delay, prev_chunk_left_over))
        except queue.Full:
            raise InferenceError("a chunk is already queued; wait for it before starting another") from None
        return handle

    def close(self, timeout: float = 5.0) -> None:
        self._closed = True
        self._jobs.put(None)
        self._worker.join(timeout)

    # -- worker
    def _run(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            handle = job[0]
            try:
                if self._stream is not None:
                    with torch.cuda.stream(self._stream):
                        self._compute(*job)
                else:
                    self._compute(*job)
            except BaseException as exc:  # reported to the consumer, who stops the arm
                handle._fail(exc)

    def _postprocess(self, actions: torch.Tensor) -> np.ndarray:
        out = self.loaded.postprocessor(actions.detach().clone())
        arr = out.to(torch.float64).cpu().numpy()[0]
        if not np.all(np.isfinite(arr)):
            raise InferenceError("the model produced non-finite actions; nothing released")
        return arr

    @torch.no_grad()
    def _compute(self, handle, observation, noise, inference_delay, prev_chunk_left_over) -> None:
        settings = self.settings
        batch = self.loaded.preprocessor(observation)
        policy = self.loaded.policy
        if settings.mode == "rtc":
            actions = policy.predict_action_chunk(
                batch,
                noise=noise,
                num_steps=settings.schedule.num_steps,
                inference_delay=inference_delay,
                prev_chunk_left_over=prev_chunk_left_over,
            )
            handle.times.prefix_done_ns = handle.times.urgent_release_ns = time.monotonic_ns()
            handle.model_actions = actions[0].clone()
            released = self._postprocess(actions)
            handle.times.tail_release_ns = time.monotonic_ns()
            handle._release_all(released)
            return

        def on_urgent(urgent: torch.Tensor, times: ChunkTimes) -> None:
            released = self._postprocess(urgent)
            times.urgent_release_ns = time.monotonic_ns()
            handle._release_urgent(released)

        result = sample_chunk(policy, batch, settings.schedule, noise=noise, on_urgent=on_urgent, times=handle.times)
        handle.model_actions = result.actions[0].clone()
        chunk = self._postprocess(result.actions)
        if settings.ghost_correction and result.num_urgent > 0:
            ghost = self._postprocess(result.ghost)
            handle.ghost = ghost
            chunk = ghost_action_correction(
                chunk,
                ghost,
                result.num_urgent,
                settings.executed_actions,
                self.layout,
                settings.action_representation,
                reconcile=settings.schedule.reconcile,
                frame=settings.action_frame,
            )
        elif result.ghost is not None:
            handle.ghost = self._postprocess(result.ghost)
        handle.times.tail_release_ns = time.monotonic_ns()
        if result.num_urgent == 0:
            handle.times.urgent_release_ns = handle.times.tail_release_ns
        handle._release_all(chunk)
