"""The action timeline and the paper's latency figures (../shared/DESIGN.md, paper App. B).

Every executed action has the time it became available to the controller and the time it was
due. Due times follow the execution itself: the first action of an episode is due when the
episode starts, and each next one is due one action period after the previous one started,
d_{j+1} = max(d_j, a_j) + T_act, so waits shift everything after them. From that:

* AAL, average action availability latency: the mean over executed actions of max(0, a_j - d_j).
  Computation hidden behind execution does not count.
* DBL, DiT blocking latency, per inference: the part of the controller's waiting that overlaps
  that chunk's denoising, [prefix_done, tail_release]; T_VLM is everything before the first
  expert step, pre-processing included.
* Hidden computation: the chunk's denoising time that overlapped execution, not waiting.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ChunkTiming:
    chunk_id: int
    request_ns: int  # observation taken, inference started
    prefix_done_ns: int  # T_VLM ends
    urgent_release_ns: int
    tail_release_ns: int
    num_urgent: int
    step_done_ns: list[int] = field(default_factory=list)
    network_ns: int = 0  # remote inference: the link's share of the chunk's latency


@dataclass
class ExecutedAction:
    chunk_id: int
    index: int  # within its chunk
    available_ns: int
    kind: str  # urgent | tail
    # As the servo loop lived them (0 where unknown): when its action clock needed this action, the
    # tick at which it started, and when its chunk was requested.
    due_ns: int = 0
    start_ns: int = 0
    request_ns: int = 0


@dataclass
class ChunkFigures:
    chunk_id: int
    aal_ms: float
    dbl_ms: float
    wait_ms: float
    hidden_ms: float
    t_vlm_ms: float
    t_d_ms: float  # mean expert step (0 when the steps were not timed, e.g. RTC)
    actions: int
    network_ms: float = 0.0


@dataclass
class EpisodeFigures:
    aal_ms: float
    dbl_ms: float  # mean over chunks
    wait_ms: float  # total
    hidden_ms: float  # total
    actions: int
    chunks: list[ChunkFigures]
    network_ms: float = 0.0  # mean per chunk


def due_times(executed: list[ExecutedAction], start_ns: int, action_period_ns: int) -> list[int]:
    due, out = start_ns, []
    for action in executed:
        out.append(due)
        due = max(due, action.available_ns) + action_period_ns
    return out


def _overlap(a0: int, a1: int, b0: int, b1: int) -> int:
    return max(0, min(a1, b1) - max(a0, b0))


def compute_figures(
    executed: list[ExecutedAction], chunks: list[ChunkTiming], start_ns: int, action_period_ns: int
) -> EpisodeFigures:
    due = due_times(executed, start_ns, action_period_ns)
    waits = [(d, max(d, a.available_ns)) for d, a in zip(due, executed)]
    per_chunk = []
    for chunk in chunks:
        mine = [w for w, a in zip(waits, executed) if a.chunk_id == chunk.chunk_id]
        blocked = sum(_overlap(w0, w1, chunk.prefix_done_ns, chunk.tail_release_ns) for w0, w1 in waits)
        denoise = max(0, chunk.tail_release_ns - chunk.prefix_done_ns)
        total_wait = sum(w1 - w0 for w0, w1 in mine)
        per_chunk.append(
            ChunkFigures(
                chunk_id=chunk.chunk_id,
                aal_ms=total_wait / len(mine) / 1e6 if mine else 0.0,
                dbl_ms=blocked / 1e6,
                wait_ms=total_wait / 1e6,
                hidden_ms=max(0, denoise - blocked) / 1e6,
                t_vlm_ms=(chunk.prefix_done_ns - chunk.request_ns) / 1e6,
                t_d_ms=(chunk.step_done_ns[-1] - chunk.prefix_done_ns) / len(chunk.step_done_ns) / 1e6
                if chunk.step_done_ns
                else 0.0,
                actions=len(mine),
                network_ms=chunk.network_ns / 1e6,
            )
        )
    total_wait = sum(w1 - w0 for w0, w1 in waits)
    return EpisodeFigures(
        aal_ms=total_wait / len(executed) / 1e6 if executed else 0.0,
        dbl_ms=sum(c.dbl_ms for c in per_chunk) / len(per_chunk) if per_chunk else 0.0,
        wait_ms=total_wait / 1e6,
        hidden_ms=sum(c.hidden_ms for c in per_chunk),
        actions=len(executed),
        chunks=per_chunk,
        network_ms=sum(c.network_ms for c in per_chunk) / len(per_chunk) if per_chunk else 0.0,
    )


def analytic_aal_ms(t_vlm_ms: float, t_d_ms: float, n: int, k: int, u: int, s: int, t_act_ms: float) -> float:
    """The paper's model: vanilla (u = 0) (T_VLM + N T_D)/S; UAD adds the unhidden tail."""
    if u == 0 or k >= n:
        return (t_vlm_ms + n * t_d_ms) / s
    return (t_vlm_ms + k * t_d_ms + max((n - k) * t_d_ms - u * t_act_ms, 0.0)) / s
