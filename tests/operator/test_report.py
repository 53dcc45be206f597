"""The report's statistics against hand-computed values and scipy."""

import json
import math

import numpy as np
import pytest
from scipy import stats

from app.errors import UserError
from app.logging.records import RunDir, read_episodes
from app.logging.report import (
    as_csv,
    as_markdown,
    bootstrap_mean_interval,
    build_report,
    plot,
    plot_title,
    wilson_interval,
)


def rec(task, mode, index, label, aal, dbl=10.0, warmup=False):
    return {"task": task, "index": index, "mode": mode, "label": label, "aal_ms": aal, "dbl_ms": dbl,
            "warmup": warmup, "stop_reason": "time limit"}  # fmt: skip


def make_run(tmp_path, name, records):
    run = RunDir.create(tmp_path, name, {"task": records[0]["task"], "mode": records[0]["mode"], "episodes": 20}, "")
    for r in records:
        run.append(r)
    return run


def test_wilson_interval_by_hand():
    # 17 of 20: p = 0.85, z = 1.96: centre = (0.85 + 1.9208/40) / (1 + 3.8415/20), half as in Wilson (1927)
    lo, hi = wilson_interval(17, 20)
    z = 1.959963984540054
    centre = (0.85 + z * z / 40) / (1 + z * z / 20)
    half = z * math.sqrt(0.85 * 0.15 / 20 + z * z / 1600) / (1 + z * z / 20)
    assert (lo, hi) == pytest.approx((centre - half, centre + half))
    assert (lo, hi) == pytest.approx((0.6396, 0.9476), abs=1e-4)
    assert wilson_interval(20, 20)[1] == 1.0 and wilson_interval(0, 20)[0] == 0.0


def test_bootstrap_agrees_with_scipy_within_two_percent():
    data = np.random.default_rng(3).gamma(4.0, 4.0, size=20)
    ours = bootstrap_mean_interval(data)
    ref = stats.bootstrap((data,), np.mean, n_resamples=8000, method="percentile", random_state=1).confidence_interval
    assert ours[0] == pytest.approx(ref.low, rel=0.02) and ours[1] == pytest.approx(ref.high, rel=0.02)


def test_constant_aal_gives_a_zero_width_interval():
    lo, hi = bootstrap_mean_interval([15.2] * 20)
    assert lo == hi == pytest.approx(15.2)


def test_report_rates_speedups_and_warmup_handling(tmp_path):
    van = [rec("button", "vanilla", i, "success" if i < 17 else "failure", 34.0 + (i % 3), warmup=i == 0)
           for i in range(20)]  # fmt: skip
    van[0]["aal_ms"] = 500.0  # a warm-up episode's latency must not count
    uad = [rec("button", "uad", i, "success" if i < 18 else "failure", 15.0) for i in range(20)]
    uad.append(rec("button", "uad", 20, "discard", 15.0))
    runs = [make_run(tmp_path, "v", van), make_run(tmp_path, "u", uad)]
    rows = {(r.task, r.mode): r for r in build_report(runs)}
    v, u = rows[("button", "vanilla")], rows[("button", "uad")]
    assert (v.successes, v.labelled, v.success_rate) == (17, 20, 0.85)
    assert (u.successes, u.labelled) == (18, 20)  # the discard counts nowhere
    assert v.aal_ms == pytest.approx(np.mean([34.0 + (i % 3) for i in range(1, 20)]))
    assert u.speedup == pytest.approx(v.aal_ms / 15.0) and u.success_change == pytest.approx(0.05)
    assert u.aal_ci == pytest.approx((15.0, 15.0))
    assert ("overall", "uad") in rows
    md = as_markdown(list(rows.values()), "vanilla")
    assert "| button | uad | 20 | 90% |" in md
    assert as_csv(list(rows.values())).splitlines()[0].startswith("task,mode,labelled")


def test_malformed_records_are_refused_with_the_line_number(tmp_path):
    run = make_run(tmp_path, "m", [rec("button", "uad", 0, "success", 1.0)])
    with open(run.path / "episodes.jsonl", "a") as f:
        f.write("{not json}\n")
        f.write(json.dumps(rec("button", "uad", 2, "success", 1.0)) + "\n")
    with pytest.raises(UserError, match=r"episodes.jsonl:2: malformed record"):
        read_episodes(run.path / "episodes.jsonl")
    bad = make_run(tmp_path, "b", [rec("button", "uad", 0, "maybe", 1.0)])
    with pytest.raises(UserError, match=r":1: malformed record \(label 'maybe'\)"):
        bad.episodes()


def test_a_torn_last_line_is_the_lost_episode_kept_aside_not_an_error(tmp_path):
    run = make_run(tmp_path, "t", [rec("button", "uad", 0, "success", 1.0)])
    with open(run.path / "episodes.jsonl", "a") as f:
        f.write('{"task": "button", "ind')
    reopened = RunDir.open(run.path)
    assert [r["index"] for r in reopened.episodes()] == [0] and reopened.warnings
    assert (run.path / "episodes.jsonl.torn").read_text() == '{"task": "button", "ind\n'


def test_one_episode_gives_no_interval_and_every_figure_shows_its_n(tmp_path):
    records = [rec("button", "uad", 0, "success", 9.7), rec("button", "uad", 1, None, 9.9, warmup=True),
               rec("button", "uad", 2, "discard", 30.0)]  # fmt: skip
    rows = build_report([make_run(tmp_path, "u", records)])
    row = next(r for r in rows if r.task == "button")
    assert math.isnan(row.aal_ci[0]) and row.latency_episodes == 1  # one timed episode: no interval
    assert (row.unlabelled, row.discarded) == (1, 1)
    md = as_markdown(rows, "vanilla")
    header = md.splitlines()[2]
    assert "n labelled" in header and "n latency" in header and "unlabelled" in header and "discarded" in header
    assert "| button | uad | 1 | 100% |" in md and "| 1 | 9.7 | n/a |" in md and "[9.7, 9.7]" not in md
    assert plot_title(rows) == "button: uad, n=1 labelled"
    plot(rows, tmp_path / "tradeoff.png")
    assert (tmp_path / "tradeoff.png").stat().st_size > 0


def test_smoothness_columns_from_episodes_that_have_them(tmp_path):
    new = [dict(rec("button", "uad", i, "success", 15.0), chunks=10, stops_inside_chunks=i,
                stops_at_chunk_boundaries=10, mean_sq_jerk_rad2_s6=2.0 * (i + 1), tick_delay_ms=4.0)
           for i in range(3)]  # fmt: skip
    old = [rec("button", "vanilla", i, "success", 34.0) for i in range(3)]  # recorded before the fields existed
    rows = {(r.task, r.mode): r for r in build_report([make_run(tmp_path, "u", new), make_run(tmp_path, "v", old)])}
    u, v = rows[("button", "uad")], rows[("button", "vanilla")]
    assert u.stops_per_chunk == pytest.approx(np.mean([1.0, 1.1, 1.2]))
    assert u.jerk_rad2_s6 == pytest.approx(4.0) and u.tick_delay_ms == pytest.approx(4.0)
    assert math.isnan(v.stops_per_chunk) and math.isnan(v.jerk_rad2_s6)
    assert as_csv(list(rows.values())).splitlines()[0].endswith("tick_delay_ms,stops_per_chunk,mean_sq_jerk_rad2_s6")
