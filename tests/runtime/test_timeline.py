"""AAL/DBL accounting with scripted availability times (ms on a fake clock)."""

import pytest

from app.metrics.timeline import ChunkTiming, ExecutedAction, analytic_aal_ms, compute_figures
from app.metrics.tune_u import NoUrgentCountQualifies, tune_u

MS = 1_000_000
T_ACT = 50 * MS
S = 10


def script(t_vlm, t_d, n, k, u, chunks=1):
    """A vanilla (u=0) or UAD episode where inference starts exactly when the actions are due."""
    executed, timings, due = [], [], 0
    for c in range(chunks):
        start = due
        prefix = start + t_vlm
        urgent = prefix + (k if u else n) * t_d
        tail = prefix + n * t_d
        timings.append(ChunkTiming(c, start, prefix, urgent, tail, u))
        for i in range(S):
            avail = urgent if i < u else tail
            executed.append(ExecutedAction(c, i, avail, "urgent" if i < u else "tail"))
            due = max(due, avail) + T_ACT
    return executed, timings


def test_vanilla_aal_and_dbl_exact():
    executed, chunks = script(130 * MS, 20 * MS, 10, 10, 0, chunks=3)
    fig = compute_figures(executed, chunks, 0, T_ACT)
    assert fig.aal_ms == pytest.approx((130 + 200) / 10)
    assert all(c.dbl_ms == pytest.approx(200) for c in fig.chunks)
    assert all(c.hidden_ms == pytest.approx(0) for c in fig.chunks)
    assert fig.aal_ms == pytest.approx(analytic_aal_ms(130, 20, 10, 10, 0, 10, 50))


def test_uad_tail_hidden_exact():
    executed, chunks = script(130 * MS, 20 * MS, 10, 1, 4, chunks=2)  # 180 ms tail < 4 * 50 ms
    fig = compute_figures(executed, chunks, 0, T_ACT)
    assert fig.aal_ms == pytest.approx((130 + 20) / 10)
    assert fig.chunks[0].dbl_ms == pytest.approx(20)
    assert fig.chunks[0].hidden_ms == pytest.approx(180)
    assert fig.aal_ms == pytest.approx(analytic_aal_ms(130, 20, 10, 1, 4, 10, 50))


def test_uad_tail_outlasting_the_urgent_actions():
    executed, chunks = script(130 * MS, 20 * MS, 10, 1, 2, chunks=2)  # 180 ms tail > 2 * 50 ms
    fig = compute_figures(executed, chunks, 0, T_ACT)
    assert fig.aal_ms == pytest.approx((130 + 20 + 80) / 10)
    assert fig.chunks[1].dbl_ms == pytest.approx(20 + 80)
    assert fig.chunks[1].hidden_ms == pytest.approx(100)
    assert fig.chunks[1].t_vlm_ms == pytest.approx(130)
    assert fig.aal_ms == pytest.approx(analytic_aal_ms(130, 20, 10, 1, 2, 10, 50))


def test_computation_done_ahead_costs_nothing():
    executed = [ExecutedAction(0, i, 0, "tail") for i in range(S)]
    chunk = ChunkTiming(0, -500 * MS, -400 * MS, -100 * MS, -100 * MS, 0)
    fig = compute_figures(executed, [chunk], 0, T_ACT)
    assert fig.aal_ms == 0 and fig.chunks[0].dbl_ms == 0 and fig.chunks[0].hidden_ms == pytest.approx(300)


class FakeModel:
    """An expert step of t_d on an injected clock: the timings the formula predicts."""

    def __init__(self, t_vlm_ms, t_d_ms, n, k):
        self.t_vlm, self.t_d, self.n, self.k = t_vlm_ms * MS, t_d_ms * MS, n, k
        self.clock = 0

    def sample(self, u):
        start = self.clock
        prefix = start + self.t_vlm
        timing = ChunkTiming(0, start, prefix, prefix + self.k * self.t_d, prefix + self.n * self.t_d, u)
        self.clock = timing.tail_release_ns + MS
        return timing


def test_tune_u_picks_the_u_the_formula_predicts():
    # (N-K) T_D = 180 ms of tail: U = 1..3 (50..150 ms) cannot hide it, U = 4 (200 ms) can.
    assert tune_u(FakeModel(130, 20, 10, 1).sample, S, 0.05).num_urgent == 4
    assert tune_u(FakeModel(130, 5, 10, 1).sample, S, 0.05).num_urgent == 1
    result = tune_u(FakeModel(130, 20, 10, 2).sample, S, 0.05)  # 160 ms: U = 4 (200 ms)
    assert result.num_urgent == 4 and result.blocking_ms[3] == pytest.approx(10)


def test_tune_u_refuses_when_no_u_qualifies():
    with pytest.raises(NoUrgentCountQualifies, match="set one with --set uad.num_urgent"):
        tune_u(FakeModel(130, 80, 10, 1).sample, S, 0.05)


def test_real_due_times_and_tick_delay_kept_apart():
    # the servo loop needed action 0 at 100 ms (its request), it was available at 150, started at the tick at 154
    chunk = ChunkTiming(0, 100 * MS, 120 * MS, 150 * MS, 150 * MS, 0, [150 * MS])
    executed = [ExecutedAction(0, 0, 150 * MS, "tail", due_ns=100 * MS, start_ns=154 * MS),
                ExecutedAction(0, 1, 150 * MS, "tail", due_ns=204 * MS, start_ns=206 * MS)]  # fmt: skip
    fig = compute_figures(executed, [chunk], 0, T_ACT)
    assert fig.aal_ms == pytest.approx(50 / 2)  # only the 50 ms wait, none of the tick delays
    assert fig.tick_delay_ms == pytest.approx((4 + 2) / 2)
    assert fig.chunks[0].tick_delay_ms == pytest.approx(3)


def test_dbl_and_t_d_bounded_by_the_expert_steps():
    # K=1, U=2, N=3: steps end at 30, 60 (after the urgent release at 35), 80; post-processing + GAC until 100
    chunk = ChunkTiming(0, 0, 10 * MS, 35 * MS, 100 * MS, 2, [30 * MS, 60 * MS, 80 * MS])
    executed = [ExecutedAction(0, 0, 35 * MS, "urgent", due_ns=1, start_ns=35 * MS),
                ExecutedAction(0, 1, 35 * MS, "urgent", due_ns=36 * MS, start_ns=36 * MS),
                ExecutedAction(0, 2, 100 * MS, "tail", due_ns=40 * MS, start_ns=100 * MS)]  # fmt: skip
    fig = compute_figures(executed, [chunk], 0, T_ACT)
    c = fig.chunks[0]
    assert c.t_d_ms == pytest.approx((20 + 25 + 20) / 3)  # [10,30], [35,60], [60,80]
    # waits [0,35] and [40,100] overlap the steps by 20 + 0 and 20 + 20 ms
    assert c.dbl_ms == pytest.approx(60)
    assert c.hidden_ms == pytest.approx(65 - 60)


def test_tail_blocking_is_the_tail_actions_wait():
    executed, chunks = script(130 * MS, 20 * MS, 10, 1, 2, chunks=2)  # 180 ms tail, 100 ms of urgent actions
    fig = compute_figures(executed, chunks, 0, T_ACT)
    assert fig.tail_blocking_ms == pytest.approx(80)


def test_tune_key_names_the_device_model_threads_and_sampler_version():
    from app.metrics import tune_u as tu

    base = tu.cache_key("ckpt", "cpu", "float32", 10, 1, 10, 0.05, False, "Some CPU", 2, "abc")
    assert "Some CPU" in base and "threads=2" in base and "sampler=abc" in base
    assert base != tu.cache_key("ckpt", "cpu", "float32", 10, 1, 10, 0.05, False, "Some CPU", 4, "abc")
    assert base != tu.cache_key("ckpt", "cpu", "float32", 10, 1, 10, 0.05, False, "Some CPU", 2, "abd")
    assert len(tu.sampler_version()) == 12 and tu.device_model("cpu")


def test_summary_reports_tail_blocking_and_warns_above_the_rule():
    from types import SimpleNamespace

    from app.runtime.session import summarize

    def summary(blocking):
        result = SimpleNamespace(
            episode_id="e", mode="uad", parameters={"num_urgent": 2}, chunks=3, executed_actions=30, duration_s=2.0,
            aal_ms=20.0, dbl_ms=30.0, wait_ms=600.0, network_ms=0.0, tick_delay_ms=4.0, stops_inside_chunks=0,
            stops_at_chunk_boundaries=3, mean_sq_jerk_rad2_s6=1e3, tail_blocking_ms=blocking,
            servo_period_ms={"p50": 8.0, "p99": 8.5, "max": 9.0}, stop_reason="time limit", stopped_at_rest=True,
            controller={"process": True, "realtime": "SCHED_FIFO", "cpu_percent": 5.0, "overruns": 0}, recording=None,
        )  # fmt: skip
        lines = []
        summarize(result, lines.append)
        return "\n".join(lines)

    assert "mean tail blocking 0.100 ms" in summary(0.1) and "warning" not in summary(0.1)
    assert "warning: tail blocking above the 0.2 ms rule: U=2" in summary(80.0)


def test_availability_from_the_chunks_final_timing():
    # a remote chunk learns U with its first part: the servo loop stamped action 0 with the tail release
    # still unset (0); the chunk's final timing says it was an urgent action released at 40 ms
    chunk = ChunkTiming(0, 0, 30 * MS, 40 * MS, 80 * MS, 3, [])
    executed = [ExecutedAction(0, 0, 0, "tail", due_ns=1, start_ns=40 * MS),
                ExecutedAction(0, 1, 80 * MS, "tail", due_ns=90 * MS, start_ns=90 * MS)]  # fmt: skip
    fig = compute_figures(executed, [chunk], 0, T_ACT)
    assert fig.aal_ms == pytest.approx((40 - 1e-6) / 2)
    assert fig.tail_blocking_ms == 0
