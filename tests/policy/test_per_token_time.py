"""Per-token flow time: each token equals the stock modules run at that token's own scalar time."""

import copy

import torch
from lerobot.policies.pi_gemma import PiGemmaRMSNorm

from app.policy.loading import load_policy
from app.policy.per_token_time import PerTokenAdaRMSNorm, enable_per_token_time


def test_time_embedding_and_norm_per_token_equal_stock_scalar_runs(tiny_policy_cfg):
    stock = load_policy(tiny_policy_cfg).policy  # a fresh instance: untouched LeRobot classes
    patched = enable_per_token_time(copy.deepcopy(stock))
    model_s, model_p = stock.model, patched.model
    assert type(model_s).__name__ == "PI05Pytorch"
    bsize, horizon = 2, model_s.config.chunk_size
    g = torch.Generator().manual_seed(3)
    x = torch.randn(bsize, horizon, model_s.config.max_action_dim, generator=g)
    t = torch.rand(bsize, horizon, generator=g)
    emb_p, _, _, cond_p = model_p.embed_suffix(x, t)
    assert cond_p.shape == (bsize, horizon, model_s.action_in_proj.out_features)

    norm_s = model_s.paligemma_with_expert.gemma_expert.model.layers[0].input_layernorm
    norm_p = model_p.paligemma_with_expert.gemma_expert.model.layers[0].input_layernorm
    assert type(norm_s) is PiGemmaRMSNorm and isinstance(norm_p, PerTokenAdaRMSNorm)
    assert norm_s.dense.weight.abs().sum() > 0  # randomised: time matters
    hidden = torch.randn(bsize, horizon, norm_s.dim, generator=g)
    out_p, gate_p = norm_p(hidden, cond=cond_p)

    for b in range(bsize):
        for i in (0, 7, horizon - 1):
            scalar = t[b, i].reshape(1)
            _, _, _, cond_s = model_s.embed_suffix(x[b : b + 1], scalar)
            assert (cond_s[0] - cond_p[b, i]).abs().max() <= 1e-6
            out_s, gate_s = norm_s(hidden[b : b + 1], cond=cond_s)
            assert (out_s[0, i] - out_p[b, i]).abs().max() <= 1e-5
            assert (gate_s[0, 0] - gate_p[b, i]).abs().max() <= 1e-5  # stock gate: one row, broadcast
    assert (emb_p - model_s.action_in_proj(x)).abs().max() <= 1e-6


def test_scalar_time_path_is_unchanged(tiny_policy_cfg):
    stock = load_policy(tiny_policy_cfg).policy
    patched = enable_per_token_time(copy.deepcopy(stock))
    x = torch.randn(1, stock.config.chunk_size, stock.config.max_action_dim)
    t = torch.tensor([0.3])
    a = stock.model.embed_suffix(x, t)[3]
    b = patched.model.embed_suffix(x, t)[3]
    assert torch.equal(a, b)
    assert enable_per_token_time(patched) is patched  # idempotent


def test_bfloat16_sampler_matches_stock_bfloat16(tiny, batch):
    from app.policy.uad import UADSchedule, sample_chunk
    from tests.policy.test_uad_sampler import stock_vanilla

    policy = copy.deepcopy(tiny.policy)
    policy.model.paligemma_with_expert.to_bfloat16_for_selected_params("bfloat16")
    bf16 = type(tiny)(policy, tiny.preprocessor, tiny.postprocessor, tiny.checkpoint_dir, tiny.architecture)
    noise = torch.randn(1, policy.config.chunk_size, policy.config.max_action_dim)
    expected = stock_vanilla(bf16, batch, noise, 4)
    ours = sample_chunk(policy, batch, UADSchedule.vanilla(4), noise=noise).actions
    assert (ours - expected).abs().max() <= 1e-2  # bfloat16 rounding in the joint matmuls
    uad = sample_chunk(policy, batch, UADSchedule(4, 1, 3), noise=noise)
    assert torch.isfinite(uad.actions).all() and uad.ghost is not None
