"""Automatic U (paper App. C): the smallest U whose measured average tail blocking is below 0.2 ms.

For each U in 1..S-1 at the configured K, chunks are sampled and played against a simulated
consumer that takes one action every T_act from the urgent release on (no arm motion): the tail
blocks by max(0, tail_release - (urgent_release + U * T_act)). Results are cached per
(checkpoint, device and its model (GPU name or CPU model name), torch threads, dtype, N, K, S,
T_act, local or remote policy, sampler code version): a different card, thread count or sampler
may need another U. Tuning runs on an idle engine; each episode's summary reports the tail
blocking it really met and warns above 0.2 ms.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from app.metrics.timeline import ChunkTiming

BLOCKING_THRESHOLD_MS = 0.2
CACHE_PATH = Path(os.environ.get("NOVA_UAD_CACHE", Path.home() / ".cache" / "nova-uad")) / "tuned_u.json"


class NoUrgentCountQualifies(RuntimeError):
    """No U in 1..S-1 hides the tail; the operator must choose one (--set uad.num_urgent=...)."""


@dataclass(frozen=True)
class TuneResult:
    num_urgent: int
    blocking_ms: dict[int, float]  # U -> mean tail blocking


def tail_blocking_ms(timing: ChunkTiming, num_urgent: int, action_period_ns: int) -> float:
    needed = timing.urgent_release_ns + num_urgent * action_period_ns
    return max(0, timing.tail_release_ns - needed) / 1e6


def tune_u(
    sample: Callable[[int], ChunkTiming], executed_actions: int, action_period_s: float, trials: int = 5
) -> TuneResult:
    """``sample(U)`` runs one chunk with U urgent actions and returns its timing."""
    period_ns = int(round(action_period_s * 1e9))
    blocking: dict[int, float] = {}
    for u in range(1, executed_actions):
        sample(u)  # warm-up, left out
        values = [tail_blocking_ms(sample(u), u, period_ns) for _ in range(trials)]
        blocking[u] = sum(values) / len(values)
        if blocking[u] < BLOCKING_THRESHOLD_MS:
            return TuneResult(u, blocking)
    raise NoUrgentCountQualifies(
        "no U in 1.."
        + str(executed_actions - 1)
        + " hides the tail below 0.2 ms (mean blocking "
        + ", ".join(f"U={u}: {b:.1f} ms" for u, b in blocking.items())
        + "); set one with --set uad.num_urgent=N"
    )


SAMPLER_SOURCES = ("uad.py", "per_token_time.py")  # in app/policy: the code whose speed U is tuned for


def cache_key(checkpoint: str, device: str, dtype: str, n: int, k: int, s: int, t_act_s: float, remote: bool,
              device_model: str = "", threads: int = 0, sampler_version: str = "") -> str:  # fmt: skip
    parts = [checkpoint, device, device_model, f"threads={threads}", dtype, str(n), str(k), str(s), f"{t_act_s:.6f}",
             "remote" if remote else "local", f"sampler={sampler_version}"]  # fmt: skip
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16] + ":" + "|".join(parts[1:])


def device_model(device: str) -> str:
    """The GPU's name for a CUDA device, else the CPU's model name from /proc/cpuinfo."""
    import torch

    if device.startswith("cuda") and torch.cuda.is_available():
        return torch.cuda.get_device_name(torch.device(device))
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown cpu"


def sampler_version() -> str:
    """A short hash of the sampler's source files."""
    policy_dir = Path(__file__).resolve().parent.parent / "policy"
    digest = hashlib.sha256()
    for name in SAMPLER_SOURCES:
        digest.update((policy_dir / name).read_bytes())
    return digest.hexdigest()[:12]


def checkpoint_identity(checkpoint_dir: Path) -> str:
    """Path plus a hash of the weights file's size and mtime (cheap; changes when the weights do)."""
    weights = Path(checkpoint_dir) / "model.safetensors"
    stat = weights.stat() if weights.exists() else None
    return f"{Path(checkpoint_dir).resolve()}@{stat.st_size}:{int(stat.st_mtime)}" if stat else str(checkpoint_dir)


def load_cached(key: str, path: Path = CACHE_PATH) -> int | None:
    try:
        return int(json.loads(path.read_text())[key]["num_urgent"])
    except (OSError, KeyError, ValueError, TypeError):
        return None


def store_cached(key: str, result: TuneResult, path: Path = CACHE_PATH) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        data = {}
    data[key] = {"num_urgent": result.num_urgent, "blocking_ms": {str(k): v for k, v in result.blocking_ms.items()}}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)
