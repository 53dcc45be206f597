"""The UAD sampler against LeRobot's own sampler (vanilla N = PI05Pytorch.sample_actions)."""

import pytest
import torch
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from app.policy.uad import UADSchedule, sample_chunk

ATOL = 1e-5


def stock_vanilla(tiny, batch, noise, num_steps):
    """LeRobot's own sampler with num_steps and the same noise, never this project's."""
    policy = tiny.policy
    images, img_masks = policy._preprocess_images(batch)
    out = policy.model.sample_actions(
        images,
        img_masks,
        batch[OBS_LANGUAGE_TOKENS],
        batch[OBS_LANGUAGE_ATTENTION_MASK],
        noise=noise.clone(),
        num_steps=num_steps,
    )
    return out[:, :, : policy.config.output_features["action"].shape[0]]


def rel_l2(a, b):
    return (torch.linalg.norm(a - b) / torch.linalg.norm(b)).item()


@pytest.mark.parametrize("schedule", [UADSchedule(10, 3, 0), UADSchedule(10, 10, 4), UADSchedule.vanilla(5)])
def test_degenerate_schedules_equal_vanilla(tiny, batch, noise, schedule):
    result = sample_chunk(tiny.policy, batch, schedule, noise=noise)
    expected = stock_vanilla(tiny, batch, noise, schedule.num_steps)
    assert (result.actions - expected).abs().max().item() <= ATOL
    assert result.ghost is None and result.num_urgent == 0


@pytest.mark.parametrize("num_urgent", [1, 4, 9])
def test_k1_with_tr_recovers_vanilla_exactly(tiny, batch, noise, num_urgent):
    n = 10
    result = sample_chunk(tiny.policy, batch, UADSchedule(n, 1, num_urgent, reconcile=True), noise=noise)
    vanilla_n = stock_vanilla(tiny, batch, noise, n)
    vanilla_1 = stock_vanilla(tiny, batch, noise, 1)
    u = num_urgent
    assert (result.actions[:, u:] - vanilla_n[:, u:]).abs().max().item() <= ATOL
    assert (result.ghost - vanilla_n[:, :u]).abs().max().item() <= ATOL
    assert (result.actions[:, :u] - vanilla_1[:, :u]).abs().max().item() <= ATOL
    # the released urgent actions are not the refined ones: time matters in this model
    assert rel_l2(result.actions[:, :u], vanilla_n[:, :u]) > 1e-3


def test_uaer_without_tr_differs_from_vanilla_on_the_tail(tiny, batch, noise):
    n, u = 10, 4
    result = sample_chunk(tiny.policy, batch, UADSchedule(n, 1, u, reconcile=False), noise=noise)
    vanilla_n = stock_vanilla(tiny, batch, noise, n)
    assert result.ghost is None
    assert rel_l2(result.actions[:, u:], vanilla_n[:, u:]) > 1e-4


def test_k_above_one_tr_is_closer_to_vanilla_than_uaer_alone(tiny, batch, noise):
    n, u = 10, 4
    vanilla_n = stock_vanilla(tiny, batch, noise, n)
    with_tr = sample_chunk(tiny.policy, batch, UADSchedule(n, 3, u, reconcile=True), noise=noise)
    without = sample_chunk(tiny.policy, batch, UADSchedule(n, 3, u, reconcile=False), noise=noise)
    assert rel_l2(with_tr.actions[:, u:], vanilla_n[:, u:]) < rel_l2(without.actions[:, u:], vanilla_n[:, u:])


def test_model_calls_counted_by_hooks(tiny, batch, noise):
    """Exactly N expert evaluations and one prefix evaluation per chunk, for UAD with TR."""
    expert = tiny.policy.model.paligemma_with_expert.gemma_expert.model.norm  # once per expert pass
    vlm = tiny.policy.model.paligemma_with_expert.paligemma.model.language_model.norm  # once per VLM pass
    calls = {"expert": 0, "vlm": 0}
    hooks = [
        expert.register_forward_hook(lambda *a: calls.__setitem__("expert", calls["expert"] + 1)),
        vlm.register_forward_hook(lambda *a: calls.__setitem__("vlm", calls["vlm"] + 1)),
    ]
    try:
        result = sample_chunk(tiny.policy, batch, UADSchedule(10, 2, 4, reconcile=True), noise=noise)
    finally:
        for h in hooks:
            h.remove()
    assert calls == {"expert": 10, "vlm": 1}
    assert result.model_calls == 10


def test_urgent_callback_sees_released_actions_before_the_tail(tiny, batch, noise):
    seen = {}
    expert = tiny.policy.model.paligemma_with_expert.gemma_expert.model.norm  # once per expert pass
    count = {"n": 0}
    hook = expert.register_forward_hook(lambda *a: count.__setitem__("n", count["n"] + 1))

    def on_urgent(actions, times):
        seen["calls_at_release"] = count["n"]
        seen["actions"] = actions.clone()

    try:
        result = sample_chunk(tiny.policy, batch, UADSchedule(10, 2, 3), noise=noise, on_urgent=on_urgent)
    finally:
        hook.remove()
    assert seen["calls_at_release"] == 2
    assert torch.equal(seen["actions"], result.actions[:, :3])
    t = result.times
    assert t.start_ns <= t.prefix_done_ns <= t.step_done_ns[0] <= t.urgent_release_ns <= t.tail_release_ns
    assert len(t.step_done_ns) == 10


def test_schedule_and_noise_validation(tiny, batch):
    with pytest.raises(ValueError):
        UADSchedule(10, 0, 2)
    with pytest.raises(ValueError):
        UADSchedule(10, 11, 2)
    with pytest.raises(ValueError, match="noise has shape"):
        sample_chunk(tiny.policy, batch, UADSchedule(10, 1, 2), noise=torch.zeros(1, 50, 7))
