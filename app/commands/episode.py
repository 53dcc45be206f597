"""`nova-uad episode` and `nova-uad tune-u`."""

from __future__ import annotations

import contextlib
import dataclasses
from datetime import UTC, datetime
from pathlib import Path

import yaml

from app.config import REPO_ROOT, Config, require_calibration
from app.metrics.tune_u import store_cached
from app.runtime.episode import EpisodeRunner, connect_hardware, write_config
from app.runtime.session import SimWorld, build_engine, summarize, tune_key, tune_num_urgent


def _runs_dir(cfg: Config, override: str | None) -> Path:
    base = Path(override).absolute() if override else cfg.logging.runs_path()
    run = base / datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    run.mkdir(parents=True, exist_ok=True)
    return run


def run_episode_command(cfg: Config, args) -> int:
    require_calibration(cfg)
    loaded = None
    if args.stand_in is None and not cfg.policy.remote:
        from app.policy.loading import load_policy

        loaded = load_policy(cfg.policy)
    world = SimWorld(cfg) if args.mock else contextlib.nullcontext()
    with world:
        run_cfg = world.config() if args.mock else cfg
        engine, parameters = build_engine(run_cfg, loaded, args.stand_in)
        hw = connect_hardware(run_cfg, SimWorld.synthetic_factory if args.mock else None)
        try:
            run_dir = _runs_dir(cfg, args.runs_dir)
            write_config(run_dir, run_cfg)
            result = EpisodeRunner(run_cfg, engine, hw, args.instruction, run_dir, parameters).run(args.seconds)
        finally:
            engine.close()
            hw.close()
    summarize(result)
    return 1 if result.faulted else 0


def run_tune_u_command(cfg: Config, args) -> int:
    from app.policy.loading import load_policy

    loaded = load_policy(cfg.policy)
    tuning_cfg = dataclasses.replace(cfg, uad=dataclasses.replace(cfg.uad, mode="uad"))
    result = tune_num_urgent(tuning_cfg, loaded, args.trials)
    store_cached(tune_key(tuning_cfg), result)
    for u, blocking in result.blocking_ms.items():
        print(f"U={u}: mean tail blocking {blocking:.3f} ms")
    out = Path(args.output) if args.output else REPO_ROOT / "configs" / "tuned" / f"{cfg.robot.id}-u.yaml"
    out.parent.mkdir(parents=True, exist_ok=True)
    source = Path(args.config).resolve()
    overlay = {"extends": str(source), "uad": {"num_urgent": result.num_urgent}}
    header = (f"# written by nova-uad tune-u on {datetime.now(UTC).isoformat(timespec='seconds')}: device "
              f"{cfg.policy.device}, {cfg.policy.dtype}, N={cfg.uad.num_steps}, K={cfg.uad.urgent_steps}, "
              f"S={cfg.policy.executed_actions}, {cfg.policy.action_rate_hz} Hz\n")  # fmt: skip
    out.write_text(header + yaml.safe_dump(overlay, sort_keys=False))
    print(f"U={result.num_urgent}: wrote {out} (use it with --config {out})")
    return 0
