"""`nova-uad serve` refuses settings that would serve less safely than it says, before loading the policy."""

import subprocess
import sys

import cv2
import grpc
import numpy as np
import pytest

from app.config import REPO_ROOT
from app.remote import uad_pb2, uad_pb2_grpc
from app.remote.server import SESSION_KEY, jpeg_size

SHIPPED_ENV = REPO_ROOT / "deploy" / "inference-host" / "nova-uad.env"


def serve(*args, token=None, timeout=60):
    env = {"PATH": "/usr/bin:/bin", "NOVA_UAD_TOKEN": token} if token else {"PATH": "/usr/bin:/bin"}
    return subprocess.run([sys.executable, "-m", "app.cli", "serve", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)  # fmt: skip


def shipped_token() -> str:
    lines = SHIPPED_ENV.read_text().splitlines()
    return next(line.split("=", 1)[1] for line in lines if line.startswith("NOVA_UAD_TOKEN="))


@pytest.mark.parametrize(
    ("args", "token", "reason"),
    [
        (["--set", "remote.tls_cert=/tmp/server.crt"], None, "remote.tls_cert is set without remote.tls_key"),
        (["--set", "remote.tls_key=/tmp/server.key"], None, "remote.tls_key is set without remote.tls_cert"),
        (["--bind", "0.0.0.0:0"], "a-long-random-token-for-the-test", "0.0.0.0:0 is not a loopback address: TLS"),
        (
            ["--bind", "192.168.10.2:0", "--set", "remote.tls_cert=/tmp/c", "--set", "remote.tls_key=/tmp/k"],
            None,
            "192.168.10.2:0 is not a loopback address: a token",
        ),
        (["--bind", "127.0.0.1:0"], "shipped", "placeholder token"),
    ],
)
def test_unsafe_serving_is_refused_in_one_line(args, token, reason):
    out = serve(*args, token=shipped_token() if token == "shipped" else token)
    assert out.returncode == 2 and out.stderr.startswith("error: serve: ") and out.stderr.count("\n") == 1, out
    assert reason in out.stderr and "pre-flight: policy loaded" not in out.stdout


def _jpeg(width, height) -> bytes:
    return cv2.imencode(".jpg", np.zeros((height, width, 3), np.uint8))[1].tobytes()


def test_jpeg_size_is_read_from_the_header_without_decoding():
    data = bytearray(_jpeg(224, 160))
    assert jpeg_size(bytes(data)) == (224, 160)
    sof = data.index(b"\xff\xc0")
    data[sof + 5 : sof + 9] = (30000).to_bytes(2, "big") + (40000).to_bytes(2, "big")  # height, width
    assert jpeg_size(bytes(data)) == (40000, 30000)
    with pytest.raises(ValueError, match="not a JPEG"):
        jpeg_size(b"\xff\xd8\xff\xe0\x00")


def test_a_frame_larger_than_its_camera_is_refused_before_decoding(remote_cfg, server, monkeypatch):
    address, _ = server
    bomb = bytearray(_jpeg(224, 224))
    sof = bomb.index(b"\xff\xc0")
    bomb[sof + 5 : sof + 9] = (30000).to_bytes(2, "big") + (30000).to_bytes(2, "big")
    stub = uad_pb2_grpc.UADInferenceStub(grpc.insecure_channel(address))
    msg = uad_pb2.Observation(frames=[uad_pb2.Frame(key="front", jpeg=bytes(bomb)),
                                      uad_pb2.Frame(key="wrist", jpeg=_jpeg(448, 448))], state=[0.0] * 7)  # fmt: skip
    with pytest.raises(grpc.RpcError) as exc:
        list(stub.Infer(msg, metadata=[(SESSION_KEY, "s")]))
    assert exc.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "frame front: 30000x30000 JPEG, larger than camera front's configured 224x224" in exc.value.details()
