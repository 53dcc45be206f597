"""Stops and jerk of the commanded joints on scripted tick streams."""

import numpy as np
import pytest

from app.metrics.smoothness import smoothness, speeds_at_action_start
from app.metrics.timeline import ExecutedAction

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


def stream(speeds):
    q = [np.zeros(6)]
    for v in speeds:
        q.append(q[-1] + np.array([v * T_S, 0, 0, 0, 0, 0]))
    return q


def test_a_stop_is_judged_by_the_next_actions_joint_target():
    # move, stand 5 ticks, creep on at 0.015 rad/s (0.7 mrad in the action period after the stop), move on
    q = stream([0.2] * 40 + [0.0] * 5 + [0.015] * 20 + [0.2] * 40)
    t = ticks(len(q))
    standing = q[45]
    far = tuple(standing + np.array([0.005, 0, 0, 0, 0, 0]))  # the action it waits for: 5 mrad on
    executed = [ExecutedAction(0, 0, 0, "urgent", start_ns=t[0], target_q=tuple(standing)),
                ExecutedAction(0, 1, 0, "tail", start_ns=t[47], target_q=far)]  # fmt: skip
    assert smoothness(t, q, executed, T_S, T_ACT).stops_inside_chunks == 1
    # without joint targets the old proxy (the command one T_act later) misses it
    blind = [ExecutedAction(0, 0, 0, "urgent", start_ns=t[0]), ExecutedAction(0, 1, 0, "tail", start_ns=t[47])]
    assert smoothness(t, q, blind, T_S, T_ACT).stops_inside_chunks == 0


def test_a_hold_at_the_next_actions_target_is_no_stop():
    # the policy asks to stay: the next action's target is where the arm stands, then it moves on
    q = stream([0.2] * 40 + [0.0] * 10 + [0.2] * 40)
    t = ticks(len(q))
    here = tuple(q[45])
    executed = [ExecutedAction(0, 0, 0, "urgent", start_ns=t[0], target_q=here),
                ExecutedAction(0, 1, 0, "tail", start_ns=t[44], target_q=here),
                ExecutedAction(0, 2, 0, "tail", start_ns=t[50], target_q=tuple(q[60]))]  # fmt: skip
    fig = smoothness(t, q, executed, T_S, T_ACT)
    assert fig.stops_inside_chunks + fig.stops_at_boundaries == 0
