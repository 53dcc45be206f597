"""Smoothness of the commanded motion, from every tick's ServoJ command (issue 14).

The commands form a trajectory on the servo period T_s (each ServoJ carries t = T_s, and the
streamer advances one T_s per tick), so derivatives use T_s, not the jittery tick stamps; the
stamps only place the ticks against the executed actions' start times.

* Speed at tick i: ||q_{i+1} - q_i|| / T_s (rad/s, the commanded joints' norm).
* A stop: a run of at least ``STOP_TICKS`` ticks with speed below ``STOP_SPEED_RAD_S`` while the next
  action lies more than ``STOP_DISTANCE_RAD`` from where the arm stood: the joint target of the action
  executing at the run's last tick, or, if the arm had reached it, of the first action started after
  the run began (the one it waited for). A hold the policy asked for (the target where the arm stands)
  and the final braking (no action after it) are no stops. Actions without a joint target (records
  from before they carried one) fall back to where the command is one action period after the run.
  A stop is *at a chunk boundary* when the first action started after it belongs to another chunk
  than the last one started before it (or none started before it), otherwise *inside a chunk*.
* Mean squared jerk: the mean of ||d^3 q / dt^3||^2 (rad^2/s^6) over the ticks in motion (speed at
  or above the stop threshold).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from app.metrics.timeline import ExecutedAction

STOP_SPEED_RAD_S = 0.01
STOP_TICKS = 2
STOP_DISTANCE_RAD = 1e-3


@dataclass
class Smoothness:
    stops_inside_chunks: int
    stops_at_boundaries: int
    mean_sq_jerk_rad2_s6: float
    time_in_motion_s: float


def commanded_speeds(q_command: np.ndarray, period_s: float) -> np.ndarray:
    """Speed norm per tick (one fewer than commands)."""
    return np.linalg.norm(np.diff(q_command, axis=0), axis=1) / period_s


def _still_runs(slow: np.ndarray) -> list[tuple[int, int]]:
    """[first, last] tick indices of each run of True."""
    runs, begin = [], None
    for i, s in enumerate(slow):
        if s and begin is None:
            begin = i
        elif not s and begin is not None:
            runs.append((begin, i - 1))
            begin = None
    if begin is not None:
        runs.append((begin, len(slow) - 1))
    return runs


def _somewhere_to_go(stood, targets, executing: int, following: int, later) -> bool:
    """Whether the arm, standing at ``stood``, still had to go more than STOP_DISTANCE_RAD: to the target of
    the action ``executing`` (started at or before the run's first tick) or of the action ``following``
    (the first started after it; none: the final stop). ``later``: the command one action period after the
    run, for actions without a joint target."""
    if following >= len(targets):
        return False
    chosen = [targets[i] for i in (executing, following) if i >= 0]
    if all(t is not None for t in chosen):
        return any(float(np.linalg.norm(np.asarray(t) - stood)) > STOP_DISTANCE_RAD for t in chosen)
    return float(np.linalg.norm(later - stood)) > STOP_DISTANCE_RAD


def smoothness(
    tick_ns: list[int], q_command: list[np.ndarray], executed: list[ExecutedAction], period_s: float,
    action_period_s: float,
) -> Smoothness:  # fmt: skip
    n = min(len(tick_ns), len(q_command))
    if n < 4:
        return Smoothness(0, 0, 0.0, 0.0)
    q = np.asarray(q_command[:n], dtype=float)
    speed = commanded_speeds(q, period_s)
    lookahead = max(1, int(round(action_period_s / period_s)))
    starts = [a.start_ns for a in executed if a.start_ns]
    chunk_of_start = [a.chunk_id for a in executed if a.start_ns]
    targets = [a.target_q for a in executed if a.start_ns]
    inside = boundary = 0
    for first, last in _still_runs(speed < STOP_SPEED_RAD_S):
        if last - first + 1 < STOP_TICKS:
            continue
        stood = q[last]
        before = bisect.bisect_right(starts, tick_ns[first]) - 1
        after = bisect.bisect_right(starts, tick_ns[last])
        later = q[min(n - 1, last + 1 + lookahead)]
        if not _somewhere_to_go(stood, targets, before, before + 1, later):
            continue  # nothing further to go: a hold the policy asked for, or the final stop
        if before < 0 or after >= len(starts) or chunk_of_start[before] != chunk_of_start[after]:
            boundary += 1
        else:
            inside += 1
    jerk = np.diff(q, n=3, axis=0) / period_s**3
    # jerk sample i spans commands i..i+3: in motion when the speeds of that span are
    moving = np.minimum.reduce([speed[:-2], speed[1:-1], speed[2:]]) >= STOP_SPEED_RAD_S
    sq = np.sum(jerk**2, axis=1)[moving]
    return Smoothness(inside, boundary, float(sq.mean()) if sq.size else 0.0, float(moving.sum() * period_s))


def speeds_at_action_start(
    tick_ns: list[int], q_command: list[np.ndarray], executed: list[ExecutedAction], index: int, period_s: float
) -> list[float]:
    """Per chunk, the commanded speed at the tick where the chunk's action ``index`` started."""
    n = min(len(tick_ns), len(q_command))
    if n < 2:
        return []
    speed = commanded_speeds(np.asarray(q_command[:n], dtype=float), period_s)
    out = []
    for a in executed:
        if a.index == index and a.start_ns:
            i = bisect.bisect_left(tick_ns, a.start_ns, 0, n)
            out.append(float(speed[min(i, len(speed) - 1)]))
    return out
