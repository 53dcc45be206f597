"""One episode: hardware up, threads started, chunks requested as the servo loop needs them.

Roles (one owner each, ../shared/DESIGN.md): the controller process (the arm's connections, the
servo loop, :mod:`app.servo.controller_process`); in this process a capture thread per camera,
the inference worker, the gripper, the Rerun logger and the controller's watcher; this module's
``EpisodeRunner.run`` is the conductor. Receding horizon: after S executed actions the next
observation (newest frames, the arm state at that moment, the instruction) starts the next
chunk; in ``rtc`` mode the next inference starts while the current chunk still executes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Protocol

import numpy as np
import pinocchio as pin

from app.config import Config, dump_yaml
from app.control.kinematics import Nova2Kinematics
from app.errors import InferenceError, StopSignal
from app.logging.recorder import EpisodeRecorder, action_names
from app.logging.records import EPISODE_FREE_DISK_BYTES
from app.metrics.smoothness import smoothness, speeds_at_action_start
from app.metrics.timeline import ChunkTiming, compute_figures
from app.runtime.gripper_worker import GripperWorker
from app.servo.controller_process import ControllerProcess
from app.servo.interfaces import PublishedChunk, ServoArm
from drivers.cameras.stream import CameraStalled, CameraStream, CameraWatchdog, open_camera
from drivers.dobot.arm import ArmState, StaleFeedbackError

STATE_POLL_S = 0.0005  # arm_state_at: a packet is seen within half a millisecond of its arrival
DISK_CHECK_EVERY_S = 0.008  # a statvfs costs microseconds: a full disk stops the arm within a servo period or two
_FIRST_EPISODE_OF_PROCESS = [True]


class ChunkSource(Protocol):
    """Where an episode's chunks come from: the inference engine (local or remote) or a stand-in."""

    def start_chunk(self, observation: dict, noise=None, inference_delay=None,
                    prev_chunk_left_over=None) -> PublishedChunk: ...  # fmt: skip

    def close(self) -> None: ...


@dataclass
class EpisodeResult:
    episode_id: str
    mode: str
    parameters: dict
    started_at: str
    duration_s: float
    chunks: int
    executed_actions: int
    aal_ms: float
    dbl_ms: float
    wait_ms: float
    hidden_ms: float
    stop_reason: str
    faulted: bool
    stopped_at_rest: bool
    warmup: bool
    recording: str | None
    servo_period_ms: dict
    controller: dict  # where the servo loop ran, the scheduling it got, its overruns and CPU use
    dropped_log_records: int
    network_ms: float
    per_chunk: list = field(default_factory=list)
    tick_delay_ms: float = 0.0  # availability (or due) to start tick, beside AAL, never part of it
    tail_blocking_ms: float = 0.0  # mean per UAD chunk; above 0.2 ms the tuned U no longer fits
    stops_inside_chunks: int = 0
    stops_at_chunk_boundaries: int = 0
    mean_sq_jerk_rad2_s6: float = 0.0  # commanded joints, over the time in motion
    time_in_motion_s: float = 0.0
    speed_at_action_start_rad_s: list = field(default_factory=list)  # per action index, median over chunks

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))


@dataclass
class Hardware:
    arm: ServoArm  # the controller process; `bench servo`'s baseline runs the loop in this process
    kinematics: Nova2Kinematics
    cameras: dict[str, CameraStream]
    gripper: GripperWorker | None
    simulated_gripper: object | None = None  # the virtual-CAN gripper, when the config names one

    def close(self) -> None:
        for cam in self.cameras.values():
            cam.stop()
        if self.gripper is not None:
            self.gripper.stop()
            close = getattr(self.gripper.gripper, "close", None)
            if close is not None:
                close()
        if self.simulated_gripper is not None:
            self.simulated_gripper.stop()
        self.arm.close()


def connect_hardware(cfg: Config, synthetic_factory=None, arm: ServoArm | None = None) -> Hardware:
    """Connect the arm (enabled with the payload), the cameras and the gripper, as the config says.

    The arm belongs to the controller process, started here unless ``arm`` is given already
    connected (the baseline of `nova-uad bench servo`). ``synthetic`` cameras are rendered in this process from the
    arm's state, and a gripper on python-can's ``virtual`` interface is simulated in this process
    too (that bus is in-process), so the sim config works against `nova-uad episode --mock` and a
    standalone `nova-uad mock` alike.
    """
    from app.runtime.gripper_factory import open_gripper

    if arm is None:
        arm = ControllerProcess(cfg).start()
        try:
            arm.connect()
        except BaseException:
            arm.close()
            raise
    kinematics = Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad)
    if synthetic_factory is None and any(c.source == "synthetic" for c in cfg.cameras):
        from app.runtime.session import SimWorld

        synthetic_factory = SimWorld.synthetic_factory
    hw = Hardware(arm, kinematics, {}, None)
    try:  # a camera or gripper that fails to open closes what is already open (the arm first of all)
        factory = synthetic_factory(arm, kinematics) if synthetic_factory else None
        for c in cfg.cameras:
            hw.cameras[c.name] = CameraStream(
                c.name, open_camera(c.name, c.source, c.width, c.height, c.fps, factory), cfg.safety.camera_stale_s
            ).start()
        hw.gripper, hw.simulated_gripper = open_gripper(cfg.gripper, arm)
    except BaseException:
        hw.close()
        raise
    return hw


def arm_state_at(arm, t_ns: int, timeout_s: float) -> ArmState:
    """The measured arm state at ``t_ns`` (monotonic): joints and joint speeds interpolated between the feedback
    packets received either side of it, waiting up to ``timeout_s`` for the one after.

    Why: the newest packet, read whenever a frame loop runs, is up to one feedback period (8 ms) old, and a
    different age every frame (20 fps is 6.25 packets a frame), so a steady motion sampled that way seems to
    change speed by 15 % from frame to frame; a demonstration recorded like that asks the arm, when replayed, for
    accelerations its jerk limit cannot give within one action. The newest packet is returned when none from
    before ``t_ns`` was seen (the caller came late) or none after it arrives in time."""
    deadline = time.monotonic_ns() + int(timeout_s * 1e9)
    state, before = arm.state(), None
    while state.received_ns < t_ns:
        before = state
        while state.received_ns == before.received_ns:
            if time.monotonic_ns() > deadline:
                return state
            time.sleep(STATE_POLL_S)
            state = arm.state()
    if before is None:
        return state
    w = (t_ns - before.received_ns) / (state.received_ns - before.received_ns)
    return dataclasses.replace(state, q_rad=before.q_rad + w * (state.q_rad - before.q_rad),
                               qd_rad_s=before.qd_rad_s + w * (state.qd_rad_s - before.qd_rad_s),
                               received_ns=t_ns)  # fmt: skip


def state_vector(cfg: Config, hw: Hardware, state: ArmState | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(observation.state as the feature mapping lays it out, the measured joints it was made from): of
    ``state``, else of the newest feedback."""
    state = hw.arm.state() if state is None else state
    q = state.q_rad
    pose = hw.kinematics.fk(q)
    parts = []
    for comp in cfg.policy.features.state:
        if comp.name == "joint_positions":
            parts.append(q)
        elif comp.name == "joint_velocities":
            parts.append(state.qd_rad_s)
        elif comp.name == "tool_position":
            parts.append(pose.translation)
        elif comp.name == "tool_rotation":
            parts.append(pin.log3(pose.rotation))
        elif comp.name == "gripper":
            parts.append([hw.gripper.position if hw.gripper is not None else 0.0])
    return np.concatenate(parts).astype(float), q


def build_observation(cfg: Config, hw: Hardware, instruction: str) -> tuple[dict, np.ndarray, dict]:
    """(LeRobot observation, the measured joints at this moment, the frames used) for one chunk."""
    import torch

    vector, q = state_vector(cfg, hw)
    obs = {"observation.state": torch.tensor(vector, dtype=torch.float32), "task": instruction}
    frames = {}
    for key, cam in cfg.policy.features.images.items():
        frame, stamp = hw.cameras[cam].latest()
        frames[cam] = (frame, stamp)
        obs[f"observation.images.{key}"] = (
            torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1).float() / 255.0
        )
    return obs, q, frames


class EpisodeRunner:
    def __init__(self, cfg: Config, engine: ChunkSource, hw: Hardware, instruction: str, run_dir: Path,
                 parameters: dict, free_disk_bytes: Callable[[Path], int] | None = None):  # fmt: skip
        """``free_disk_bytes(path)``: the disk-space probe (default: statvfs), a seam for fault injection."""
        self.cfg, self.engine, self.hw = cfg, engine, hw
        self.free_disk_bytes = free_disk_bytes or (lambda path: shutil.disk_usage(path).free)
        self.instruction = instruction
        self.run_dir = Path(run_dir)
        self.parameters = parameters
        self.stop_requested: str | None = None
        self._last_offered: int | None = None

    def request_stop(self, reason: str = "operator stop") -> None:
        self.stop_requested = reason

    def run(self, duration_s: float, episode_id: str | None = None, on_status=None) -> EpisodeResult:
        cfg, hw = self.cfg, self.hw
        episode_id = episode_id or uuid.uuid4().hex[:12]
        started_at = datetime.now(UTC).isoformat(timespec="seconds")
        start_ns = time.monotonic_ns()
        recorder = None
        if cfg.logging.rerun:
            path = self.run_dir / f"episode-{episode_id}.rrd"
            layout = cfg.policy.features.action_layout
            recorder = EpisodeRecorder(path, episode_id, [c.name for c in cfg.cameras], start_ns,
                                       names=action_names(layout, cfg.policy.features.action_dim),
                                       kinematics=hw.kinematics)  # fmt: skip
            recorder.sample(hw.cameras, hw.gripper, cfg.logging.camera_rate_hz)
            params = json.dumps(self.parameters, indent=2)
            recorder.parameters(
                f"# {cfg.uad.mode}\n```json\n{params}\n```\n\ninstruction: {self.instruction}\n\n"
                f"```yaml\n{dump_yaml(cfg)}```"
            )
        loop = hw.arm.start_servo(recorder, hw.gripper)
        # A camera that vanishes stops the arm at its timeout, whenever the next observation would be taken.
        camera_watchdog = CameraWatchdog(hw.cameras.values(), lambda reason: loop.request_stop(reason, fault=True))
        camera_watchdog.start()
        timings: list[ChunkTiming] = []
        inflight = None  # (handle, request_ns, executed count at request, q_ref)
        last_latency_s = None
        t_act = 1.0 / cfg.policy.action_rate_hz
        deadline = time.monotonic() + duration_s
        next_disk_check = 0.0

        def running_aal() -> float:  # for the operator's status line, computed only when shown
            chunks = list(timings)
            if not chunks:
                return 0.0
            return compute_figures(list(loop.executed), chunks, chunks[0].request_ns, loop.action_period_ns).aal_ms

        ended_by: StopSignal | None = None
        warmup = _FIRST_EPISODE_OF_PROCESS[0]
        _FIRST_EPISODE_OF_PROCESS[0] = False
        try:
            while not loop.finished.is_set():
                if self.stop_requested:
                    loop.request_stop(self.stop_requested)
                    break
                if time.monotonic() >= deadline:
                    loop.request_stop("time limit")
                    break
                if time.monotonic() >= next_disk_check:  # a statvfs per servo period, not one per 2 ms poll
                    next_disk_check = time.monotonic() + DISK_CHECK_EVERY_S
                    if self.free_disk_bytes(self.run_dir) < EPISODE_FREE_DISK_BYTES:
                        loop.request_stop("disk almost full", fault=True)
                        break
                if inflight is not None:
                    handle, request_ns, executed_at_request, q_ref = inflight
                    if handle.done:
                        _, error = handle.snapshot()
                        if error:
                            loop.request_stop(f"inference failed: {error}", fault=True)
                            break
                        skip = 0
                        if cfg.uad.mode == "rtc" and timings:
                            skip = min(
                                len(loop.executed) - executed_at_request,
                                cfg.policy.chunk_size - cfg.policy.executed_actions,
                            )
                        self._record_release(recorder, handle)
                        timings.append(self._timing(handle, request_ns))
                        last_latency_s = (handle.times.tail_release_ns - request_ns) / 1e9
                        if cfg.uad.mode == "rtc" and len(timings) > 1:
                            loop.offer_chunk(handle, q_ref, request_ns, skip)
                            self._last_offered = handle.chunk_id
                        inflight = None
                    elif (time.monotonic_ns() - request_ns) / 1e9 > cfg.safety.inference_stall_s:
                        loop.request_stop(f"inference stalled: chunk {handle.chunk_id} not done after "
                                          f"{cfg.safety.inference_stall_s} s", fault=True)  # fmt: skip
                        break
                if inflight is None and self._wants_chunk(loop, timings, last_latency_s, t_act):
                    if loop.need_chunk.is_set():  # observe at the moment the chunk is due, not before
                        _sleep_until_ns(loop.need_since_ns)
                    try:
                        obs, q_measured, _ = build_observation(cfg, hw, self.instruction)
                        q_ref = loop.chunk_reference(q_measured)
                    except (CameraStalled, StaleFeedbackError, ConnectionError) as exc:
                        loop.request_stop(f"observation: {exc}", fault=True)
                        break
                    request_ns = loop.need_since_ns if loop.need_chunk.is_set() else time.monotonic_ns()
                    kwargs = {}
                    if cfg.uad.mode == "rtc" and timings:
                        left = loop.current_left_over()
                        kwargs = {"inference_delay": math.ceil((last_latency_s or 0.0) / t_act),
                                  "prev_chunk_left_over": _as_tensor(left)}  # fmt: skip
                    try:
                        handle = self.engine.start_chunk(obs, **kwargs)
                    except InferenceError as exc:  # e.g. the remote link is down
                        loop.request_stop(f"inference: {exc}", fault=True)
                        break
                    handle.times.start_ns = request_ns
                    inflight = (handle, request_ns, len(loop.executed), q_ref)
                    if cfg.uad.mode != "rtc" or not timings:
                        loop.offer_chunk(handle, q_ref, request_ns)
                        self._last_offered = handle.chunk_id
                if on_status is not None:
                    warning = f"{recorder.dropped} log records dropped" if recorder and recorder.dropped else None
                    on_status(len(timings), len(loop.executed), running_aal, warning)
                time.sleep(0.002)
        except KeyboardInterrupt:
            loop.request_stop("operator stop (Ctrl-C)")
        except StopSignal as exc:  # SIGTERM / SIGHUP / SIGTSTP: the same controlled stop, then the run ends
            loop.request_stop(f"{exc.name} received: the run was told to end")
            ended_by = exc
        except Exception as exc:  # a bug in the conductor: the arm still stops and the record says why
            loop.request_stop(f"internal error {type(exc).__name__}: {exc}", fault=True)
        finally:
            loop.request_stop("episode ended")
            ended_by = _join_braking(loop) or ended_by
            camera_watchdog.stop()
        figures = compute_figures(loop.executed, timings, timings[0].request_ns if timings else start_ns,
                                  loop.action_period_ns)  # fmt: skip
        if recorder is not None:
            for chunk, timing in zip(figures.chunks, timings):
                recorder.latency(timing.tail_release_ns, chunk.aal_ms, chunk.dbl_ms, chunk.wait_ms, chunk.tick_delay_ms)
            recorder.event(time.monotonic_ns(), f"stop: {loop.stop_reason}", "WARN" if loop.faulted else "INFO")
            recorder.close()
        periods = np.diff(np.asarray(loop.tick_ns)) / 1e6 if len(loop.tick_ns) > 2 else np.zeros(1)
        motion = smoothness(loop.tick_ns, loop.tick_q_command, loop.executed, cfg.robot.servo_period_s, t_act)
        speeds_at = [
            speeds_at_action_start(loop.tick_ns, loop.tick_q_command, loop.executed, i, cfg.robot.servo_period_s)
            for i in range(cfg.policy.executed_actions)
        ]
        result = EpisodeResult(
            episode_id=episode_id, mode=cfg.uad.mode, parameters=self.parameters, started_at=started_at,
            duration_s=(time.monotonic_ns() - start_ns) / 1e9, chunks=len(timings),
            executed_actions=len(loop.executed), aal_ms=figures.aal_ms, dbl_ms=figures.dbl_ms,
            wait_ms=figures.wait_ms, hidden_ms=figures.hidden_ms, stop_reason=loop.stop_reason or "unknown",
            faulted=loop.faulted, stopped_at_rest=loop.stopped_at_rest, warmup=warmup,
            recording=str(recorder.path) if recorder else None,
            servo_period_ms={"p50": float(np.percentile(periods, 50)), "p99": float(np.percentile(periods, 99)),
                             "max": float(periods.max())},
            controller=loop.controller_figures(),
            dropped_log_records=recorder.dropped if recorder else 0, network_ms=figures.network_ms,
            per_chunk=[dataclasses.asdict(c) for c in figures.chunks],
            tick_delay_ms=figures.tick_delay_ms, tail_blocking_ms=figures.tail_blocking_ms,
            stops_inside_chunks=motion.stops_inside_chunks, stops_at_chunk_boundaries=motion.stops_at_boundaries,
            mean_sq_jerk_rad2_s6=motion.mean_sq_jerk_rad2_s6, time_in_motion_s=motion.time_in_motion_s,
            speed_at_action_start_rad_s=[float(np.median(v)) if v else 0.0 for v in speeds_at],
        )  # fmt: skip
        (self.run_dir / f"episode-{episode_id}.json").write_text(result.to_json() + "\n")
        if ended_by is not None:
            ended_by.result = result  # the run records it, then ends without asking anything
            raise ended_by
        return result

    def _wants_chunk(self, loop, timings, last_latency_s, t_act) -> bool:
        current, left, _ = loop.progress()
        consumed = self._last_offered is None or current == self._last_offered  # nothing offered is still waiting
        if self.cfg.uad.mode != "rtc" or not timings:
            return loop.need_chunk.is_set() and consumed
        delay_actions = math.ceil((last_latency_s or 0.0) / t_act)
        return consumed and left <= delay_actions + 1

    @staticmethod
    def _timing(handle, request_ns: int) -> ChunkTiming:
        t = handle.times
        return ChunkTiming(handle.chunk_id, request_ns, t.prefix_done_ns, t.urgent_release_ns, t.tail_release_ns,
                           handle.num_urgent, list(t.step_done_ns), t.network_ns)  # fmt: skip

    @staticmethod
    def _record_release(recorder, handle) -> None:
        if recorder is None:
            return
        actions, _ = handle.snapshot()
        u, t = handle.num_urgent, handle.times
        if u:
            recorder.actions(t.urgent_release_ns, "urgent", actions[:u])
        recorder.actions(t.tail_release_ns, "tail", actions[u:])
        if handle.ghost is not None:
            recorder.actions(t.tail_release_ns, "ghost", handle.ghost)


def _join_braking(loop) -> StopSignal | None:
    """Wait for the servo loop's controlled stop; a second Ctrl-C meanwhile cuts the braking short
    (Stop() at once), SIGTERM / SIGHUP / SIGTSTP let it finish. Returns the stop signal that came, if any."""
    signalled = None
    while True:
        try:
            loop.join()
            return signalled
        except KeyboardInterrupt:
            loop.stop_now()
        except StopSignal as exc:
            signalled = exc


def _sleep_until_ns(t_ns: int) -> None:
    delay = (t_ns - time.monotonic_ns()) / 1e9
    if delay > 0:
        time.sleep(delay)


def _as_tensor(actions):
    if actions is None:
        return None
    import torch

    return actions if isinstance(actions, torch.Tensor) else torch.as_tensor(np.asarray(actions), dtype=torch.float32)


def write_config(run_dir: Path, cfg: Config) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(dump_yaml(cfg))
