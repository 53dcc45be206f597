"""`nova-uad bench servo`: the servo loop's timing as the controller sees it, thread versus process.

Each run is one episode on a fresh mock (sleeping stand-in policy, so the episode itself asks little
of the CPU) with a load beside it in the main process:

- ``idle``: nothing else; cameras at 5 fps, no recording;
- ``inference``: the tiny pi0.5 sampling chunks back to back in the main process (its mean chunk
  time is reported, so an isolated servo loop that starves inference shows up);
- ``full``: the same, plus the two synthetic cameras at 30 fps and the Rerun recorder writing.

Each run with inference beside it also measures, in the same invocation, ``chunk_ms_isolated``: the
same sampler's mean chunk time under the same main-process load (the cameras at the run's rate and,
under ``full``, the recorder writing their frames) with no controller process and no mock, so that a
servo stack taking inference's CPU shows up against inference alone, not only against the thread
mode. The mock's CPU share is reported beside the controller's.

The servo loop runs either as a thread of the main process (``thread``, the baseline) or in the
controller process, with and without real-time scheduling. The mock itself runs at SCHED_FIFO 90
where granted (a real controller has its own real-time CPU), and stamps each ServoJ with the
kernel's receive time. The figures come from the mock's own
arrival times of ServoJ, not from the loop's clock: period error = |arrival interval - servo
period| (p50, p99, max), overruns = intervals longer than 1.5 periods. The first half second of
streaming and the controlled stop at the end are left out.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from app.benches.mock_episode import mock_episodes
from app.benches.sleeping_engine import SleepingStandIn
from app.config import Config
from app.control.kinematics import Nova2Kinematics
from app.control.motion import MotionController
from app.logging.recorder import EpisodeRecorder
from app.runtime.session import SimWorld, synthetic_observation
from app.servo.controller_process import JOINT_LOG_EVERY, connect_and_enable
from app.servo.loop import OVERRUN_PERIODS, ServoLoop
from drivers.cameras.stream import CameraStream, open_camera
from drivers.dobot.arm import NovaArm

LOADS = ("idle", "inference", "full")
SETTLE_S = 0.5
IDLE_CAMERA_FPS = 5
# The mock stands for a controller with its own real-time CPU: above the controller process, so its
# replies (which each ServoJ waits for) and its arrival stamps do not wait behind the load.
MOCK_REALTIME_PRIORITY = 90


class ThreadedServoLoop(ServoLoop):
    """The baseline: the same servo loop on a thread of the main process, beside the load."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._thread = threading.Thread(target=self.run, name="servo-loop", daemon=True)

    def start(self) -> ThreadedServoLoop:
        self._thread.start()
        return self

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def controller_figures(self) -> dict:
        return {"process": False, "realtime": "a thread of the main process", "realtime_granted": False,
                "overruns": self.overruns, "longest_overrun_run": self.longest_overrun_run, "rebases": self.rebases,
                "over_margin_plans": self.motion.streamer.over_margin_plans,
                "cpu_percent": round(100.0 * self.cpu_s / self.wall_s, 2) if self.wall_s else 0.0,
                "stop_started_ns": self.stop_started_ns}  # fmt: skip


class InProcessArm:
    """The arm connected in the main process (a ServoArm): its episode's loop is a ThreadedServoLoop."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.arm = NovaArm(cfg.robot, cfg.safety.feedback_stale_s, cfg.safety.max_queue_lag)
        try:
            connect_and_enable(self.arm, cfg)
        except BaseException:
            self.arm.close()
            raise

    def state(self):
        return self.arm.state()

    def start_servo(self, recorder=None, gripper=None) -> ThreadedServoLoop:
        kinematics = Nova2Kinematics(self.cfg.robot.tool_offset, self.cfg.robot.joint_limits_rad)
        ticks = [0]

        def log_joints(now_ns: int, state, q) -> None:  # the controller process logs every 4th tick too
            ticks[0] += 1
            if ticks[0] % JOINT_LOG_EVERY == 0:
                recorder.joints(now_ns, state.q_rad, q)

        return ThreadedServoLoop(self.cfg, self.arm, MotionController(self.cfg, kinematics), gripper, recorder,
                                 log_joints if recorder is not None else None).start()  # fmt: skip

    def close(self) -> None:
        self.arm.close()


class BackToBackSampler:
    """The tiny pi0.5 sampling whole chunks one after the other on its engine's worker thread."""

    def __init__(self, cfg: Config, loaded):
        from app.policy.engine import EngineSettings, InferenceEngine

        vanilla = dataclasses.replace(cfg, uad=dataclasses.replace(cfg.uad, mode="vanilla"))
        self.engine = InferenceEngine(loaded, EngineSettings.from_config(vanilla), cfg.policy.features.action_layout)
        self.observation = synthetic_observation(cfg)
        self.chunk_s: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-sampler", daemon=True)

    def start(self) -> BackToBackSampler:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            start = time.monotonic()
            self.engine.start_chunk(self.observation).wait_all(timeout=60)
            self.chunk_s.append(time.monotonic() - start)

    def stop(self) -> float:
        """Mean chunk time in ms."""
        self._stop.set()
        self._thread.join(60)
        self.engine.close()
        return 1e3 * float(np.mean(self.chunk_s)) if self.chunk_s else float("nan")


def _run_cfg(cfg: Config, load: str, realtime: bool) -> Config:
    fps = 30 if load == "full" else IDLE_CAMERA_FPS
    cameras = tuple(dataclasses.replace(c, fps=fps) for c in cfg.cameras)
    controller = cfg.controller if realtime else dataclasses.replace(cfg.controller, realtime_priority=0)
    logging = dataclasses.replace(cfg.logging, rerun=load == "full")
    uad = dataclasses.replace(cfg.uad, mode="uad", num_urgent=2 if cfg.uad.num_urgent == "auto" else cfg.uad.num_urgent)
    return dataclasses.replace(cfg, cameras=cameras, controller=controller, logging=logging, uad=uad)


def period_figures(arrivals_ns, period_s: float) -> dict:
    intervals = np.diff(np.asarray(arrivals_ns, dtype=np.int64)) / 1e9
    if intervals.size == 0:
        return {"p50_err_ms": float("nan"), "p99_err_ms": float("nan"), "max_err_ms": float("nan"), "overruns": 0,
                "intervals": 0}  # fmt: skip
    error_ms = np.abs(intervals - period_s) * 1e3
    return {
        "p50_err_ms": float(np.percentile(error_ms, 50)),
        "p99_err_ms": float(np.percentile(error_ms, 99)),
        "max_err_ms": float(error_ms.max()),
        "overruns": int(np.count_nonzero(intervals > OVERRUN_PERIODS * period_s)),
        "intervals": int(intervals.size),
    }


def isolated_chunk_ms(cfg: Config, loaded, load: str, seconds: float, runs_dir: Path) -> float:
    """The sampler's mean chunk time under the run's main-process load alone: its cameras (rendering the arm at
    home) and, under ``full``, the recorder logging their frames; no controller process, no mock."""
    run_cfg = _run_cfg(cfg, load, True)
    home = np.asarray(run_cfg.robot.home_joints_rad, dtype=float)
    kinematics = Nova2Kinematics(run_cfg.robot.tool_offset, run_cfg.robot.joint_limits_rad)
    factory = SimWorld.camera_factory(lambda: home, kinematics)
    cameras: dict[str, CameraStream] = {}
    recorder = sampler = None
    try:
        for c in run_cfg.cameras:
            camera = open_camera(c.name, c.source, c.width, c.height, c.fps, factory)
            cameras[c.name] = CameraStream(c.name, camera, run_cfg.safety.camera_stale_s).start()
        if run_cfg.logging.rerun:
            recorder = EpisodeRecorder(runs_dir / f"isolated-{load}.rrd", "isolated", list(cameras),
                                       time.monotonic_ns(), kinematics=kinematics)  # fmt: skip
            recorder.sample(cameras, None, run_cfg.logging.camera_rate_hz)
        sampler = BackToBackSampler(run_cfg, loaded).start()
        time.sleep(seconds)
    finally:
        chunk_ms = sampler.stop() if sampler is not None else float("nan")
        if recorder is not None:
            recorder.close()
        for camera in cameras.values():
            camera.stop()
    return chunk_ms


def run_one(cfg: Config, loaded, servo: str, load: str, realtime: bool, seconds: float, runs_dir: Path) -> dict:
    run_cfg = _run_cfg(cfg, load, realtime)
    sampler = None
    arm = InProcessArm if servo == "thread" else None
    with mock_episodes(run_cfg, runs_dir, stand_in=SleepingStandIn(), arm=arm,
                       mock_realtime_priority=MOCK_REALTIME_PRIORITY) as episodes:  # fmt: skip
        mock = episodes.world.mock
        try:
            if load != "idle":
                sampler = BackToBackSampler(episodes.cfg, loaded).start()
            started_ns, mock_cpu0 = time.monotonic_ns(), mock.call("process_cpu_s")
            result = episodes.run(seconds)
            mock_cpu_s, wall_s = mock.call("process_cpu_s") - mock_cpu0, (time.monotonic_ns() - started_ns) / 1e9
        finally:
            chunk_ms = sampler.stop() if sampler is not None else None
            episodes.close()
        servoj = mock.call("arrivals", "servoj", started_ns)
        alarms = mock.call("alarms")
    # streaming until the time limit (the controlled stop's ticks are braking, not the timing measured)
    steady = [t for t in servoj if servoj[0] + SETTLE_S * 1e9 <= t <= started_ns + seconds * 1e9] if servoj else []
    granted = servo == "process" and result.controller["realtime_granted"]
    row = {"servo": servo, "load": load, "realtime": bool(granted), "scheduling": result.controller["realtime"],
           "period_target_ms": run_cfg.robot.servo_period_s * 1e3}  # fmt: skip
    row.update(period_figures(steady, run_cfg.robot.servo_period_s))
    row.update(cpu_percent=result.controller["cpu_percent"], mock_cpu_percent=round(100.0 * mock_cpu_s / wall_s, 2),
               chunk_ms=chunk_ms, stop_reason=result.stop_reason, overspeed_alarms=len(alarms))  # fmt: skip
    if chunk_ms is not None:
        row["chunk_ms_isolated"] = isolated_chunk_ms(cfg, loaded, load, seconds, runs_dir)
    return row


def run_servo_bench(cfg: Config, loads, servos, realtime: str, seconds: float) -> dict:
    from app.policy.loading import load_policy
    from app.policy.tiny import TOKENIZER_SUBDIR, make_tiny_policy

    variants = []
    for servo in servos:
        if servo == "thread":
            variants.append(("thread", False))
        else:
            variants += [("process", rt) for rt in ((True, False) if realtime == "both" else (realtime == "on",))]
    rows = []
    with tempfile.TemporaryDirectory(prefix="nova-uad-bench-servo-") as tmp:  # the checkpoint and the runs
        loaded = None
        if any(load != "idle" for load in loads):
            ckpt = make_tiny_policy(Path(tmp) / "tiny", cfg)
            cfg = dataclasses.replace(cfg, policy=dataclasses.replace(
                cfg.policy, checkpoint_dir=str(ckpt), tokenizer_dir=str(ckpt / TOKENIZER_SUBDIR)))  # fmt: skip
            loaded = load_policy(cfg.policy)
        runs = Path(tmp) / "runs"
        runs.mkdir()
        for load in loads:
            for servo, rt in variants:
                rows.append(run_one(cfg, loaded, servo, load, rt, seconds, runs))
    return {"runs": rows}


def target_lines(rows: list[dict]) -> list[str]:
    """The issue's targets under the full load, each met or not."""
    full = {(r["servo"], r["realtime"]): r for r in rows if r["load"] == "full"}
    process, thread = full.get(("process", True)), full.get(("thread", False))
    if process is None:
        return ["targets: need a full-load run in process mode with real-time scheduling granted"]
    lines = [f"full, process, real-time: p99 error {process['p99_err_ms']:.3f} ms <= 0.3 ms: "
             f"{'met' if process['p99_err_ms'] <= 0.3 else 'NOT met'}; overruns {process['overruns']} == 0: "
             f"{'met' if process['overruns'] == 0 else 'NOT met'}"]  # fmt: skip
    isolated = process.get("chunk_ms_isolated")
    if isolated and process["chunk_ms"]:
        change = process["chunk_ms"] / isolated - 1.0
        lines.append(f"chunk time process vs inference alone {100 * change:+.1f}% (within 10%): "
                     f"{'met' if abs(change) <= 0.10 else 'NOT met'}")  # fmt: skip
    cpu = process["cpu_percent"]
    lines.append(f"controller CPU {cpu:.1f}% of a core <= 12%: {'met' if cpu <= 12.0 else 'NOT met'}")
    if thread is not None:
        ratio = thread["p99_err_ms"] / process["p99_err_ms"] if process["p99_err_ms"] > 0 else float("inf")
        lines.append(f"p99 error thread / process {ratio:.2f}x >= 2x: {'met' if ratio >= 2 else 'NOT met'}")
        if thread["chunk_ms"] and process["chunk_ms"]:
            change = process["chunk_ms"] / thread["chunk_ms"] - 1.0
            lines.append(f"chunk time process vs thread {100 * change:+.1f}% (within 10%): "
                         f"{'met' if abs(change) <= 0.10 else 'NOT met'}")  # fmt: skip
    return lines


def main_servo_bench(args, cfg: Config) -> int:
    result = run_servo_bench(cfg, args.load, args.servo, args.realtime, args.seconds)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"bench servo: {args.seconds:.0f} s per run on the mock; figures from the mock's ServoJ arrival times")
    print(f"{'load':<10}{'servo':<9}{'rt':<4}{'p50 err':>9}{'p99 err':>9}{'max err':>9}{'overruns':>9}"
          f"{'cpu %':>7}{'mock %':>8}{'chunk ms':>10}{'alone ms':>10}")  # fmt: skip
    for r in result["runs"]:
        chunk = f"{r['chunk_ms']:.1f}" if r["chunk_ms"] is not None else "-"
        alone = f"{r['chunk_ms_isolated']:.1f}" if "chunk_ms_isolated" in r else "-"
        print(f"{r['load']:<10}{r['servo']:<9}{'yes' if r['realtime'] else 'no':<4}{r['p50_err_ms']:>9.3f}"
              f"{r['p99_err_ms']:>9.3f}{r['max_err_ms']:>9.3f}{r['overruns']:>9}{r['cpu_percent']:>7.1f}"
              f"{r['mock_cpu_percent']:>8.1f}{chunk:>10}{alone:>10}")  # fmt: skip
    print(
        "cpu %: the controller (process or loop thread) as a share of one core; mock %: the mock's process; "
        "alone ms: the same sampler with the same main-process load but no controller and no mock"
    )
    for line in target_lines(result["runs"]):
        print(line)
    return 0
