"""A checkpoint trained with LeRobot's use_relative_actions: its post-processor already adds the state.

The app must then take the actions as absolute poses (the state added exactly once), and refuse a config
that would add it again, a commanded chunk reference, and a state whose first dimensions are not the
action's pose layout.
"""

import dataclasses
import json
import shutil

import numpy as np
import pinocchio as pin
import pytest
import torch

from app.config import StateComponent
from app.control.actions import ActionConverter
from app.control.kinematics import Nova2Kinematics
from app.policy.engine import EngineSettings, InferenceEngine
from app.policy.loading import PolicyLoadError, load_policy
from app.policy.tiny import make_tiny_policy, tiny_stats
from tests.cli import run_cli
from tests.policy.conftest import observation

POSE = slice(0, 6)  # the sim layout: x y z rx ry rz, then the gripper (index 6, excluded: absolute)
GRIPPER = 6


@pytest.fixture(scope="module")
def relative_dir(tmp_path_factory, sim_config):
    return make_tiny_policy(tmp_path_factory.mktemp("tiny-relative"), sim_config, relative_actions=True)


@pytest.fixture(scope="module")
def relative_cfg(sim_config, relative_dir):
    """The sim config deploying it: actions taken as absolute tool poses."""
    policy = dataclasses.replace(sim_config.policy, checkpoint_dir=str(relative_dir),
                                 tokenizer_dir=str(relative_dir / "tokenizer"),
                                 action_representation="ee_absolute")  # fmt: skip
    return dataclasses.replace(sim_config, policy=policy, uad=dataclasses.replace(sim_config.uad, num_urgent=4))


@pytest.fixture(scope="module")
def relative(relative_cfg):
    torch.set_num_threads(1)
    return load_policy(relative_cfg.policy)


def released_chunk(loaded, cfg, state):
    obs = observation()
    obs["observation.state"] = torch.as_tensor(state, dtype=torch.float32)
    noise = torch.randn(1, 50, 32, generator=torch.Generator().manual_seed(3))
    engine = InferenceEngine(loaded, EngineSettings.from_config(cfg), cfg.policy.features.action_layout)
    try:
        handle = engine.start_chunk(obs, noise=noise)
        chunk = handle.wait_all(timeout=120)
    finally:
        engine.close()
    return chunk, handle.model_actions


def relative_space(model_actions, sim_config):
    """What the model's output means before LeRobot's absolute step: the quantile un-normalisation."""
    stats = tiny_stats(sim_config)["action"]
    out = model_actions[:, : len(stats["q01"])].to(torch.float64).numpy()
    return (out + 1.0) / 2.0 * (stats["q99"] - stats["q01"]) + stats["q01"]


def test_the_loader_reads_use_relative_actions_and_the_gripper_stays_absolute(relative, tiny):
    assert relative.relative_mask == (True,) * 6 + (False,)
    assert relative.policy.config.use_relative_actions and relative.policy.config.relative_exclude_joints == ["gripper"]
    assert tiny.relative_mask is None  # the ordinary tiny checkpoint


def test_the_state_is_added_exactly_once(relative, relative_cfg, sim_config):
    chunk, model_actions = released_chunk(relative, relative_cfg, np.full(7, 5.0))
    delta = relative_space(model_actions, sim_config)
    assert np.abs(delta[:, POSE]).max() < 0.5  # small deltas: 5 + delta and 10 + delta cannot be confused
    np.testing.assert_allclose(chunk[:, POSE], 5.0 + delta[:, POSE], atol=1e-4)
    np.testing.assert_allclose(chunk[:, GRIPPER], delta[:, GRIPPER], atol=1e-4)  # excluded: no state added
    assert 4.5 < chunk[0, 0] < 5.5


def test_the_app_moves_to_the_state_plus_the_delta(relative, relative_cfg, sim_config):
    """A real state (the tool at the home pose): the app's joint target reaches state + delta, not twice it."""
    kin = Nova2Kinematics(relative_cfg.robot.tool_offset)
    q_home = np.asarray(relative_cfg.robot.home_joints_rad)
    tool = kin.fk(q_home)
    state = np.concatenate([tool.translation, pin.log3(tool.rotation), [0.5]])
    chunk, model_actions = released_chunk(relative, relative_cfg, state)
    delta = relative_space(model_actions, sim_config)
    p = relative_cfg.policy
    converter = ActionConverter(p.action_representation, p.features.action_layout, p.action_frame, kin)
    converter.start_chunk(q_home)
    target = converter.convert(chunk[0])
    reached = kin.fk(target.q)
    np.testing.assert_allclose(reached.translation, state[:3] + delta[0, :3], atol=1e-4)
    # LeRobot adds axis-angle vectors element by element; near a half turn log3 may flip, so compare rotations
    np.testing.assert_allclose(reached.rotation, pin.exp3(state[3:6] + delta[0, 3:6]), atol=1e-3)


def test_a_config_that_contradicts_the_checkpoint_is_refused_in_one_line(relative_cfg):
    p = relative_cfg.policy
    cases = [
        (dataclasses.replace(p, action_representation="ee_chunk_relative"),
         "would add the state a second time: set policy.action_representation: ee_absolute"),
        (dataclasses.replace(p, action_representation="ee_incremental"),
         "set policy.action_representation: ee_absolute"),
        (dataclasses.replace(p, chunk_reference="commanded"), "policy.chunk_reference: commanded is refused"),
        (dataclasses.replace(p, features=dataclasses.replace(p.features, state=(
            StateComponent("gripper", 1, "fraction"), StateComponent("tool_position", 3, "m"),
            StateComponent("tool_rotation", 3, "axis_angle_rad")))),
         r"action\[0\] \(translation 0\) gets observation.state\[0\] added, which is gripper 0"),
    ]  # fmt: skip
    for policy, message in cases:
        with pytest.raises(PolicyLoadError, match=message) as err:
            load_policy(policy)
        assert "\n" not in str(err.value)


def test_a_saved_pipeline_that_disagrees_with_config_json_is_refused(relative_dir, relative_cfg, tmp_path):
    ckpt = tmp_path / "ckpt"
    shutil.copytree(relative_dir, ckpt)
    raw = json.loads((ckpt / "config.json").read_text())
    raw["use_relative_actions"] = False
    (ckpt / "config.json").write_text(json.dumps(raw))
    policy = dataclasses.replace(relative_cfg.policy, checkpoint_dir=str(ckpt))
    message = r"relative-actions step \(relative dims \[0, 1, 2, 3, 4, 5\]\) disagrees with config.json's .* \(off\)"
    with pytest.raises(PolicyLoadError, match=message):
        load_policy(policy)


def test_the_cli_refuses_the_sim_default_for_it_in_one_line(relative_dir, tmp_path):
    proc = run_cli("episode", "--mock", "--seconds", "1", "--runs-dir", tmp_path,
                   "--set", f"policy.checkpoint_dir={relative_dir}",
                   "--set", f"policy.tokenizer_dir={relative_dir / 'tokenizer'}", cwd=tmp_path)  # fmt: skip
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "use_relative_actions" in proc.stderr and "policy.action_representation: ee_absolute" in proc.stderr
    assert not list(tmp_path.iterdir())
