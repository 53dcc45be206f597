"""Per-token flow time for LeRobot's pi0.5.

Stock pi0.5 conditions all 50 action tokens on one flow time per sample (``[B]``). UAD needs a
time per token (``[B, H]``) inside one joint forward pass of the action expert. Time enters
the expert only through adaRMSNorm, so two changes suffice (../shared/reference/stack.md):

* ``embed_suffix`` embeds a flattened ``[B*H]`` time with the stock code and reshapes the
  condition to ``[B, H, W]``;
* each adaptive norm applies a ``[B, H, 3D]`` modulation token by token instead of broadcasting
  one ``[B, 3D]`` row over the sequence.

Both are subclasses whose methods fall back to the stock code for a ``[B]`` time, and
:func:`enable_per_token_time` switches a stock ``PI05Policy`` instance to them in place (the
weights are untouched), so it works however the policy was built or loaded.
"""

from __future__ import annotations

import torch
from lerobot.policies.pi05.modeling_pi05 import PI05Policy, PI05Pytorch
from lerobot.policies.pi_gemma import PiGemmaRMSNorm


class PerTokenAdaRMSNorm(PiGemmaRMSNorm):
    """adaRMSNorm that also accepts one condition per token, ``cond`` of shape ``[B, T, C]``."""

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None):
        if cond is None or self.dense is None or cond.dim() != 3:
            return super().forward(x, cond)
        if cond.shape[:2] != x.shape[:2]:
            raise ValueError(f"per-token condition {tuple(cond.shape)} does not match tokens {tuple(x.shape)}")
        scale, shift, gate = self.dense(cond).chunk(3, dim=-1)
        normed = self._norm(x) * (1 + scale.float()) + shift.float()
        return normed.to(x.dtype), gate.to(x.dtype)


class PerTokenTimePI05Pytorch(PI05Pytorch):
    """PI05Pytorch whose ``embed_suffix`` (and so ``denoise_step``) accepts a ``[B, H]`` time."""

    def embed_suffix(self, noisy_actions: torch.Tensor, timestep: torch.Tensor):
        if timestep.dim() == 1:
            return super().embed_suffix(noisy_actions, timestep)
        bsize, horizon = timestep.shape
        if noisy_actions.shape[:2] != (bsize, horizon):
            raise ValueError(f"time {tuple(timestep.shape)} does not match actions {tuple(noisy_actions.shape)}")
        action_emb, pad_masks, att_masks, cond = super().embed_suffix(noisy_actions, timestep.reshape(-1))
        return action_emb, pad_masks, att_masks, cond.reshape(bsize, horizon, -1)


def enable_per_token_time(policy: PI05Policy) -> PI05Policy:
    """Let ``policy.model.denoise_step`` take a per-token time; idempotent, in place."""
    model = policy.model
    if not isinstance(model, PI05Pytorch):
        raise TypeError(f"expected a pi0.5 policy, got model {type(model).__name__}")
    if type(model) is PI05Pytorch:
        model.__class__ = PerTokenTimePI05Pytorch
    for module in model.paligemma_with_expert.gemma_expert.modules():
        if type(module) is PiGemmaRMSNorm:
            module.__class__ = PerTokenAdaRMSNorm
    return policy
