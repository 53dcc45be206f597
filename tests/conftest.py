import atexit
import os
import shutil
import socket
import tempfile

import pytest

from app.config import CONFIG_DIR, load_config
from app.policy.tiny import make_tiny_policy

# Tuned-U results and other caches go to a throw-away folder, never the developer's ~/.cache.
os.environ["NOVA_UAD_CACHE"] = tempfile.mkdtemp(prefix="nova-uad-test-cache-")
atexit.register(shutil.rmtree, os.environ["NOVA_UAD_CACHE"], ignore_errors=True)


@pytest.fixture
def closed_port() -> int:
    """A loopback port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def sim_config():
    return load_config(CONFIG_DIR / "sim.yaml")


@pytest.fixture(scope="session")
def tiny_dir(tmp_path_factory, sim_config):
    """A tiny pi0.5 saved the way a real checkpoint is (the repository's models/ may not exist yet)."""
    return make_tiny_policy(tmp_path_factory.mktemp("tiny-pi05"), sim_config)


@pytest.fixture(scope="session")
def calibrated_copy(tmp_path_factory):
    """The README's doctor, bring-up and calibration lines, run once as printed in a copy of the repository."""
    from tests.readme import run_readme_chain

    return run_readme_chain(tmp_path_factory.mktemp("readme"))
