"""`nova-uad bench latency`: Vanilla (N), Vanilla (N=1), RTC and UAD side by side on the mock.

Every mode runs through the real threaded runtime (servo loop, feedback, cameras, gripper,
recorder) against the mock controller in a child process. By default the policy is the
sleeping stand-in (T_VLM 130 ms, T_D 20 ms, the paper's real-robot shape), so the runtime, not a
network, is what is measured for AAL and DBL; ``--policy tiny`` runs the tiny pi0.5 and so puts
real CPU load next to the servo loop (the figures that decide threads versus a process).
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np

from app.config import Config
from app.runtime.episode import EpisodeRunner, connect_hardware
from app.runtime.session import SimWorld, build_engine
from app.runtime.timeline import analytic_aal_ms

MODES = (("vanilla", {"uad.mode": "vanilla"}), ("n1", {"uad.mode": "n1"}), ("rtc", {"uad.mode": "rtc"}),
         ("uad", {"uad.mode": "uad"}))  # fmt: skip


def whole_chunks(result, executed_actions: int) -> tuple[list[dict], float, float]:
    """(complete chunks, AAL, DBL) of an episode: one cut by its time limit mid-chunk would spread that
    chunk's wait over fewer actions and bias the figures."""
    chunks = [c for c in result.per_chunk if c["actions"] == executed_actions] or result.per_chunk
    aal = sum(c["wait_ms"] for c in chunks) / max(1, sum(c["actions"] for c in chunks))
    dbl = float(np.mean([c["dbl_ms"] for c in chunks])) if chunks else 0.0
    return chunks, aal, dbl


def _with(cfg: Config, sets: dict) -> Config:
    uad = dataclasses.replace(cfg.uad, mode=sets["uad.mode"])
    return dataclasses.replace(cfg, uad=uad)


def run_latency_bench(cfg: Config, seconds: float, policy: str, sleeping=(0.130, 0.020)) -> dict:
    loaded = None
    if policy == "tiny":
        from app.policy.loading import load_policy
        from app.policy.tiny import TOKENIZER_SUBDIR, make_tiny_policy

        tmp = Path(tempfile.mkdtemp(prefix="nova-uad-bench-"))
        ckpt = make_tiny_policy(tmp, cfg)
        policy_cfg = dataclasses.replace(
            cfg.policy, checkpoint_dir=str(ckpt), tokenizer_dir=str(ckpt / TOKENIZER_SUBDIR)
        )
        cfg = dataclasses.replace(cfg, policy=policy_cfg)
        loaded = load_policy(cfg.policy)
    elif policy != "sleeping":
        from app.policy.loading import load_policy

        loaded = load_policy(cfg.policy)
    rows, servo = [], []
    with tempfile.TemporaryDirectory(prefix="nova-uad-latency-") as runs:
        for name, sets in MODES:
            mode_cfg = _with(cfg, sets)
            with SimWorld(mode_cfg) as world:
                run_cfg = world.config()
                engine, params = build_engine(run_cfg, loaded, sleeping if policy == "sleeping" else None,
                                              log=lambda *_: None)  # fmt: skip
                hw = connect_hardware(run_cfg, SimWorld.synthetic_factory)
                try:
                    # a short warm-up episode, left out of the figures as in the paper
                    EpisodeRunner(run_cfg, engine, hw, "press the button", Path(runs), params).run(1.0)
                    result = EpisodeRunner(run_cfg, engine, hw, "press the button", Path(runs), params).run(seconds)
                finally:
                    engine.close()
                    hw.close()
            chunks, aal, dbl = whole_chunks(result, run_cfg.policy.executed_actions)
            row = {
                "mode": name, "aal_ms": aal, "dbl_ms": dbl, "chunks": len(chunks),
                "stop_reason": result.stop_reason, "num_urgent": params["num_urgent"],
                "t_vlm_ms": float(np.mean([c["t_vlm_ms"] for c in chunks])) if chunks else 0.0,
                "t_d_ms": float(np.mean([c["t_d_ms"] for c in chunks])) if chunks else 0.0,
            }  # fmt: skip
            if name == "uad":
                n, k, u = params["num_steps"], params["urgent_steps"], params["num_urgent"]
                t_d = row["t_d_ms"]
                row["analytic_floor_ms"] = (row["t_vlm_ms"] + k * t_d) / run_cfg.policy.executed_actions
                row["analytic_model_ms"] = analytic_aal_ms(row["t_vlm_ms"], t_d, n, k, u,
                                                           run_cfg.policy.executed_actions,
                                                           1000.0 / run_cfg.policy.action_rate_hz)  # fmt: skip
            rows.append(row)
            servo.append(result.servo_period_ms)
    vanilla = next(r for r in rows if r["mode"] == "vanilla")
    for r in rows:
        r["speedup"] = vanilla["aal_ms"] / r["aal_ms"] if r["aal_ms"] > 0 else float("inf")
    return {
        "policy": policy,
        "seconds_per_mode": seconds,
        "modes": rows,
        "servo": {
            "period_target_ms": cfg.robot.servo_period_s * 1e3,
            "p50_ms": float(np.median([s["p50"] for s in servo])),
            "p99_ms": float(max(s["p99"] for s in servo)),
            "max_ms": float(max(s["max"] for s in servo)),
        },
    }


def main_latency_bench(args, cfg: Config) -> int:
    result = run_latency_bench(cfg, args.seconds, args.policy)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"bench latency: {result['policy']} policy, {result['seconds_per_mode']:.0f} s per mode on the mock")
    print(f"{'mode':<9}{'U':>3}{'AAL ms':>9}{'DBL ms':>9}{'speedup':>9}{'floor ms':>10}")
    for r in result["modes"]:
        floor = f"{r['analytic_floor_ms']:.2f}" if "analytic_floor_ms" in r else "-"
        print(
            f"{r['mode']:<9}{r['num_urgent']:>3}{r['aal_ms']:>9.2f}{r['dbl_ms']:>9.2f}{r['speedup']:>9.2f}{floor:>10}"
        )
    s = result["servo"]
    print(f"servo period (target {s['period_target_ms']:.0f} ms): p50 {s['p50_ms']:.2f}  p99 {s['p99_ms']:.2f}  "
          f"max {s['max_ms']:.2f} ms")  # fmt: skip
    uad = next(r for r in result["modes"] if r["mode"] == "uad")
    ok = uad["aal_ms"] <= 1.10 * uad["analytic_floor_ms"] + 0.5
    print(
        f"UAD AAL within 1.10x floor + 0.5 ms: {'met' if ok else 'NOT met'}; "
        f"servo error p99 <= 1 ms: {'met' if s['p99_ms'] - s['period_target_ms'] <= 1.0 else 'NOT met'}"
    )
    return 0
