"""`nova-uad bench remote`: AAL and DBL with the policy local vs behind gRPC on loopback, with injected delay.

The tiny pi0.5 serves from this process; a delaying proxy adds the given round trip (half each
way); every run is a real episode on the mock. Also the per-chunk cost of JPEG-encoding and
sending the observation.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np

from app.benches.latency import whole_chunks
from app.benches.mock_episode import mock_episodes
from app.config import Config
from app.policy.engine import EngineSettings, InferenceEngine
from app.policy.loading import load_policy
from app.policy.tiny import TOKENIZER_SUBDIR, make_tiny_policy
from app.remote.proxy import DelayProxy
from app.remote.server import start_server

ROUND_TRIPS_MS = (0.0, 5.0, 20.0)


def _episode(cfg: Config, loaded, seconds: float, runs: Path):
    with mock_episodes(cfg, runs, loaded) as episodes:
        run_cfg = episodes.cfg
        episodes.run(1.0)  # warm-up
        result = episodes.run(seconds)
        encode = getattr(episodes.engine, "encode_send_ns", [])
    full, aal, dbl = whole_chunks(result, run_cfg.policy.executed_actions)
    return {"aal_ms": aal, "dbl_ms": dbl,
            "network_ms": float(np.mean([c["network_ms"] for c in full])), "chunks": len(full),
            "encode_send_ms": float(np.median(encode)) / 1e6 if encode else 0.0}  # fmt: skip


def run_remote_bench(cfg: Config, seconds: float) -> dict:
    with tempfile.TemporaryDirectory(prefix="nova-uad-remote-") as tmp:
        ckpt = make_tiny_policy(Path(tmp) / "tiny", cfg)
        policy = dataclasses.replace(cfg.policy, checkpoint_dir=str(ckpt), tokenizer_dir=str(ckpt / TOKENIZER_SUBDIR))
        cfg = dataclasses.replace(cfg, policy=policy)
        cfg = dataclasses.replace(cfg, uad=dataclasses.replace(cfg.uad, num_urgent=2 if cfg.uad.num_urgent == "auto"
                                                               else cfg.uad.num_urgent))  # fmt: skip
        loaded = load_policy(cfg.policy)
        rows = [{"setup": "local", "rtt_ms": 0.0, **_episode(cfg, loaded, seconds, Path(tmp))}]
        engine = InferenceEngine(loaded, EngineSettings.from_config(cfg), cfg.policy.features.action_layout)
        server, port = start_server(cfg, engine, "127.0.0.1:0")
        try:
            for rtt in ROUND_TRIPS_MS:
                proxy = DelayProxy(f"127.0.0.1:{port}", rtt / 2000.0)
                try:
                    remote = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, remote=proxy.address))
                    rows.append({"setup": "remote", "rtt_ms": rtt, **_episode(remote, None, seconds, Path(tmp))})
                finally:
                    proxy.close()
        finally:
            server.stop(grace=0).wait()
            engine.close()
    return {"mode": cfg.uad.mode, "seconds": seconds, "rows": rows}


def main_remote_bench(args, cfg: Config) -> int:
    result = run_remote_bench(cfg, args.seconds)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"bench remote: tiny pi0.5, {result['mode']}, {result['seconds']:.0f} s episodes on the mock")
    print(f"{'setup':<8}{'RTT ms':>8}{'AAL ms':>9}{'DBL ms':>9}{'link ms':>9}{'encode+send ms':>16}")
    for r in result["rows"]:
        print(f"{r['setup']:<8}{r['rtt_ms']:>8.1f}{r['aal_ms']:>9.2f}{r['dbl_ms']:>9.2f}{r['network_ms']:>9.2f}"
              f"{r['encode_send_ms']:>16.2f}")  # fmt: skip
    return 0
