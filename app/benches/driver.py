"""`nova-uad bench driver`: feedback period, packet parse time and ServoJ round trip on loopback.

The mock runs in a child process (`nova-uad mock` on free ports) so its timing does not share a
GIL with the client being measured.
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import time

import numpy as np

from drivers.dobot import protocol as p
from drivers.dobot.dashboard import DashboardClient
from drivers.dobot.feedback import FeedbackClient


def _pct(values_ms: list[float]) -> dict:
    a = np.asarray(values_ms)
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def start_mock_process() -> tuple[subprocess.Popen, int, int]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.mock", "--dashboard-port", "0", "--feedback-port", "0"],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    line = proc.stdout.readline()
    m = re.search(r"dashboard [\d.]+:(\d+) feedback [\d.]+:(\d+)", line)
    if not m:
        proc.kill()
        raise RuntimeError(f"mock did not start: {line!r}")
    return proc, int(m.group(1)), int(m.group(2))


def run_driver_bench(seconds: float, round_trips: int) -> dict:
    proc, dash_port, fb_port = start_mock_process()
    try:
        fb = FeedbackClient("127.0.0.1", fb_port, stale_after_s=0.1).start()
        stamps = []
        deadline = time.monotonic() + seconds
        fb.wait_for_packet(2)
        while time.monotonic() < deadline:
            fb.wait_for_packet(1)
            stamps.append(fb.latest()[1])
        fb.stop()
        periods = np.diff(np.asarray(stamps)) / 1e6

        raw = p.empty_packet().tobytes()
        n = 20000
        start = time.perf_counter_ns()
        for _ in range(n):
            p.parse_packet(raw)
        parse_us = (time.perf_counter_ns() - start) / n / 1e3

        dash = DashboardClient("127.0.0.1", dash_port, 1.0, 1.0)
        dash.connect()
        dash.request("EnableRobot()")
        q = [0.0, 0.0, -math.pi / 2, 0.0, math.pi / 2, 0.0]
        rtts = []
        for _ in range(round_trips):
            start = time.perf_counter_ns()
            dash.request(p.servo_j(q, 0.008, 50, 500))
            rtts.append((time.perf_counter_ns() - start) / 1e6)
            time.sleep(0.008)  # a stream at the servo rate: the queue drains as fast as it fills
        dash.close()
    finally:
        proc.terminate()
        proc.wait(5)
    return {
        "feedback_period": {**_pct(periods.tolist()), "packets": len(stamps), "target": "8 ms +- 1 ms p99"},
        "packet_parse_us": parse_us,
        "servoj_round_trip": _pct(rtts),
    }


def main_driver_bench(args) -> int:
    result = run_driver_bench(args.seconds, args.round_trips)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    f, r = result["feedback_period"], result["servoj_round_trip"]
    print(f"bench driver (mock in a child process, loopback), {f['packets']} feedback packets")
    print(f"  feedback period   p50 {f['p50_ms']:.3f} ms  p99 {f['p99_ms']:.3f} ms  max {f['max_ms']:.3f} ms")
    print(f"  packet parse      {result['packet_parse_us']:.2f} us")
    print(f"  ServoJ round trip p50 {r['p50_ms']:.3f} ms  p99 {r['p99_ms']:.3f} ms  max {r['max_ms']:.3f} ms")
    return 0
