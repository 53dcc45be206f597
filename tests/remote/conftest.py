import dataclasses

import pytest
import torch

from app.config import CONFIG_DIR, load_config
from app.policy.engine import EngineSettings, InferenceEngine
from app.policy.loading import load_policy
from app.policy.tiny import make_tiny_policy
from app.remote.proxy import DelayProxy  # noqa: F401  (the tests import it from here)
from app.remote.server import start_server


@pytest.fixture(scope="module")
def remote_cfg(tmp_path_factory):
    ckpt = make_tiny_policy(tmp_path_factory.mktemp("tiny"), load_config(CONFIG_DIR / "sim.yaml"))
    sets = [f"policy.checkpoint_dir={ckpt}", f"policy.tokenizer_dir={ckpt}/tokenizer", "uad.num_urgent=3",
            "remote.max_message_bytes=2000000"]  # fmt: skip
    return load_config(CONFIG_DIR / "sim.yaml", sets)


@pytest.fixture(scope="module")
def loaded(remote_cfg):
    torch.set_num_threads(1)
    return load_policy(remote_cfg.policy)


@pytest.fixture
def server(remote_cfg, loaded):
    engine = InferenceEngine(loaded, EngineSettings.from_config(remote_cfg), remote_cfg.policy.features.action_layout)
    srv, port = start_server(remote_cfg, engine, "127.0.0.1:0")
    yield f"127.0.0.1:{port}", engine
    srv.stop(grace=0).wait()
    engine.close()


def client_cfg(cfg, address, **remote):
    return dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, remote=address),
                               remote=dataclasses.replace(cfg.remote, **remote))  # fmt: skip
