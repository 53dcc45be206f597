"""Stops and jerk of the commanded joints on scripted tick streams."""

import numpy as np
import pytest

from app.runtime.smoothness import smoothness, speeds_at_action_start
from app.runtime.timeline import ExecutedAction

T_S = 0.008
T_ACT = 0.05
MS = 1_000_000


def ticks(n):
    return [int((1 + i * T_S) * 1e9) for i in range(n)]  # 0 means "no start tick"


def test_constant_speed_has_no_stops_and_no_jerk():
    q = [np.full(6, 0.1 * i * T_S) for i in range(200)]
    fig = smoothness(ticks(200), q, [], T_S, T_ACT)
    assert fig.stops_inside_chunks == fig.stops_at_boundaries == 0
    assert fig.mean_sq_jerk_rad2_s6 == pytest.approx(0, abs=1e-9)
    assert fig.time_in_motion_s == pytest.approx(197 * T_S)


def test_stops_classified_by_the_chunks_around_them():
    # move, stand 5 ticks (inside chunk 0), move, stand 5 ticks (between chunks 0 and 1), move, final stop
    speed = [0.2] * 40 + [0.0] * 5 + [0.2] * 40 + [0.0] * 5 + [0.2] * 40 + [0.0] * 30
    q = [np.zeros(6)]
    for v in speed:
        q.append(q[-1] + np.array([v * T_S, 0, 0, 0, 0, 0]))
    t = ticks(len(q))
    executed = [ExecutedAction(0, 0, 0, "urgent", start_ns=t[0]), ExecutedAction(0, 1, 0, "tail", start_ns=t[60]),
                ExecutedAction(1, 0, 0, "tail", start_ns=t[100])]  # fmt: skip
    fig = smoothness(t, q, executed, T_S, T_ACT)
    assert (fig.stops_inside_chunks, fig.stops_at_boundaries) == (1, 1)  # the final stop is not counted
    assert fig.mean_sq_jerk_rad2_s6 > 0


def test_a_single_slow_tick_is_no_stop():
    speed = [0.2] * 40 + [0.0] + [0.2] * 40
    q = [np.zeros(6)]
    for v in speed:
        q.append(q[-1] + np.array([v * T_S, 0, 0, 0, 0, 0]))
    fig = smoothness(ticks(len(q)), q, [], T_S, T_ACT)
    assert fig.stops_inside_chunks + fig.stops_at_boundaries == 0


def test_speed_at_action_start_per_chunk():
    q = [np.full(6, 0.0)] + [np.array([0.1 * T_S * i, 0, 0, 0, 0, 0]) for i in range(1, 100)]
    t = ticks(100)
    executed = [ExecutedAction(c, i, 0, "tail", start_ns=t[10 + 40 * c + 5 * i]) for c in range(2) for i in range(3)]
    assert speeds_at_action_start(t, q, executed, 2, T_S) == pytest.approx([0.1, 0.1])
