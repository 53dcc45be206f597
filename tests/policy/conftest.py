import dataclasses

import pytest
import torch

from app.policy.loading import load_policy


@pytest.fixture(scope="session")
def tiny_policy_cfg(sim_config, tiny_dir):
    return dataclasses.replace(
        sim_config.policy, checkpoint_dir=str(tiny_dir), tokenizer_dir=str(tiny_dir / "tokenizer")
    )


@pytest.fixture(scope="session")
def tiny(tiny_policy_cfg):
    torch.set_num_threads(1)
    return load_policy(tiny_policy_cfg)


def observation(seed=0, task="press the button"):
    g = torch.Generator().manual_seed(seed)
    return {
        "observation.images.front": torch.rand(3, 64, 64, generator=g),
        "observation.images.wrist": torch.rand(3, 64, 64, generator=g),
        "observation.state": torch.rand(7, generator=g) * 0.2,
        "task": task,
    }


@pytest.fixture(scope="session")
def batch(tiny):
    return tiny.preprocessor(observation())


@pytest.fixture
def noise(tiny):
    cfg = tiny.policy.config
    return torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(7))
