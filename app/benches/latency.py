"""`nova-uad bench latency`: Vanilla (N), Vanilla (N=1), RTC and UAD side by side on the mock.

Every mode runs through the real threaded runtime (servo loop, feedback, cameras, gripper,
recorder) against the mock controller in a child process. By default the policy is the
sleeping stand-in (T_VLM 130 ms, T_D 20 ms, the paper's real-robot shape), so the runtime, not a
network, is what is measured for AAL and DBL; ``--policy tiny`` runs the tiny pi0.5 and so puts
real CPU load next to the servo loop (the figures that decide threads versus a process).

Per mode it prints the measured AAL beside the Appendix-B model's AAL computed from the same
run's measured T_VLM and T_D (timeline.analytic_aal_ms, Eq. 10 / 11), their ratio, the stops per
chunk and the commanded joints' mean squared jerk (app.metrics.smoothness), and for UAD the
commanded speed at the start of action U against vanilla's at the same action. RTC has no model
figure: Appendix B models one inference per S actions starting when the controller needs them,
while RTC starts the next inference during execution (its ideal-overlap floor is 0).
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np

from app.benches.mock_episode import mock_episodes
from app.benches.sleeping_engine import SleepingStandIn
from app.config import Config
from app.metrics.timeline import analytic_aal_ms

MODES = (("vanilla", {"uad.mode": "vanilla"}), ("n1", {"uad.mode": "n1"}), ("rtc", {"uad.mode": "rtc"}),
         ("uad", {"uad.mode": "uad"}), ("uad-u1", {"uad.mode": "uad", "uad.num_urgent": 1}),
         ("uad-u2", {"uad.mode": "uad", "uad.num_urgent": 2}),
         ("uad-u4", {"uad.mode": "uad", "uad.num_urgent": 4}))  # fmt: skip
MODEL_TOLERANCE = 0.05  # measured AAL within 5 % of the Appendix-B model
SPEED_TOLERANCE = 0.02
JERK_TOLERANCE = 0.10
RTC_MODEL = "n/a: App. B models no inference overlapping the previous chunk's execution (RTC's ideal floor is 0)"


def whole_chunks(result, executed_actions: int) -> tuple[list[dict], float, float]:
    """(complete chunks, AAL, DBL) of an episode: one cut by its time limit mid-chunk would spread that
    chunk's wait over fewer actions and bias the figures."""
    chunks = [c for c in result.per_chunk if c["actions"] == executed_actions] or result.per_chunk
    aal = sum(c["wait_ms"] for c in chunks) / max(1, sum(c["actions"] for c in chunks))
    dbl = float(np.mean([c["dbl_ms"] for c in chunks])) if chunks else 0.0
    return chunks, aal, dbl


def _with(cfg: Config, sets: dict) -> Config:
    uad = dataclasses.replace(cfg.uad, mode=sets["uad.mode"], num_urgent=sets.get("uad.num_urgent", cfg.uad.num_urgent))
    return dataclasses.replace(cfg, uad=uad)


PAPER_SHAPED = SleepingStandIn()


def run_latency_bench(cfg: Config, seconds: float, policy: str, sleeping: SleepingStandIn = PAPER_SHAPED) -> dict:
    with tempfile.TemporaryDirectory(prefix="nova-uad-bench-") as tmp:  # the tiny checkpoint, while it runs
        return _run_latency_bench(cfg, seconds, policy, sleeping, Path(tmp))


def _run_latency_bench(cfg: Config, seconds: float, policy: str, sleeping: SleepingStandIn, tmp: Path) -> dict:
    loaded = None
    if policy == "tiny":
        from app.policy.loading import load_policy
        from app.policy.tiny import TOKENIZER_SUBDIR, make_tiny_policy

        ckpt = make_tiny_policy(tmp / "tiny", cfg)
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
            stand_in = sleeping if policy == "sleeping" else None
            with mock_episodes(mode_cfg, Path(runs), loaded, stand_in) as episodes:
                run_cfg, params = episodes.cfg, episodes.parameters
                # a short warm-up episode, left out of the figures as in the paper; then back to the home pose,
                # so that every mode's episode moves the same joints (joint speed depends on the pose: from
                # where each warm-up ended, vanilla's and UAD's speeds at action U differed by 2-3%)
                episodes.run(1.0)
                episodes.hw.arm.move_to_joints(np.asarray(run_cfg.robot.home_joints_rad, dtype=float))
                result = episodes.run(seconds)
            chunks, aal, dbl = whole_chunks(result, run_cfg.policy.executed_actions)
            row = {
                "mode": name, "aal_ms": aal, "dbl_ms": dbl, "chunks": len(chunks),
                "stop_reason": result.stop_reason, "num_urgent": params["num_urgent"],
                "t_vlm_ms": float(np.mean([c["t_vlm_ms"] for c in chunks])) if chunks else 0.0,
                "t_d_ms": float(np.mean([c["t_d_ms"] for c in chunks])) if chunks else 0.0,
                "tick_delay_ms": result.tick_delay_ms, "tail_blocking_ms": result.tail_blocking_ms,
                "stops_inside_chunks": result.stops_inside_chunks,
                "stops_at_chunk_boundaries": result.stops_at_chunk_boundaries,
                "stops_per_chunk": (result.stops_inside_chunks + result.stops_at_chunk_boundaries)
                / max(1, result.chunks),
                "mean_sq_jerk_rad2_s6": result.mean_sq_jerk_rad2_s6,
                "speed_at_action_start_rad_s": result.speed_at_action_start_rad_s,
            }  # fmt: skip
            s_exec, t_act_ms = run_cfg.policy.executed_actions, 1000.0 / run_cfg.policy.action_rate_hz
            n, k, u = params["num_steps"], params["urgent_steps"], params["num_urgent"]
            if name == "rtc":
                row["analytic_model_ms"], row["model_ratio"], row["analytic_model_note"] = None, None, RTC_MODEL
            else:
                model = analytic_aal_ms(row["t_vlm_ms"], row["t_d_ms"], n, k, u, s_exec, t_act_ms)
                row["analytic_model_ms"] = model
                row["model_ratio"] = aal / model if model > 0 else None
            if u:
                row["analytic_floor_ms"] = (row["t_vlm_ms"] + k * row["t_d_ms"]) / s_exec
            rows.append(row)
            servo.append(result.servo_period_ms)
    vanilla = next(r for r in rows if r["mode"] == "vanilla")
    for r in rows:
        r["speedup"] = vanilla["aal_ms"] / r["aal_ms"] if r["aal_ms"] > 0 else float("inf")
        if r["mode"].startswith("uad"):
            u = r["num_urgent"]
            mine, theirs = r["speed_at_action_start_rad_s"][u], vanilla["speed_at_action_start_rad_s"][u]
            r["speed_ratio_at_u"] = mine / theirs if theirs > 0 else None
            # the control: before action U-1 the modes execute alike, so a ratio there comes from the chunks'
            # starts (the chunk reference is read while the arm still brakes), not from UAD
            if u >= 3:  # actions 0 and 1 start from rest: no ratio to speak of
                mine, theirs = r["speed_at_action_start_rad_s"][u - 2], vanilla["speed_at_action_start_rad_s"][u - 2]
                r["speed_ratio_at_u_minus_2"] = mine / theirs if theirs > 0 else None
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


def targets(result: dict) -> list[tuple[str, bool, str]]:
    """(target, met, the figures behind it) for the issue-14 targets."""
    rows = {r["mode"]: r for r in result["modes"]}
    vanilla = rows["vanilla"]
    out = []
    for r in result["modes"]:
        if r["mode"] == "rtc":
            continue
        ratio = r["model_ratio"]
        ok = ratio is not None and abs(ratio - 1) <= MODEL_TOLERANCE
        out.append((f"{r['mode']}: AAL within 5% of the model", ok,
                    f"{r['aal_ms']:.2f} vs {r['analytic_model_ms']:.2f} ms"
                    + (f", ratio {ratio:.3f}" if ratio is not None else "")))  # fmt: skip
    for r in result["modes"]:
        if not r["mode"].startswith("uad"):
            continue
        extra = r["stops_per_chunk"] - vanilla["stops_per_chunk"]
        out.append((f"{r['mode']}: no more stops per chunk than vanilla", extra <= 0,
                    f"{r['stops_per_chunk']:.2f} vs {vanilla['stops_per_chunk']:.2f}"))  # fmt: skip
        ratio = r["speed_ratio_at_u"]
        out.append((f"{r['mode']}: speed at action U={r['num_urgent']} within 2% of vanilla's",
                    ratio is not None and abs(ratio - 1) <= SPEED_TOLERANCE,
                    (f"ratio {ratio:.3f}" if ratio is not None else "vanilla did not move there")
                    + (f" (at U-2, where the modes do not differ yet: {r['speed_ratio_at_u_minus_2']:.3f})"
                       if r.get("speed_ratio_at_u_minus_2") is not None else "")))  # fmt: skip
        jerk = r["mean_sq_jerk_rad2_s6"] / vanilla["mean_sq_jerk_rad2_s6"] if vanilla["mean_sq_jerk_rad2_s6"] else None
        out.append((f"{r['mode']}: jerk within 10% of vanilla's", jerk is not None and abs(jerk - 1) <= JERK_TOLERANCE,
                    f"ratio {jerk:.3f}" if jerk is not None else "vanilla has no jerk figure"))  # fmt: skip
    return out


def main_latency_bench(args, cfg: Config) -> int:
    result = run_latency_bench(cfg, args.seconds, args.policy)
    result["targets"] = [{"target": t, "met": ok, "figures": f} for t, ok, f in targets(result)]
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print_latency(result)
    return 0


def print_latency(result: dict) -> None:
    print(f"bench latency: {result['policy']} policy, {result['seconds_per_mode']:.0f} s per mode on the mock")
    print(f"{'mode':<9}{'U':>3}{'AAL ms':>9}{'model ms':>10}{'ratio':>7}{'tick ms':>9}{'DBL ms':>8}{'speedup':>9}"
          f"{'stops/ch':>10}{'jerk rad2/s6':>14}{'v(U) ratio':>12}")  # fmt: skip
    for r in result["modes"]:
        model = f"{r['analytic_model_ms']:.2f}" if r["analytic_model_ms"] is not None else "n/a"
        ratio = f"{r['model_ratio']:.3f}" if r["model_ratio"] is not None else "n/a"
        speed = f"{r['speed_ratio_at_u']:.3f}" if r.get("speed_ratio_at_u") is not None else "-"
        print(f"{r['mode']:<9}{r['num_urgent']:>3}{r['aal_ms']:>9.2f}{model:>10}{ratio:>7}{r['tick_delay_ms']:>9.2f}"
              f"{r['dbl_ms']:>8.2f}{r['speedup']:>9.2f}{r['stops_per_chunk']:>10.2f}{r['mean_sq_jerk_rad2_s6']:>14.4g}"
              f"{speed:>12}")  # fmt: skip
    print(f"rtc model: {RTC_MODEL}")
    s = result["servo"]
    print(f"servo period (target {s['period_target_ms']:.0f} ms): p50 {s['p50_ms']:.2f}  p99 {s['p99_ms']:.2f}  "
          f"max {s['max_ms']:.2f} ms")  # fmt: skip
    print("targets (sleeping model, 20 Hz, one run):" if result["policy"] == "sleeping" else "targets:")
    for t in result["targets"]:
        print(f"  {'met    ' if t['met'] else 'NOT met'}  {t['target']}: {t['figures']}")
    print(f"  {'met    ' if s['p99_ms'] - s['period_target_ms'] <= 1.0 else 'NOT met'}  servo error p99 <= 1 ms")
