"""Benchmarks that print figures: `nova-uad bench inference|fidelity`.

Both run the tiny pi0.5 by default (built in a temporary directory through the same save and
load path as a real checkpoint) or any checkpoint given with --checkpoint/--tokenizer;
``--full-size`` builds the full pi0.5 architecture with random weights directly on the
configured device (a GPU; on a CPU in bfloat16 it is slow but enough for a per-step ratio).

`bench inference` runs the modes interleaved (one chunk of each in turn, ``repeats`` rounds), so a
drift in the machine's load hits them alike. Per mode: T_VLM, T_D (the mean expert-step window,
as the timeline bounds it: from the previous step stamp, or the urgent release, to the step's own
stamp), the time to urgent release and to the full chunk, the expert passes counted by a forward
hook on the action expert's output (UAD must make exactly N: the paper's "no extra model calls"), and the
per-token-time overhead: T_D of the mode minus T_D of vanilla N, in ms per expert step.
"""

from __future__ import annotations

import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from app.config import Config
from app.metrics.timeline import ChunkTiming, expert_step_windows
from app.policy.loading import LoadedPolicy, apply_torch_threads, load_policy
from app.policy.uad import ChunkTimes, UADSchedule, sample_chunk

FULL_SIZE_REPEATS = 2  # a full-size chunk takes many seconds on a CPU
TINY_REPEATS = 20


def bench_policy(cfg: Config, checkpoint: str | None, tokenizer: str | None, full_size: bool) -> LoadedPolicy:
    apply_torch_threads(cfg.policy)
    if full_size:
        return _full_size_policy(cfg)
    if checkpoint:
        pc = dataclasses.replace(
            cfg.policy, checkpoint_dir=checkpoint, tokenizer_dir=tokenizer or cfg.policy.tokenizer_dir
        )
        return load_policy(pc)
    from app.policy.tiny import TOKENIZER_SUBDIR, make_tiny_policy

    with tempfile.TemporaryDirectory(prefix="nova-uad-tiny-") as tmp:
        directory = make_tiny_policy(tmp, cfg)
        tokenizer_dir = str(directory / TOKENIZER_SUBDIR)
        loaded = load_policy(
            dataclasses.replace(cfg.policy, checkpoint_dir=str(directory), tokenizer_dir=tokenizer_dir)
        )
    return dataclasses.replace(loaded, checkpoint_dir=Path("<fresh tiny pi0.5>"))


def _full_size_policy(cfg: Config) -> LoadedPolicy:
    """pi0.5 at its real sizes (PaliGemma 2B + Gemma 300M expert), random weights, no tokenizer."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    from app.policy.tiny import randomise_time_conditioning

    features = cfg.policy.features
    inputs = {f"observation.images.{k}": PolicyFeature(FeatureType.VISUAL, (3, 224, 224)) for k in features.images}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (sum(c.size for c in features.state),))
    config = PI05Config(
        dtype=cfg.policy.dtype,
        device=cfg.policy.device,
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (features.action_dim,))},
    )
    with torch.device(cfg.policy.device):
        policy = PI05Policy(config)
    randomise_time_conditioning(policy)
    policy.eval()
    return LoadedPolicy(policy, None, None, Path("<full-size random>"), None)


def _batch(loaded: LoadedPolicy, cfg: Config, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    features = cfg.policy.features
    device = next(loaded.policy.parameters()).device
    if loaded.preprocessor is None:  # full-size random model: a batch of the model's own input form
        policy_cfg = loaded.policy.config
        batch = {k: torch.rand(1, 3, 224, 224, generator=g).to(device) for k in policy_cfg.image_features}
        batch["observation.language.tokens"] = torch.randint(0, 1000, (1, 200), generator=g).to(device)
        batch["observation.language.attention_mask"] = torch.ones(1, 200, dtype=torch.bool, device=device)
        return batch
    cams = {c.name: c for c in cfg.cameras}
    obs = {
        f"observation.images.{key}": torch.rand(3, cams[cam].height, cams[cam].width, generator=g)
        for key, cam in features.images.items()
    }
    obs["observation.state"] = torch.rand(sum(c.size for c in features.state), generator=g) * 0.2
    obs["task"] = "press the button"
    return obs


def _timed_chunk(loaded: LoadedPolicy, obs: dict, schedule: UADSchedule, noise: torch.Tensor):
    times = ChunkTimes(start_ns=time.monotonic_ns())
    batch = loaded.preprocessor(obs) if loaded.preprocessor is not None else obs
    sample_chunk(loaded.policy, batch, schedule, noise=noise, times=times)
    return times


class ExpertPassCounter:
    """Counts action-expert passes with a forward hook on its output projection, which every expert pass
    ends in (LeRobot calls the Gemma expert's ``forward`` directly, which bypasses hooks on it)."""

    def __init__(self, policy):
        self.count = 0
        self._handle = policy.model.action_out_proj.register_forward_hook(self._hook)

    def _hook(self, *_):
        self.count += 1

    def close(self) -> None:
        self._handle.remove()


def mean_step_ms(t: ChunkTimes) -> float:
    timing = ChunkTiming(0, t.start_ns, t.prefix_done_ns, t.urgent_release_ns, t.tail_release_ns, 0,
                         list(t.step_done_ns))  # fmt: skip
    windows = expert_step_windows(timing)
    return sum(b - a for a, b in windows) / len(windows) / 1e6


def run_inference_bench(cfg: Config, loaded: LoadedPolicy, repeats: int, num_urgent: int) -> dict:
    policy_cfg = loaded.policy.config
    device = next(loaded.policy.parameters()).device
    n = cfg.uad.num_steps
    schedules = {
        f"vanilla N={n}": UADSchedule.vanilla(n),
        "vanilla N=1": UADSchedule.vanilla(1),
        f"uad N={n} K=1 U={num_urgent}": UADSchedule(n, 1, num_urgent, reconcile=True),
    }
    obs = _batch(loaded, cfg)
    noise = torch.randn(1, policy_cfg.chunk_size, policy_cfg.max_action_dim, device=device)
    for schedule in schedules.values():  # warm-up, left out as in the paper
        _timed_chunk(loaded, obs, schedule, noise)
    figures = {name: {"vlm": [], "step": [], "urgent": [], "full": [], "passes": []} for name in schedules}
    counter = ExpertPassCounter(loaded.policy)
    try:
        for _ in range(repeats):  # interleaved: one chunk of each mode per round
            for name, schedule in schedules.items():
                before = counter.count
                t = _timed_chunk(loaded, obs, schedule, noise)
                f = figures[name]
                f["passes"].append(counter.count - before)
                f["vlm"].append((t.prefix_done_ns - t.start_ns) / 1e6)
                f["step"].append(mean_step_ms(t))
                f["urgent"].append((t.urgent_release_ns - t.start_ns) / 1e6)
                f["full"].append((t.tail_release_ns - t.start_ns) / 1e6)
    finally:
        counter.close()
    reference = statistics.median(figures[f"vanilla N={n}"]["step"])
    rows = []
    for name, schedule in schedules.items():
        f = figures[name]
        t_d = statistics.median(f["step"])
        rows.append(
            {
                "mode": name,
                "num_steps": schedule.num_steps,
                "t_vlm_ms": statistics.median(f["vlm"]),
                "t_d_ms": t_d,
                "urgent_release_ms": statistics.median(f["urgent"]),
                "full_chunk_ms": statistics.median(f["full"]),
                "expert_passes": max(f["passes"]),
                "expert_passes_as_expected": all(p == schedule.num_steps for p in f["passes"]),
                "step_overhead_ms": t_d - reference,
                "step_ratio": t_d / reference if reference > 0 else None,
            }
        )
    return {
        "device": str(device),
        "dtype": str(next(loaded.policy.parameters()).dtype),
        "checkpoint": str(loaded.checkpoint_dir),
        "repeats": repeats,
        "interleaved": True,
        "modes": rows,
    }


def _rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.linalg.norm(a - b) / torch.linalg.norm(b))


def run_fidelity_bench(cfg: Config, loaded: LoadedPolicy, seeds: int) -> dict:
    """Relative L2 of urgent, tail and ghost actions against vanilla N (the paper's Fig. 3)."""
    policy = loaded.policy
    device = next(policy.parameters()).device
    pcfg = policy.config
    n, s = cfg.uad.num_steps, cfg.policy.executed_actions
    cases = []
    for seed in range(seeds):
        obs = _batch(loaded, cfg, seed)
        batch = loaded.preprocessor(obs) if loaded.preprocessor is not None else obs
        noise = torch.randn(1, pcfg.chunk_size, pcfg.max_action_dim, generator=torch.Generator().manual_seed(seed))
        noise = noise.to(device)
        vanilla = sample_chunk(policy, batch, UADSchedule.vanilla(n), noise=noise).actions
        cases.append((batch, noise, vanilla))
    rows = []
    for reconcile in (True, False):
        for k in range(1, n):
            for u in range(1, s):
                errs = {"urgent": [], "tail": [], "ghost": []}
                for batch, noise, vanilla in cases:
                    r = sample_chunk(policy, batch, UADSchedule(n, k, u, reconcile=reconcile), noise=noise)
                    errs["urgent"].append(_rel_l2(r.actions[:, :u], vanilla[:, :u]))
                    errs["tail"].append(_rel_l2(r.actions[:, u:], vanilla[:, u:]))
                    if r.ghost is not None:
                        errs["ghost"].append(_rel_l2(r.ghost, vanilla[:, :u]))
                rows.append(
                    {
                        "tr": reconcile,
                        "k": k,
                        "u": u,
                        "urgent": float(np.mean(errs["urgent"])),
                        "tail": float(np.mean(errs["tail"])),
                        "ghost": float(np.mean(errs["ghost"])) if errs["ghost"] else None,
                    }
                )
    return {"num_steps": n, "executed_actions": s, "seeds": seeds, "rows": rows}


def print_inference(result: dict) -> None:
    print(
        f"bench inference on {result['device']} ({result['dtype']}), {result['checkpoint']}, "
        f"median of {result['repeats']}"
    )
    print(f"{'mode':<24}{'T_VLM ms':>10}{'T_D ms':>9}{'urgent ms':>11}{'full ms':>10}{'passes':>8}"
          f"{'step +ms':>10}{'step ratio':>12}")  # fmt: skip
    for r in result["modes"]:
        passes = f"{r['expert_passes']}" + ("" if r["expert_passes_as_expected"] else "!")
        print(
            f"{r['mode']:<24}{r['t_vlm_ms']:>10.2f}{r['t_d_ms']:>9.2f}{r['urgent_release_ms']:>11.2f}"
            f"{r['full_chunk_ms']:>10.2f}{passes:>8}{r['step_overhead_ms']:>+10.3f}{r['step_ratio']:>12.3f}"
        )
    uad = result["modes"][-1]
    print(f"expert passes: UAD {uad['expert_passes']} for N={uad['num_steps']} "
          f"({'no extra model calls' if uad['expert_passes_as_expected'] else 'EXTRA MODEL CALLS'}); "
          f"per-token-time overhead {uad['step_overhead_ms']:+.3f} ms per expert step "
          f"({uad['step_ratio']:.3f}x vanilla's T_D), modes interleaved")  # fmt: skip


def print_fidelity(result: dict) -> None:
    print(
        f"relative L2 to vanilla N={result['num_steps']}, mean over {result['seeds']} observations "
        "(random tiny model: shapes of the paper's Fig. 3, not its values)"
    )
    for tr in (True, False):
        print(f"\nTR {'on' if tr else 'off'}: rows K, columns U; cell urgent/tail" + ("/ghost" if tr else ""))
        rows = [r for r in result["rows"] if r["tr"] == tr]
        us = sorted({r["u"] for r in rows})
        print("K\\U " + "".join(f"{u:>22}" for u in us))
        for k in sorted({r["k"] for r in rows}):
            cells = []
            for u in us:
                r = next(x for x in rows if x["k"] == k and x["u"] == u)
                cell = f"{r['urgent']:.3f}/{r['tail']:.3f}" + (f"/{r['ghost']:.3f}" if r["ghost"] is not None else "")
                cells.append(f"{cell:>22}")
            print(f"{k:<4}" + "".join(cells))


def main_bench(args, cfg: Config) -> int:
    loaded = bench_policy(cfg, args.checkpoint, args.tokenizer, args.full_size)
    if args.bench == "inference":
        repeats = args.repeats or (FULL_SIZE_REPEATS if args.full_size else TINY_REPEATS)
        result = run_inference_bench(cfg, loaded, repeats, args.num_urgent)
        print(json.dumps(result, indent=2)) if args.json else print_inference(result)
    else:
        result = run_fidelity_bench(cfg, loaded, args.seeds)
        print(json.dumps(result, indent=2)) if args.json else print_fidelity(result)
    return 0
