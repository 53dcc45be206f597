import dataclasses
import shutil
import subprocess

import pytest

from app.policy.engine import EngineSettings, InferenceEngine
from app.remote.client import RemoteEngine
from app.remote.server import start_server
from tests.policy.conftest import observation
from tests.remote.conftest import client_cfg


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command to make a test certificate")
def test_tls_server_and_client(remote_cfg, loaded, tmp_path):
    key, cert = tmp_path / "server.key", tmp_path / "server.crt"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"],
                   check=True, capture_output=True)  # fmt: skip
    cfg = dataclasses.replace(remote_cfg, remote=dataclasses.replace(remote_cfg.remote, tls_cert=str(cert),
                                                                     tls_key=str(key)))  # fmt: skip
    engine = InferenceEngine(loaded, EngineSettings.from_config(cfg), cfg.policy.features.action_layout)
    server, port = start_server(cfg, engine, "127.0.0.1:0")
    try:
        client = RemoteEngine(client_cfg(cfg, f"localhost:{port}")).connect()
        try:
            assert client.start_chunk(observation()).wait_all(timeout=60).shape == (50, 7)
        finally:
            client.close()
        plain = client_cfg(cfg, f"localhost:{port}", tls_cert=None)
        with pytest.raises(ConnectionError):  # a client without TLS cannot talk to a TLS server
            RemoteEngine(plain).connect()
    finally:
        server.stop(grace=0).wait()
        engine.close()
