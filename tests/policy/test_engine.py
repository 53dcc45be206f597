"""The engine: early urgent release while the tail provably still runs, NaN refusal, modes."""

import dataclasses
import threading

import numpy as np
import pytest
import torch

from app.policy.engine import EngineSettings, InferenceEngine, InferenceError
from app.policy.uad import UADSchedule
from tests.policy.conftest import observation


def make_engine(tiny, sim_config, mode="uad", **uad):
    cfg = dataclasses.replace(sim_config, uad=dataclasses.replace(sim_config.uad, mode=mode, **uad))
    if mode == "uad" and cfg.uad.num_urgent == "auto":
        cfg = dataclasses.replace(cfg, uad=dataclasses.replace(cfg.uad, num_urgent=4))
    return InferenceEngine(tiny, EngineSettings.from_config(cfg), cfg.policy.features.action_layout)


def test_urgent_actions_delivered_while_tail_is_held(tiny, sim_config, noise):
    engine = make_engine(tiny, sim_config, num_urgent=4, urgent_steps=1)
    gate, entered = threading.Event(), threading.Event()
    calls = {"n": 0}
    norm = tiny.policy.model.paligemma_with_expert.gemma_expert.model.norm

    def hold_tail(*_):
        calls["n"] += 1
        if calls["n"] == 2:  # the second expert pass is the tail's: hold it
            entered.set()
            assert gate.wait(30)

    hook = norm.register_forward_hook(hold_tail)
    try:
        handle = engine.start_chunk(observation(), noise=noise)
        urgent = handle.wait_urgent(timeout=30)
        assert entered.wait(30)
        assert not handle.done and handle.available() == 4  # tail still held
        assert urgent.shape == (4, 7) and np.all(np.isfinite(urgent))
        gate.set()
        chunk = handle.wait_all(timeout=30)
    finally:
        gate.set()
        hook.remove()
        engine.close()
    assert chunk.shape == (50, 7)
    np.testing.assert_array_equal(chunk[:4], urgent)
    t = handle.times
    assert t.start_ns < t.prefix_done_ns < t.urgent_release_ns < t.tail_release_ns
    assert handle.ghost is not None and handle.ghost.shape == (4, 7)


def test_released_actions_are_in_robot_units(tiny, sim_config, noise):
    engine = make_engine(tiny, sim_config, mode="vanilla")
    try:
        chunk = engine.start_chunk(observation(), noise=noise).wait_all(timeout=30)
    finally:
        engine.close()
    from app.policy.uad import sample_chunk

    batch = tiny.preprocessor(observation())
    model_space = sample_chunk(tiny.policy, batch, UADSchedule.vanilla(10), noise=noise).actions
    expected = tiny.postprocessor(model_space).numpy()[0]
    np.testing.assert_allclose(chunk, expected, atol=1e-5)
    assert not np.allclose(chunk, model_space.numpy()[0])  # the post-processor did unnormalise


def test_nan_from_model_is_rejected_never_released(tiny, sim_config):
    engine = make_engine(tiny, sim_config, num_urgent=3)
    proj = tiny.policy.model.action_out_proj
    hook = proj.register_forward_hook(lambda m, i, out: torch.full_like(out, float("nan")))
    try:
        handle = engine.start_chunk(observation())
        with pytest.raises(InferenceError, match="non-finite"):
            handle.wait_urgent(timeout=30)
        with pytest.raises(InferenceError):
            handle.wait_all(timeout=1)
        assert handle.available() == 0
    finally:
        hook.remove()
        engine.close()


@pytest.mark.parametrize("mode", ["vanilla", "n1", "rtc"])
def test_baseline_modes_release_whole_chunk(tiny, sim_config, mode):
    engine = make_engine(tiny, sim_config, mode=mode)
    try:
        first = engine.start_chunk(observation())
        chunk = first.wait_all(timeout=30)
        assert chunk.shape == (50, 7) and np.all(np.isfinite(chunk))
        if mode == "rtc":
            left_over = first.model_actions[10:]
            second = engine.start_chunk(observation(1), inference_delay=2, prev_chunk_left_over=left_over)
            assert second.wait_all(timeout=30).shape == (50, 7)
    finally:
        engine.close()
        tiny.policy.config.rtc_config = None
        tiny.policy.init_rtc_processor()


def test_gac_engine_corrects_tail_on_incremental_actions(tiny, sim_config, noise):
    cfg = dataclasses.replace(
        sim_config,
        policy=dataclasses.replace(sim_config.policy, action_representation="ee_incremental"),
        uad=dataclasses.replace(sim_config.uad, num_urgent=3, urgent_steps=1, ghost_correction=True),
    )
    engine = InferenceEngine(tiny, EngineSettings.from_config(cfg), cfg.policy.features.action_layout)
    plain = make_engine(tiny, sim_config, num_urgent=3, urgent_steps=1)
    try:
        corrected = engine.start_chunk(observation(), noise=noise).wait_all(timeout=30)
        uncorrected = plain.start_chunk(observation(), noise=noise).wait_all(timeout=30)
    finally:
        engine.close()
        plain.close()
    np.testing.assert_array_equal(corrected[:3], uncorrected[:3])
    np.testing.assert_array_equal(corrected[10:], uncorrected[10:])
    assert not np.allclose(corrected[3:10, :3], uncorrected[3:10, :3])
    np.testing.assert_array_equal(corrected[:, 6], uncorrected[:, 6])


def test_auto_u_must_be_resolved_first(sim_config):
    with pytest.raises(ValueError, match="auto"):
        EngineSettings.from_config(sim_config)
