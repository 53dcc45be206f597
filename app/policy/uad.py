"""The Urgency-Aware Denoising sampler for LeRobot's pi0.5.

LeRobot's conventions (which differ from the paper's): flow time runs from t = 1 (noise) to
t = 0 (actions), the model predicts v = noise - actions, and an Euler step is x <- x - v / N.

With U urgent tokens (indices < U), K urgent steps and N steps in all, one joint forward pass
of the action expert per step:

* steps k = 1..K: urgent tokens are evaluated at t = 1 - (k-1)/K and step by 1/K, tail tokens
  at t = 1 - (k-1)/N and step by 1/N;
* after step K the urgent states x_K (now at t = 0) are released;
* Trajectory Reconciliation (TR): the urgent internal states are replaced by
  x'_K = x_0 - (1/N) sum_{k<=K} v_k (the paper's x_0 + (1/N) sum v_k in its sign convention)
  and denoised on with the tail at the canonical time t = 1 - (k-1)/N; their final states are
  the ghost actions;
* UAER alone (TR off): released urgent tokens stay frozen at x_K with t = 0 as context.

U = 0 or K = N is vanilla N.  With K = 1 and TR the tail and ghost actions equal vanilla N and
the released urgent actions equal vanilla N = 1's first U (paper, "Exact Recovery for K=1").
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

# LeRobot (and the per-token time built on it) is imported in the functions that run the model: the schedule and
# the chunk times below load without it, so that the sleeping stand-in (which shares them through the engine)
# starts without LeRobot's import.


@dataclass(frozen=True)
class UADSchedule:
    """N denoising steps in all, the first U actions released after K of them."""

    num_steps: int
    urgent_steps: int
    num_urgent: int
    reconcile: bool = True

    def __post_init__(self):
        if self.num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {self.num_steps}")
        if not 1 <= self.urgent_steps <= self.num_steps:
            raise ValueError(f"urgent_steps must be in 1..num_steps={self.num_steps}, got {self.urgent_steps}")
        if self.num_urgent < 0:
            raise ValueError(f"num_urgent must be >= 0, got {self.num_urgent}")

    @classmethod
    def vanilla(cls, num_steps: int) -> UADSchedule:
        return cls(num_steps=num_steps, urgent_steps=num_steps, num_urgent=0)

    @property
    def is_vanilla(self) -> bool:
        return self.num_urgent == 0 or self.urgent_steps == self.num_steps


@dataclass
class ChunkTimes:
    """Monotonic timestamps (ns) of one chunk's computation."""

    start_ns: int = 0
    prefix_done_ns: int = 0  # T_VLM ends here: everything before the first expert step
    step_done_ns: list[int] = field(default_factory=list)
    urgent_release_ns: int = 0
    tail_release_ns: int = 0
    # remote inference only: when the observation left, when the first part came back, the link's share
    send_ns: int = 0
    first_byte_ns: int = 0
    network_ns: int = 0


@dataclass
class ChunkResult:
    """A chunk exactly as released, before any post-processing or GAC (model action space).

    ``actions`` [B, H, A]: urgent actions after K steps, tail after N. ``ghost`` [B, U, A]: the
    reconciled urgent states after N steps (None when TR is off or U = 0).
    """

    actions: torch.Tensor
    ghost: torch.Tensor | None
    num_urgent: int
    model_calls: int
    times: ChunkTimes


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.current_stream(device).synchronize()


def _time_grid(bsize: int, horizon: int, num_urgent: int, t_urgent: float, t_tail: float, device) -> torch.Tensor:
    t = torch.full((bsize, horizon), t_tail, dtype=torch.float32, device=device)
    t[:, :num_urgent] = t_urgent
    return t


@torch.no_grad()
def encode_prefix(policy: PI05Policy, batch: dict[str, torch.Tensor]):
    """Run the VLM over images and prompt once; returns (prefix_pad_masks, past_key_values)."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

    model = policy.model
    images, img_masks = policy._preprocess_images(batch)
    tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
    prefix_embs, prefix_pad_masks, prefix_att_masks = model.embed_prefix(images, img_masks, tokens, masks)
    att_4d = prepare_attention_masks_4d(make_att_2d_masks(prefix_pad_masks, prefix_att_masks))
    position_ids = torch.cumsum(prefix_pad_masks, dim=1) - 1
    model.paligemma_with_expert.paligemma.model.language_model.config._attn_implementation = "eager"
    _, past_key_values = model.paligemma_with_expert.forward(
        attention_mask=att_4d,
        position_ids=position_ids,
        past_key_values=None,
        inputs_embeds=[prefix_embs, None],
        use_cache=True,
    )
    return prefix_pad_masks, past_key_values


@torch.no_grad()
def sample_chunk(
    policy: PI05Policy,
    batch: dict[str, torch.Tensor],
    schedule: UADSchedule,
    noise: torch.Tensor | None = None,
    on_urgent: Callable[[torch.Tensor, ChunkTimes], None] | None = None,
    times: ChunkTimes | None = None,
) -> ChunkResult:
    """Sample one chunk with UAD (or vanilla, for U = 0 or K = N).

    ``batch`` is what ``PI05Policy.predict_action_chunk`` takes (pre-processed). ``noise`` has
    the shape the model samples internally, ``[B, H, max_action_dim]``. ``on_urgent`` is
    called with the released urgent actions ``[B, U, A]`` as soon as they exist (after a device
    synchronize), while the tail is still to be computed. ``times`` (optional) is filled in; a
    caller that pre-processed the observation passes one whose ``start_ns`` it already set.
    """
    from lerobot.utils.constants import ACTION, OBS_LANGUAGE_TOKENS

    from app.policy.per_token_time import enable_per_token_time

    policy.eval()
    enable_per_token_time(policy)
    model = policy.model
    cfg = policy.config
    times = times if times is not None else ChunkTimes(start_ns=time.monotonic_ns())
    device = next(model.parameters()).device
    bsize = batch[OBS_LANGUAGE_TOKENS].shape[0]
    horizon = cfg.chunk_size
    action_dim = cfg.output_features[ACTION].shape[0]
    if noise is None:
        noise = model.sample_noise((bsize, horizon, cfg.max_action_dim), device)
    expected = (bsize, horizon, cfg.max_action_dim)
    if tuple(noise.shape) != expected:
        raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {expected}")
    noise = noise.to(device=device, dtype=torch.float32)

    n, k_urgent = schedule.num_steps, schedule.urgent_steps
    u = 0 if schedule.is_vanilla else min(schedule.num_urgent, horizon)
    reconcile = schedule.reconcile

    prefix_pad_masks, past_key_values = encode_prefix(policy, batch)
    _synchronize(device)
    times.prefix_done_ns = time.monotonic_ns()

    def velocity(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return model.denoise_step(prefix_pad_masks=prefix_pad_masks, past_key_values=past_key_values, x_t=x, timestep=t)

    dt_tail = -1.0 / n
    dt_urgent = -1.0 / k_urgent
    x = noise
    urgent_velocity_sum = torch.zeros_like(noise[:, :u])
    released: torch.Tensor | None = None
    model_calls = 0
    for step in range(n):
        t_tail = 1.0 + step * dt_tail
        if released is None:
            t_urgent = 1.0 + step * dt_urgent
        else:
            t_urgent = t_tail if reconcile else 0.0
        v = velocity(x, _time_grid(bsize, horizon, u, t_urgent, t_tail, device))
        model_calls += 1
        if released is None:
            urgent_velocity_sum = urgent_velocity_sum + v[:, :u]
            x = torch.cat([x[:, :u] + dt_urgent * v[:, :u], x[:, u:] + dt_tail * v[:, u:]], dim=1)
        elif reconcile:
            x = x + dt_tail * v
        else:
            x = torch.cat([x[:, :u], x[:, u:] + dt_tail * v[:, u:]], dim=1)
        _synchronize(device)
        times.step_done_ns.append(time.monotonic_ns())

        if released is None and u > 0 and step + 1 == k_urgent:
            released = x[:, :u].clone()
            times.urgent_release_ns = time.monotonic_ns()
            if on_urgent is not None:
                on_urgent(released[:, :, :action_dim], times)
            if reconcile:
                # TR: re-integrate the cached urgent velocities at the canonical step 1/N.
                x = torch.cat([noise[:, :u] + dt_tail * urgent_velocity_sum, x[:, u:]], dim=1)

    actions = x if released is None else torch.cat([released, x[:, u:]], dim=1)
    ghost = x[:, :u, :action_dim] if (reconcile and u > 0) else None
    _synchronize(device)
    times.tail_release_ns = time.monotonic_ns()
    if u == 0:
        times.urgent_release_ns = times.tail_release_ns
    return ChunkResult(
        actions=actions[:, :, :action_dim], ghost=ghost, num_urgent=u, model_calls=model_calls, times=times
    )
