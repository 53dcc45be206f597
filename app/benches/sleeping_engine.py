"""A stand-in policy for latency benchmarks: it sleeps a T_VLM and T_D shaped like the paper's.

With it, `bench latency` measures the runtime (threads, hand-over, waits), not the tiny network.
It hands out the same ChunkHandle as the real engine; its actions are small chunk-relative
moves that alternate direction from chunk to chunk, so the arm moves and comes back.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

import numpy as np

from app.config import Config
from app.policy.engine import ChunkHandle, EngineSettings, InferenceError

# The paper's real-robot shape: pi0.5's prefix and one denoising step on the GPU it was measured on.
PAPER_T_VLM_S = 0.130
PAPER_T_D_S = 0.020


class SleepingEngine:
    def __init__(
        self, cfg: Config, settings: EngineSettings, t_vlm_s: float = PAPER_T_VLM_S, t_d_s: float = PAPER_T_D_S
    ):
        self.cfg, self.settings = cfg, settings
        self.t_vlm_s, self.t_d_s = t_vlm_s, t_d_s
        self._jobs: queue.Queue = queue.Queue(maxsize=1)
        self._next_id = 0
        self._worker = threading.Thread(target=self._run, daemon=True, name="sleeping-inference")
        self._worker.start()

    def start_chunk(self, observation, noise=None, inference_delay=None, prev_chunk_left_over=None) -> ChunkHandle:
        schedule = self.settings.schedule
        handle = ChunkHandle(self._next_id, 0 if schedule.is_vanilla else schedule.num_urgent)
        self._next_id += 1
        try:
            self._jobs.put_nowait(handle)
        except queue.Full:
            raise InferenceError("a chunk is already queued; wait for it before starting another") from None
        return handle

    def close(self, timeout: float = 5.0) -> None:
        self._jobs.put(None)
        self._worker.join(timeout)

    def _chunk(self, chunk_id: int) -> np.ndarray:
        p = self.cfg.policy
        actions = np.zeros((p.chunk_size, p.features.action_dim))
        layout = p.features.action_layout
        sign = 1.0 if chunk_id % 2 == 0 else -1.0
        steps = np.arange(1, p.chunk_size + 1)[:, None]
        if layout.translation:
            actions[:, [layout.translation[0]]] = sign * 0.001 * steps  # 1 mm per action
        if layout.joints:
            actions[:, [layout.joints[0]]] = sign * 0.002 * steps
        if layout.gripper:
            actions[:, list(layout.gripper)] = 0.5 + 0.4 * sign
        return actions

    def _run(self) -> None:
        while (handle := self._jobs.get()) is not None:
            try:
                self._compute(handle)
            except RuntimeError as exc:  # a stand-in that fails (benches, tests) fails its chunk, as the engine does
                handle._fail(exc)

    def _compute(self, handle: ChunkHandle) -> None:
        schedule = self.settings.schedule
        times = handle.times
        time.sleep(self.t_vlm_s)
        times.prefix_done_ns = time.monotonic_ns()
        chunk = self._chunk(handle.chunk_id)
        handle.model_actions = chunk
        for step in range(schedule.num_steps):
            time.sleep(self.t_d_s)
            times.step_done_ns.append(time.monotonic_ns())
            if handle.num_urgent and step + 1 == schedule.urgent_steps:
                times.urgent_release_ns = time.monotonic_ns()
                handle._release_urgent(chunk[: handle.num_urgent])
        times.tail_release_ns = time.monotonic_ns()
        if not handle.num_urgent:
            times.urgent_release_ns = times.tail_release_ns
        handle._release_all(chunk)


@dataclass(frozen=True)
class SleepingStandIn:
    """What ``--sleeping-policy`` and the benches run in place of a policy: the engine above, whose T_VLM
    and T_D are known exactly (the session tunes U from them rather than by measuring)."""

    t_vlm_s: float = PAPER_T_VLM_S
    t_d_s: float = PAPER_T_D_S

    def build(self, cfg: Config, settings: EngineSettings) -> SleepingEngine:
        return SleepingEngine(cfg, settings, self.t_vlm_s, self.t_d_s)
