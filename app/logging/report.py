"""`nova-uad report`: success rate and latency per task and mode, with the paper's intervals.

Success rate: successes over labelled success/failure episodes (discards and unlabelled ones do
not count), with its Wilson 95% interval. AAL and DBL: means over episodes with episode-bootstrap
95% intervals (8,000 resamples, percentile), leaving out warm-up episodes as the paper does;
success rates count every labelled episode. Speedup and the change in success rate are against a
reference mode. Every figure is printed with the number of episodes it rests on; an interval from
fewer than MIN_INTERVAL_EPISODES episodes is "n/a" (a bootstrap of one episode has zero width and
would look certain).
Smoothness per mode (episodes recorded before it existed count as missing): stops
of the commanded motion per chunk (inside chunks and at chunk boundaries together) and the mean
squared jerk of the commanded joints, means over the timed episodes; the tick delay (availability
to the start tick) beside AAL.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.logging.records import RunDir

Z95 = 1.959963984540054
BOOTSTRAP_RESAMPLES = 8000
MODE_ORDER = ("vanilla", "n1", "rtc", "uad")
MIN_INTERVAL_EPISODES = 2


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def bootstrap_mean_interval(values, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0) -> tuple[float, float]:
    data = np.asarray(values, dtype=float)
    if data.size < MIN_INTERVAL_EPISODES:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = data[rng.integers(0, data.size, size=(resamples, data.size))].mean(axis=1)
    return (float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5)))


@dataclass
class Row:
    task: str
    mode: str
    labelled: int
    successes: int
    success_rate: float
    success_ci: tuple[float, float]
    latency_episodes: int
    aal_ms: float
    aal_ci: tuple[float, float]
    dbl_ms: float
    dbl_ci: tuple[float, float]
    unlabelled: int = 0  # recorded but not labelled yet: in no success rate
    discarded: int = 0
    network_ms: float = math.nan  # remote inference: the link's share per chunk
    speedup: float = math.nan
    success_change: float = math.nan
    tick_delay_ms: float = math.nan
    stops_per_chunk: float = math.nan
    jerk_rad2_s6: float = math.nan


def _row(task: str, mode: str, records: list[dict]) -> Row:
    labelled = [r for r in records if r.get("label") in ("success", "failure")]
    successes = sum(r["label"] == "success" for r in labelled)
    timed = [r for r in records if not r.get("warmup") and r.get("label") != "discard"]
    aal = [r["aal_ms"] for r in timed]
    dbl = [r["dbl_ms"] for r in timed]
    net = [r["network_ms"] for r in timed if r.get("network_ms")]
    smooth = [r for r in timed if "mean_sq_jerk_rad2_s6" in r]
    stops = [(r["stops_inside_chunks"] + r["stops_at_chunk_boundaries"]) / max(1, r["chunks"]) for r in smooth]
    return Row(
        task=task, mode=mode, labelled=len(labelled), successes=successes,
        success_rate=successes / len(labelled) if labelled else math.nan,
        success_ci=wilson_interval(successes, len(labelled)), latency_episodes=len(timed),
        aal_ms=float(np.mean(aal)) if aal else math.nan, aal_ci=bootstrap_mean_interval(aal),
        dbl_ms=float(np.mean(dbl)) if dbl else math.nan, dbl_ci=bootstrap_mean_interval(dbl),
        unlabelled=sum(r.get("label") is None for r in records),
        discarded=sum(r.get("label") == "discard" for r in records),
        network_ms=float(np.mean(net)) if net else math.nan,
        tick_delay_ms=float(np.mean([r["tick_delay_ms"] for r in smooth])) if smooth else math.nan,
        stops_per_chunk=float(np.mean(stops)) if smooth else math.nan,
        jerk_rad2_s6=float(np.mean([r["mean_sq_jerk_rad2_s6"] for r in smooth])) if smooth else math.nan,
    )  # fmt: skip


def build_report(runs: list[RunDir], reference: str = "vanilla") -> list[Row]:
    records = [r for run in runs for r in run.episodes()]
    rows = []
    tasks = sorted({r["task"] for r in records})
    for task in [*tasks, "overall"]:
        chosen = records if task == "overall" else [r for r in records if r["task"] == task]
        modes = sorted({r["mode"] for r in chosen}, key=lambda m: (MODE_ORDER.index(m) if m in MODE_ORDER else 99, m))
        task_rows = [_row(task, m, [r for r in chosen if r["mode"] == m]) for m in modes]
        ref = next((r for r in task_rows if r.mode == reference), None)
        for r in task_rows:
            if ref is not None:
                r.speedup = ref.aal_ms / r.aal_ms if r.aal_ms and r.aal_ms > 0 else math.nan
                r.success_change = r.success_rate - ref.success_rate
        rows += task_rows
    return rows


def _pct(x: float) -> str:
    return "-" if math.isnan(x) else f"{100 * x:.0f}%"


def _ci(ci: tuple[float, float], pct: bool = False) -> str:
    if any(math.isnan(v) for v in ci):
        return "n/a"
    return f"[{_pct(ci[0])}, {_pct(ci[1])}]" if pct else f"[{ci[0]:.1f}, {ci[1]:.1f}]"


HEADER = ["task", "mode", "n labelled", "success", "success 95% CI", "n latency", "AAL ms", "AAL 95% CI", "DBL ms",
          "DBL 95% CI", "link ms", "speedup", "success change", "unlabelled", "discarded", "tick ms", "stops/chunk",
          "jerk rad2/s6"]  # fmt: skip


def _cells(r: Row) -> list[str]:
    def num(x, fmt="{:.1f}"):
        return "-" if math.isnan(x) else fmt.format(x)

    change = "-" if math.isnan(r.success_change) else f"{100 * r.success_change:+.0f} pt"
    return [r.task, r.mode, str(r.labelled), _pct(r.success_rate), _ci(r.success_ci, pct=True),
            str(r.latency_episodes), num(r.aal_ms), _ci(r.aal_ci), num(r.dbl_ms), _ci(r.dbl_ci), num(r.network_ms),
            num(r.speedup, "{:.2f}x"), change, str(r.unlabelled), str(r.discarded), num(r.tick_delay_ms, "{:.2f}"),
            num(r.stops_per_chunk, "{:.2f}"), num(r.jerk_rad2_s6, "{:.3g}")]  # fmt: skip


def as_table(rows: list[Row]) -> str:
    cells = [HEADER] + [_cells(r) for r in rows]
    widths = [max(len(c[i]) for c in cells) for i in range(len(HEADER))]
    return "\n".join("  ".join(c[i].ljust(widths[i]) for i in range(len(HEADER))) for c in cells)


def as_markdown(rows: list[Row], reference: str) -> str:
    lines = [f"# nova-uad report (reference mode: {reference})", "",
             "| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]  # fmt: skip
    lines += ["| " + " | ".join(_cells(r)) + " |" for r in rows]
    lines += ["", "Success: Wilson 95% interval over the `n labelled` episodes (success or failure; unlabelled and "
              "discarded ones are counted in their own columns and in no rate). AAL/DBL: means over the `n latency` "
              "episodes (warm-up and discarded ones left out), episode bootstrap with 8,000 resamples; an interval "
              f"from fewer than {MIN_INTERVAL_EPISODES} episodes is n/a."]  # fmt: skip
    return "\n".join(lines) + "\n"


def as_csv(rows: list[Row]) -> str:
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(["task", "mode", "labelled", "successes", "success_rate", "success_lo", "success_hi", "latency_episodes",
                "aal_ms", "aal_lo", "aal_hi", "dbl_ms", "dbl_lo", "dbl_hi", "network_ms", "speedup",
                "success_change", "unlabelled", "discarded", "tick_delay_ms", "stops_per_chunk",
                "mean_sq_jerk_rad2_s6"])  # fmt: skip
    for r in rows:
        w.writerow([r.task, r.mode, r.labelled, r.successes, r.success_rate, *r.success_ci, r.latency_episodes,
                    r.aal_ms, *r.aal_ci, r.dbl_ms, *r.dbl_ci, r.network_ms, r.speedup, r.success_change,
                    r.unlabelled, r.discarded, r.tick_delay_ms, r.stops_per_chunk, r.jerk_rad2_s6])  # fmt: skip
    return out.getvalue()


def plot_title(rows: list[Row]) -> str:
    """Which tasks and modes the figure shows and how many labelled episodes it rests on."""
    overall = [r for r in rows if r.task == "overall"]
    tasks = sorted({r.task for r in rows if r.task != "overall"})
    return f"{', '.join(tasks)}: {' vs '.join(r.mode for r in overall)}, n={sum(r.labelled for r in overall)} labelled"


def plot(rows: list[Row], path: Path) -> None:
    """Success rate against AAL per mode (overall), both with their intervals: the paper's trade-off figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    overall = [r for r in rows if r.task == "overall" and not math.isnan(r.aal_ms)]
    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    for r in overall:
        sr = 100 * (0 if math.isnan(r.success_rate) else r.success_rate)
        yerr = [[sr - 100 * r.success_ci[0]], [100 * r.success_ci[1] - sr]] if r.labelled else None
        xerr = None if math.isnan(r.aal_ci[0]) else [[r.aal_ms - r.aal_ci[0]], [r.aal_ci[1] - r.aal_ms]]
        label = f"{r.mode} (n={r.labelled} labelled, {r.latency_episodes} timed)"
        ax.errorbar(r.aal_ms, sr, xerr=xerr, yerr=yerr, fmt="o", capsize=4, label=label)
    ax.set_title(plot_title(rows), fontsize=9)
    ax.set_xlabel("AAL (ms)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
