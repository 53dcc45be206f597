"""The action timeline and the paper's latency figures (../shared/DESIGN.md, paper Sec. 5.1, App. B, D).

Each executed action j carries what the servo loop lived: its availability a_j (urgent or tail
release of its chunk), its due time d_j (when the loop's action clock needed it; for the first
action of a chunk after a wait, when the loop started waiting, i.e. the chunk's request), the tick
s_j at which it started, and its chunk's request time r. From those:

* AAL, average action availability latency (Sec. 5.1: "the waiting time from requesting an
  action until it becomes available, averaged over all executed actions"):
  AAL = mean_j max(0, a_j - d_j). Computation hidden behind execution does not count.
* Tick delay, reported beside AAL and never folded into it: s_j - max(a_j, d_j), the servo tick
  quantisation (an action available between ticks starts at the next tick).
* DBL, DiT blocking latency (App. D): per inference, the part of the controller's waiting
  [d_j, max(d_j, a_j)] that overlaps that chunk's expert steps. The expert-step windows are bounded
  by the step stamps: step 1 runs from prefix_done to the first stamp, step i from the previous
  stamp (or the urgent release, when that came in between) to its own; post-processing, the ghost
  pass and GAC after the last stamp are not DiT time. T_D is the mean window length; T_VLM is
  prefix_done - r, pre-processing included.
* Hidden computation: the chunk's expert-step time that overlapped execution, not waiting.
* Tail blocking (App. C's figure for choosing U), per UAD chunk: the waiting of its tail actions,
  sum over j >= U of max(0, a_j - d_j).

The Appendix-B model these are checked against (Eq. 10 and 11 of the paper):
  vanilla  AAL = (T_VLM + N T_D) / S                                   (Eq. 10)
  UAER     AAL = (T_VLM + K T_D + max((N - K) T_D - U T_act, 0)) / S   (Eq. 11)

a_j is taken from the chunk's final timing (urgent release for j < its U, else tail release): the
servo loop stamps an action's availability from the chunk handle as it was when the chunk was
offered, and a remote chunk learns its U only with its first part. Actions without servo-loop
times (due_ns == 0, e.g. scripted tests) fall back to a reconstructed due time: the first action
is due at the start, each next one T_act after the previous started.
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
    target_q: tuple | None = None  # the joint target the action was converted to (rad); None where unknown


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
    tick_delay_ms: float = 0.0  # mean over the chunk's actions, beside AAL (not part of it)
    tail_blocking_ms: float = 0.0


@dataclass
class EpisodeFigures:
    aal_ms: float
    dbl_ms: float  # mean over chunks
    wait_ms: float  # total
    hidden_ms: float  # total
    actions: int
    chunks: list[ChunkFigures]
    network_ms: float = 0.0  # mean per chunk
    tick_delay_ms: float = 0.0  # mean over executed actions with a start tick
    tail_blocking_ms: float = 0.0  # mean over chunks with urgent actions


def availability(action: ExecutedAction, chunks: dict[int, ChunkTiming]) -> int:
    """a_j: its chunk's release of the part it belongs to; the servo loop's stamp for an unknown chunk."""
    chunk = chunks.get(action.chunk_id)
    if chunk is None:
        return action.available_ns
    return chunk.urgent_release_ns if action.index < chunk.num_urgent else chunk.tail_release_ns


def due_times(executed: list[ExecutedAction], start_ns: int, action_period_ns: int, available: list[int]) -> list[int]:
    """d_j: the servo loop's own due time where it recorded one, else reconstructed from the previous start."""
    due, out = start_ns, []
    for action, a in zip(executed, available):
        d = action.due_ns or due
        out.append(d)
        started = action.start_ns or max(d, a)
        due = started + action_period_ns
    return out


def expert_step_windows(chunk: ChunkTiming) -> list[tuple[int, int]]:
    """The DiT evaluations' time windows from the step stamps; one window up to the tail release when
    the steps were not timed (RTC, remote)."""
    if not chunk.step_done_ns:
        return [(chunk.prefix_done_ns, chunk.tail_release_ns)]
    windows, begin = [], chunk.prefix_done_ns
    for done in chunk.step_done_ns:
        if begin <= chunk.urgent_release_ns < done:  # the urgent post-processing ran before this step
            begin = chunk.urgent_release_ns
        windows.append((begin, done))
        begin = done
    return windows


def _overlap(a0: int, a1: int, b0: int, b1: int) -> int:
    return max(0, min(a1, b1) - max(a0, b0))


def compute_figures(
    executed: list[ExecutedAction], chunks: list[ChunkTiming], start_ns: int, action_period_ns: int
) -> EpisodeFigures:
    by_id = {c.chunk_id: c for c in chunks}
    available = [availability(a, by_id) for a in executed]
    due = due_times(executed, start_ns, action_period_ns, available)
    waits = [(d, max(d, a)) for d, a in zip(due, available)]
    ticks = [(a.chunk_id, a.start_ns - w1) for (_, w1), a in zip(waits, executed) if a.start_ns]
    per_chunk = []
    for chunk in chunks:
        mine = [w for w, a in zip(waits, executed) if a.chunk_id == chunk.chunk_id]
        windows = expert_step_windows(chunk)
        blocked = sum(_overlap(w0, w1, s0, s1) for w0, w1 in waits for s0, s1 in windows)
        denoise = sum(s1 - s0 for s0, s1 in windows)
        total_wait = sum(w1 - w0 for w0, w1 in mine)
        my_ticks = [t for c, t in ticks if c == chunk.chunk_id]
        tail_wait = sum(w1 - w0 for (w0, w1), a in zip(waits, executed)
                        if a.chunk_id == chunk.chunk_id and a.index >= chunk.num_urgent)  # fmt: skip
        per_chunk.append(
            ChunkFigures(
                chunk_id=chunk.chunk_id,
                aal_ms=total_wait / len(mine) / 1e6 if mine else 0.0,
                dbl_ms=blocked / 1e6,
                wait_ms=total_wait / 1e6,
                hidden_ms=max(0, denoise - blocked) / 1e6,
                t_vlm_ms=(chunk.prefix_done_ns - chunk.request_ns) / 1e6,
                t_d_ms=denoise / len(windows) / 1e6 if chunk.step_done_ns else 0.0,
                actions=len(mine),
                network_ms=chunk.network_ns / 1e6,
                tick_delay_ms=sum(my_ticks) / len(my_ticks) / 1e6 if my_ticks else 0.0,
                tail_blocking_ms=tail_wait / 1e6 if chunk.num_urgent else 0.0,
            )
        )
    total_wait = sum(w1 - w0 for w0, w1 in waits)
    uad_chunks = [c for c, t in zip(per_chunk, chunks) if t.num_urgent]
    return EpisodeFigures(
        aal_ms=total_wait / len(executed) / 1e6 if executed else 0.0,
        dbl_ms=sum(c.dbl_ms for c in per_chunk) / len(per_chunk) if per_chunk else 0.0,
        wait_ms=total_wait / 1e6,
        hidden_ms=sum(c.hidden_ms for c in per_chunk),
        actions=len(executed),
        chunks=per_chunk,
        network_ms=sum(c.network_ms for c in per_chunk) / len(per_chunk) if per_chunk else 0.0,
        tick_delay_ms=sum(t for _, t in ticks) / len(ticks) / 1e6 if ticks else 0.0,
        tail_blocking_ms=sum(c.tail_blocking_ms for c in uad_chunks) / len(uad_chunks) if uad_chunks else 0.0,
    )


def analytic_aal_ms(t_vlm_ms: float, t_d_ms: float, n: int, k: int, u: int, s: int, t_act_ms: float) -> float:
    """The paper's model: vanilla (u = 0) Eq. 10, (T_VLM + N T_D)/S; UAD Eq. 11 adds the unhidden tail."""
    if u == 0 or k >= n:
        return (t_vlm_ms + n * t_d_ms) / s
    return (t_vlm_ms + k * t_d_ms + max((n - k) * t_d_ms - u * t_act_ms, 0.0)) / s
