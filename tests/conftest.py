import os
import socket
import tempfile

import pytest

# Tuned-U results and other caches go to a throw-away folder, never the developer's ~/.cache.
os.environ["NOVA_UAD_CACHE"] = tempfile.mkdtemp(prefix="nova-uad-test-cache-")


@pytest.fixture
def closed_port() -> int:
    """A loopback port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
