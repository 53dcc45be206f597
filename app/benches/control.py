"""`nova-uad bench control`: the cost of one control tick and its parts, on this machine."""

from __future__ import annotations

import json
import time

import numpy as np

from app.config import Config
from app.control.motion import MotionController


def _stats(samples_ns: list[int]) -> dict:
    us = np.asarray(samples_ns, dtype=float) / 1e3
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max())}


def run_control_bench(cfg: Config, ticks: int) -> dict:
    motion = MotionController(cfg)
    kin = motion.kinematics
    home = np.asarray(cfg.robot.home_joints_rad)
    motion.reset(home)
    motion.start_chunk(home)  # the tick below is MotionController.push_action + tick, timed part by part
    steps_per_action = max(1, round(1.0 / cfg.policy.action_rate_hz / cfg.robot.servo_period_s))
    dim = cfg.policy.features.action_dim
    layout = cfg.policy.features.action_layout
    phase = np.linspace(0, 2 * np.pi, ticks // steps_per_action + 2)

    def action(i: int) -> np.ndarray:
        a = np.zeros(dim)
        a[list(layout.translation)] = 0.03 * np.array([np.sin(phase[i]), np.cos(phase[i]) - 1, 0.0])
        a[list(layout.rotation)] = [0.0, 0.0, 0.1 * np.sin(phase[i])]
        return a

    ik_ns, replan_ns, ruckig_ns, margin_ns, tick_ns = [], [], [], [], []
    streamer, converter, safety = motion.streamer, motion.converter, motion.safety
    previous = home
    for k in range(ticks):
        start = time.perf_counter_ns()
        if k % steps_per_action == 0:  # a new action is due: convert it (IK) and re-plan
            i = k // steps_per_action
            target = converter.convert(action(i)).q
            ahead = converter.convert(action(i + 1), commit=False).q
            planned = time.perf_counter_ns()
            streamer.set_target(target, ahead)
            replan_ns.append(time.perf_counter_ns() - planned)
        sample = time.perf_counter_ns()
        q = streamer.step()
        ruckig_ns.append(time.perf_counter_ns() - sample)
        safety.check(q, previous)
        sample = time.perf_counter_ns()  # the braking margin, as checked_step runs it
        if not streamer.holding and safety.stopping_violation(q, streamer.braking()):
            raise RuntimeError("bench control: the benchmark motion left the workspace box")
        margin_ns.append(time.perf_counter_ns() - sample)
        previous = q
        tick_ns.append(time.perf_counter_ns() - start)

        goal = kin.fk(q)
        start = time.perf_counter_ns()
        kin.ik(goal, q)
        ik_ns.append(time.perf_counter_ns() - start)
    return {
        "ticks": ticks,
        "servo_period_ms": cfg.robot.servo_period_s * 1e3,
        "ik_warm_start": _stats(ik_ns),
        "ruckig_update": _stats(ruckig_ns),
        "ruckig_replan": _stats(replan_ns),
        "braking_margin": _stats(margin_ns),
        "full_tick": _stats(tick_ns),
        "full_tick_target_p99_us": 500.0,
    }


def main_control_bench(args, cfg: Config) -> int:
    result = run_control_bench(cfg, args.ticks)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"bench control: {result['ticks']} ticks at a {result['servo_period_ms']:.0f} ms servo period")
    for name in ("ik_warm_start", "ruckig_update", "ruckig_replan", "braking_margin", "full_tick"):
        s = result[name]
        print(f"  {name:<14} median {s['median_us']:7.1f} us   p99 {s['p99_us']:7.1f} us   max {s['max_us']:7.1f} us")
    ok = result["full_tick"]["p99_us"] < result["full_tick_target_p99_us"]
    print(f"  full tick p99 target < 500 us: {'met' if ok else 'NOT met'}")
    return 0
