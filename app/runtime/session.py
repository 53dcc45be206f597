"""Putting an episode together: the engine (with U resolved), the simulated world, the result."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Protocol

from app.config import Config
from app.errors import UserError
from app.metrics.timeline import ChunkTiming
from app.metrics.tune_u import (
    BLOCKING_THRESHOLD_MS,
    NoUrgentCountQualifies,
    TuneResult,
    cache_key,
    checkpoint_identity,
    device_model,
    load_cached,
    sampler_version,
    store_cached,
    tune_u,
)

if TYPE_CHECKING:  # the policy stack (torch, LeRobot) loads only where an engine is built
    from app.policy.engine import EngineSettings, InferenceEngine


def synthetic_observation(cfg: Config, seed: int = 0) -> dict:
    import torch

    g = torch.Generator().manual_seed(seed)
    cams = {c.name: c for c in cfg.cameras}
    obs = {
        f"observation.images.{key}": torch.rand(3, cams[cam].height, cams[cam].width, generator=g)
        for key, cam in cfg.policy.features.images.items()
    }
    obs["observation.state"] = torch.zeros(sum(c.size for c in cfg.policy.features.state))
    obs["task"] = "tune"
    return obs


def tune_num_urgent(cfg: Config, loaded, trials: int = 5) -> TuneResult:
    """Measure tail blocking for U = 1..S-1 with the real engine on this device (no arm motion)."""
    from app.policy.engine import EngineSettings, InferenceEngine

    obs = synthetic_observation(cfg)

    engines: dict[int, InferenceEngine] = {}

    def sample(u: int) -> ChunkTiming:
        if u not in engines:  # one engine (and worker thread) per U, closed below
            c = dataclasses.replace(cfg, uad=dataclasses.replace(cfg.uad, mode="uad", num_urgent=u))
            engines[u] = InferenceEngine(loaded, EngineSettings.from_config(c), cfg.policy.features.action_layout)
        engine = engines[u]
        handle = engine.start_chunk(obs)
        handle.wait_all(timeout=60)
        t = handle.times
        return ChunkTiming(handle.chunk_id, t.start_ns, t.prefix_done_ns, t.urgent_release_ns, t.tail_release_ns, u)

    try:
        return tune_u(sample, cfg.policy.executed_actions, 1.0 / cfg.policy.action_rate_hz, trials)
    finally:
        for engine in engines.values():
            engine.close()


def tune_key(cfg: Config, remote: bool = False) -> str:
    import torch

    from app.policy.loading import resolve

    p, u = cfg.policy, cfg.uad
    return cache_key(checkpoint_identity(resolve(p.checkpoint_dir)), p.device, p.dtype, u.num_steps, u.urgent_steps,
                     p.executed_actions, 1.0 / p.action_rate_hz, remote, device_model(p.device),
                     torch.get_num_threads(), sampler_version())  # fmt: skip


def resolve_num_urgent(cfg: Config, loaded, log=print) -> int:
    """U from the config, the tuning cache, or a tuning run now; refuses when none qualifies."""
    if cfg.uad.num_urgent != "auto":
        return int(cfg.uad.num_urgent)
    key = tune_key(cfg)
    cached = load_cached(key)
    if cached is not None:
        log(f"uad.num_urgent: auto -> U={cached} (cached tuning for this checkpoint, device and timing)")
        return cached
    log("uad.num_urgent: auto -> tuning U now (nova-uad tune-u does this ahead of time) ...")
    try:
        result = tune_num_urgent(cfg, loaded)
    except NoUrgentCountQualifies as exc:
        raise UserError(str(exc)) from None
    store_cached(key, result)
    blocking = result.blocking_ms[result.num_urgent]
    log(f"uad.num_urgent: auto -> U={result.num_urgent} (mean tail blocking {blocking:.3f} ms)")
    return result.num_urgent


class EngineStandIn(Protocol):
    """An engine in place of the policy (the benches' sleeping one): its prefix and step times are known."""

    t_vlm_s: float
    t_d_s: float

    def build(self, cfg: Config, settings: EngineSettings): ...


def build_engine(cfg: Config, loaded=None, stand_in: EngineStandIn | None = None, log=print):
    """(engine, parameters) for the config's mode; with ``stand_in``, its engine instead of the policy's."""
    from app.policy.engine import EngineSettings, InferenceEngine

    u = cfg.uad
    if cfg.policy.remote:
        from app.remote.client import RemoteEngine

        engine = RemoteEngine(cfg).connect()
        return engine, {"mode": u.mode, "remote": cfg.policy.remote, "num_urgent": "server", "policy": "remote",
                        "chunk_size": cfg.policy.chunk_size, "executed_actions": cfg.policy.executed_actions,
                        "action_rate_hz": cfg.policy.action_rate_hz}  # fmt: skip
    num_urgent = None
    if u.mode == "uad":
        if stand_in is not None and u.num_urgent == "auto":
            t_vlm, t_d = int(stand_in.t_vlm_s * 1e9), int(stand_in.t_d_s * 1e9)

            def sample(n_u: int) -> ChunkTiming:  # the sleeping model's timing is known exactly
                return ChunkTiming(0, 0, t_vlm, t_vlm + u.urgent_steps * t_d, t_vlm + u.num_steps * t_d, n_u)

            num_urgent = tune_u(sample, cfg.policy.executed_actions, 1.0 / cfg.policy.action_rate_hz, 1).num_urgent
        elif stand_in is None:
            num_urgent = resolve_num_urgent(cfg, loaded, log)
        else:
            num_urgent = int(u.num_urgent)
    settings = EngineSettings.from_config(cfg, num_urgent)
    parameters = {
        "mode": u.mode, "num_steps": settings.schedule.num_steps, "urgent_steps": settings.schedule.urgent_steps,
        "num_urgent": 0 if settings.schedule.is_vanilla else settings.schedule.num_urgent,
        "reconcile": settings.schedule.reconcile, "ghost_correction": settings.ghost_correction,
        "chunk_size": cfg.policy.chunk_size, "executed_actions": cfg.policy.executed_actions,
        "action_rate_hz": cfg.policy.action_rate_hz, "policy": "sleeping" if stand_in else cfg.policy.checkpoint_dir,
    }  # fmt: skip
    if stand_in is not None:
        return stand_in.build(cfg, settings), parameters
    return InferenceEngine(loaded, settings, cfg.policy.features.action_layout), parameters


class SimWorld:
    """The mock controller in a child process (the gripper and cameras are simulated by connect_hardware)."""

    def __init__(self, cfg: Config, mock_realtime_priority: int = 0):
        from drivers.mock.controller import MockSettings
        from drivers.mock.process import MockProcess

        self.cfg = cfg
        self.mock = MockProcess(MockSettings(firmware=cfg.robot.firmware, realtime_priority=mock_realtime_priority,
                                             initial_joints_rad=tuple(cfg.robot.home_joints_rad)))  # fmt: skip

    def __enter__(self) -> SimWorld:
        self.mock.start()
        return self

    def __exit__(self, *exc) -> None:
        self.mock.stop()

    def config(self) -> Config:
        robot = dataclasses.replace(self.cfg.robot, address="127.0.0.1", dashboard_port=self.mock.dashboard_port,
                                    feedback_port=self.mock.feedback_port,
                                    motion_port=self.mock.motion_port or self.cfg.robot.motion_port)  # fmt: skip
        return dataclasses.replace(self.cfg, robot=robot)

    @staticmethod
    def synthetic_factory(arm, kinematics, calibration_board: bool = False):
        """Synthetic cameras that render the arm where its feedback says it is."""
        last = {"q": arm.state().q_rad}

        def joints():
            try:
                last["q"] = arm.state().q_rad
            except (RuntimeError, ConnectionError):
                pass  # the watchdogs report stale feedback; the camera keeps its last view
            return last["q"]

        return SimWorld.camera_factory(joints, kinematics, calibration_board)

    @staticmethod
    def camera_factory(joints, kinematics, calibration_board: bool = False):
        """Synthetic cameras that render the arm at ``joints()`` (an open_camera factory)."""
        from drivers.mock.cameras import SyntheticCamera, SyntheticCameraConfig

        def make(name: str, width: int, height: int, fps: int):
            view = "wrist" if name == "wrist" else "front"
            config = SyntheticCameraConfig(fps=fps, width=width, height=height, view=view,
                                           calibration_board=calibration_board)  # fmt: skip
            return SyntheticCamera(config, joints, kinematics)

        return make


def summarize(result, out=print) -> None:
    out(f"episode {result.episode_id} ({result.mode}, {result.parameters.get('num_urgent', 0)} urgent): "
        f"{result.chunks} chunks, {result.executed_actions} actions in {result.duration_s:.1f} s")  # fmt: skip
    out(
        f"  AAL {result.aal_ms:.2f} ms   DBL {result.dbl_ms:.2f} ms per chunk   waits {result.wait_ms:.1f} ms"
        + (f"   link {result.network_ms:.2f} ms per chunk" if result.network_ms else "")
    )
    out(f"  tick delay {result.tick_delay_ms:.2f} ms per action (beside AAL)   stops: "
        f"{result.stops_inside_chunks} inside chunks, {result.stops_at_chunk_boundaries} at chunk boundaries   "
        f"jerk {result.mean_sq_jerk_rad2_s6:.3g} rad^2/s^6")  # fmt: skip
    if result.mode == "uad":
        out(f"  mean tail blocking {result.tail_blocking_ms:.3f} ms per chunk")
        if result.tail_blocking_ms > BLOCKING_THRESHOLD_MS:
            u = result.parameters.get("num_urgent")
            out(
                f"  warning: tail blocking above the {BLOCKING_THRESHOLD_MS} ms rule: U={u} no longer hides the "
                "tail on this machine's load (nova-uad tune-u, or --set uad.num_urgent=...)"
            )
    out(f"  servo period p50 {result.servo_period_ms['p50']:.2f} ms  p99 {result.servo_period_ms['p99']:.2f} ms  "
        f"max {result.servo_period_ms['max']:.2f} ms")  # fmt: skip
    c = result.controller
    where = f"controller process ({c['realtime']}), CPU {c['cpu_percent']:.1f}%" if c["process"] else c["realtime"]
    out(f"  servo loop: {where}, {c['overruns']} overruns, {c.get('rebases', 0)} re-based after a gap, "
        f"{c.get('over_margin_plans', 0)} plans not brought under the planning margin")  # fmt: skip
    out(f"  stop: {result.stop_reason} ({'at rest' if result.stopped_at_rest else 'NOT at rest'})")
    if result.recording:
        out(f"  recording: {result.recording}  (open with: rerun {result.recording})")
