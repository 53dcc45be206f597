"""`nova-uad bench control`: the cost of the servo loop's tick on this machine, and of its parts.

The tick measured is the one the controller runs: :class:`app.servo.loop.ServoLoop` (watchdogs on the
feedback, the released-target box check, ServoJ out and its reply, the action start with its IK and
Ruckig re-plan, the streamer's step with the safety checker and the braking margin) against the mock
controller in its own process, fed whole chunks of a circling tool path. Each tick is timed from its
start to the end of its body (before the sleep to the next tick): CPU time of the loop's thread
(``time.thread_time_ns``: what the tick costs, whatever else the machine does) and wall time beside
it (which adds the wait for ServoJ's reply and whatever preempted the thread). The parts are timed
the same way one by one, outside the loop, on the same path.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from app.config import Config
from app.control.motion import MotionController
from app.runtime.session import SimWorld
from app.servo.controller_process import connect_and_enable
from app.servo.interfaces import ReleaseTimes
from app.servo.loop import ServoLoop
from drivers.dobot.arm import NovaArm

CPU_P99_TARGET_US = 300.0
CPU_MEDIAN_TARGET_US = 150.0
WARM_UP_TICKS = 25  # the first ticks load what the path needs (first IK, first plans): left out
CIRCLE_S = 4.0  # the tool circles once in this time, 3 cm in radius
CIRCLE_RADIUS_M = 0.03
MOCK_REALTIME_PRIORITY = 90  # as in bench servo: the mock's replies do not wait behind the loop


def _stats(samples_ns) -> dict:
    us = np.asarray(samples_ns, dtype=float) / 1e3
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max())}


class CirclePath:
    """Actions that move the tool around a small circle (and turn it a little), from the home pose."""

    def __init__(self, cfg: Config):
        self.dim = cfg.policy.features.action_dim
        self.layout = cfg.policy.features.action_layout
        self.action_period_s = 1.0 / cfg.policy.action_rate_hz

    def action(self, i: int) -> np.ndarray:
        phase = 2 * np.pi * i * self.action_period_s / CIRCLE_S
        a = np.zeros(self.dim)
        a[list(self.layout.translation)] = CIRCLE_RADIUS_M * np.array([np.sin(phase), np.cos(phase) - 1, 0.0])
        a[list(self.layout.rotation)] = [0.0, 0.0, 0.1 * np.sin(phase)]
        return a


@dataclass
class ReleasedChunk:
    """A chunk whose actions are all released (a ChunkHandle): what the loop sees once a chunk is done."""

    chunk_id: int
    actions: np.ndarray
    num_urgent: int
    times: ReleaseTimes = field(default_factory=ReleaseTimes)
    done: bool = True
    streamed: bool = False
    model_actions = None

    def snapshot(self) -> tuple[np.ndarray, None]:
        return self.actions, None


def _loop_ticks(cfg: Config, ticks: int) -> dict:
    """The servo loop's own ticks, ``ticks`` of them after the warm-up, against the mock."""
    path = CirclePath(cfg)
    home = np.asarray(cfg.robot.home_joints_rad, dtype=float)
    cpu_ns, wall_ns = [], []
    with SimWorld(cfg, mock_realtime_priority=MOCK_REALTIME_PRIORITY) as world:
        run_cfg = world.config()
        arm = NovaArm(run_cfg.robot, run_cfg.safety.feedback_stale_s, run_cfg.safety.max_queue_lag)
        try:
            connect_and_enable(arm, run_cfg)
            loop = ServoLoop(run_cfg, arm, MotionController(run_cfg))
            started = [0, 0]

            def tick_started() -> None:
                started[:] = time.thread_time_ns(), time.perf_counter_ns()

            def tick_ended(_now_ns, _state, _q) -> None:
                cpu_ns.append(time.thread_time_ns() - started[0])
                wall_ns.append(time.perf_counter_ns() - started[1])
                if len(cpu_ns) >= ticks + WARM_UP_TICKS:
                    loop.request_stop("bench control: ticks measured")

            loop.poll_stop, loop.after_tick = tick_started, tick_ended
            thread = threading.Thread(target=loop.run, name="servo-loop", daemon=True)
            thread.start()
            _feed_chunks(cfg, loop, path, home, thread)
        finally:
            arm.close()
    if loop.faulted or len(cpu_ns) < ticks + WARM_UP_TICKS:
        raise RuntimeError(f"bench control: the servo loop stopped after {len(cpu_ns)} ticks: {loop.stop_reason}")
    return {"cpu": _stats(cpu_ns[WARM_UP_TICKS:]), "wall": _stats(wall_ns[WARM_UP_TICKS:]),
            "overruns": loop.overruns, "actions": len(loop.executed)}  # fmt: skip


def _feed_chunks(cfg: Config, loop: ServoLoop, path: CirclePath, home: np.ndarray, thread: threading.Thread) -> None:
    """What the conductor does: a whole chunk each time the loop asks for one, until the loop ends."""
    p = cfg.policy
    num_urgent = 2 if cfg.uad.num_urgent == "auto" else cfg.uad.num_urgent
    chunk_id, first = 0, 0
    while thread.is_alive():
        if loop.need_chunk.is_set():
            chunk_id += 1
            actions = np.array([path.action(first + k) for k in range(p.chunk_size)])
            loop.offer_chunk(ReleasedChunk(chunk_id, actions, num_urgent), home, time.monotonic_ns())
            first += p.executed_actions
            while loop.need_chunk.is_set() and thread.is_alive():  # until the loop takes it
                time.sleep(0.0005)
        thread.join(0.001)


def _parts(cfg: Config, ticks: int) -> dict:
    """IK, the Ruckig update and re-plan and the braking margin, each timed alone on the loop's path."""
    motion = MotionController(cfg)
    kin, streamer, converter, safety = motion.kinematics, motion.streamer, motion.converter, motion.safety
    home = np.asarray(cfg.robot.home_joints_rad, dtype=float)
    motion.reset(home)
    motion.start_chunk(home)
    path = CirclePath(cfg)
    steps_per_action = max(1, round(1.0 / cfg.policy.action_rate_hz / cfg.robot.servo_period_s))
    ik_ns, replan_ns, ruckig_ns, margin_ns = [], [], [], []
    previous = home
    for k in range(ticks):
        if k % steps_per_action == 0:
            i = k // steps_per_action
            target = converter.convert(path.action(i)).q
            ahead = converter.convert(path.action(i + 1), commit=False).q
            start = time.thread_time_ns()
            streamer.set_target(target, ahead)
            replan_ns.append(time.thread_time_ns() - start)
        start = time.thread_time_ns()
        q = streamer.step()
        ruckig_ns.append(time.thread_time_ns() - start)
        safety.check(q, previous)
        start = time.thread_time_ns()
        if not streamer.holding and safety.stopping_violation(q, streamer.braking()):
            raise RuntimeError("bench control: the benchmark motion left the workspace box")
        margin_ns.append(time.thread_time_ns() - start)
        previous = q
        goal = kin.fk(q)
        start = time.thread_time_ns()
        kin.ik(goal, q)
        ik_ns.append(time.thread_time_ns() - start)
    return {"ik_warm_start": _stats(ik_ns), "ruckig_update": _stats(ruckig_ns), "ruckig_replan": _stats(replan_ns),
            "braking_margin": _stats(margin_ns)}  # fmt: skip


def run_control_bench(cfg: Config, ticks: int) -> dict:
    tick = _loop_ticks(cfg, ticks)
    return {
        "ticks": ticks,
        "servo_period_ms": cfg.robot.servo_period_s * 1e3,
        "tick_cpu": tick["cpu"],
        "tick_wall": tick["wall"],
        "overruns": tick["overruns"],
        "actions_executed": tick["actions"],
        "parts_cpu": _parts(cfg, ticks),
        "tick_cpu_target_p99_us": CPU_P99_TARGET_US,
        "tick_cpu_target_median_us": CPU_MEDIAN_TARGET_US,
    }


def main_control_bench(args, cfg: Config) -> int:
    result = run_control_bench(cfg, args.ticks)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"bench control: {result['ticks']} servo-loop ticks at a {result['servo_period_ms']:.0f} ms servo period "
          f"on the mock ({result['actions_executed']} actions, {result['overruns']} overruns)")  # fmt: skip

    def line(name: str, s: dict) -> None:
        print(f"  {name:<16} median {s['median_us']:7.1f} us   p99 {s['p99_us']:7.1f} us   max {s['max_us']:7.1f} us")

    line("tick CPU", result["tick_cpu"])
    line("tick wall", result["tick_wall"])
    print("  parts (CPU, each alone):")
    for name, s in result["parts_cpu"].items():
        line(f"  {name}", s)
    cpu = result["tick_cpu"]
    p99_ok, median_ok = cpu["p99_us"] <= CPU_P99_TARGET_US, cpu["median_us"] <= CPU_MEDIAN_TARGET_US
    print(f"  tick CPU p99 <= {CPU_P99_TARGET_US:.0f} us: {'met' if p99_ok else 'NOT met'}; "
          f"median <= {CPU_MEDIAN_TARGET_US:.0f} us: {'met' if median_ok else 'NOT met'}")  # fmt: skip
    return 0
