"""Remote inference over 127.0.0.1: streaming release, equality with local, link delay, refusals, link loss."""

import threading

import grpc
import numpy as np
import pytest

from app.config import CONFIG_DIR
from app.errors import UserError
from app.policy.engine import EngineSettings, InferenceEngine
from app.remote.client import RemoteEngine, observation_message
from app.remote.server import decode_observation, noise_from_seed, start_server
from tests.policy.conftest import observation
from tests.remote.conftest import DelayProxy, client_cfg


def test_urgent_actions_arrive_before_the_tail_is_computed(remote_cfg, loaded, server):
    address, engine = server
    gate, held = threading.Event(), threading.Event()
    calls = {"n": 0}

    def hold_tail(*_):
        calls["n"] += 1
        if calls["n"] == 2:  # the tail's first expert pass on the server
            held.set()
            gate.wait(30)

    hook = loaded.policy.model.paligemma_with_expert.gemma_expert.model.norm.register_forward_hook(hold_tail)
    client = RemoteEngine(client_cfg(remote_cfg, address)).connect()
    try:
        handle = client.start_chunk(observation(), noise_seed=5)
        urgent = handle.wait_urgent(timeout=30)
        assert held.wait(10) and not handle.done and urgent.shape == (3, 7)
        gate.set()
        chunk = handle.wait_all(timeout=30)
        np.testing.assert_array_equal(chunk[:3], urgent)
        t = handle.times
        assert t.send_ns < t.first_byte_ns == t.urgent_release_ns < t.tail_release_ns
    finally:
        gate.set()
        hook.remove()
        client.close()


def test_remote_actions_equal_a_local_run_on_the_same_decoded_frames(remote_cfg, loaded, server):
    address, _ = server
    obs = observation(3)
    client = RemoteEngine(client_cfg(remote_cfg, address)).connect()
    try:
        remote_chunk = client.start_chunk(obs, noise_seed=11).wait_all(timeout=30)
    finally:
        client.close()
    decoded = decode_observation(observation_message(obs, 0, remote_cfg.remote.jpeg_quality), remote_cfg)
    local = InferenceEngine(loaded, EngineSettings.from_config(remote_cfg), remote_cfg.policy.features.action_layout)
    try:
        noise = noise_from_seed(11, loaded.policy.config.chunk_size, loaded.policy.config.max_action_dim)
        local_chunk = local.start_chunk(decoded, noise=noise).wait_all(timeout=30)
    finally:
        local.close()
    np.testing.assert_allclose(remote_chunk, local_chunk, atol=1e-6)


def test_the_link_delay_is_measured_not_hidden(remote_cfg, server):
    address, _ = server
    proxy = DelayProxy(address, delay_s=0.02)
    direct = RemoteEngine(client_cfg(remote_cfg, address)).connect()
    try:
        direct.start_chunk(observation()).wait_all(30)  # warm-up
        h_direct = direct.start_chunk(observation())
        h_direct.wait_all(30)
    finally:
        direct.close()  # ends the session: the next robot connects at once
    delayed = RemoteEngine(client_cfg(remote_cfg, proxy.address)).connect()
    try:
        h_delayed = delayed.start_chunk(observation())
        h_delayed.wait_all(30)
    finally:
        delayed.close()
        proxy.close()
    link_direct = h_direct.times.network_ns / 1e6
    link_delayed = h_delayed.times.network_ns / 1e6
    assert link_delayed >= 40 * 0.9 and link_delayed > link_direct + 30  # the 2 x 20 ms round trip
    latency = (h_delayed.times.urgent_release_ns - h_delayed.times.start_ns) / 1e6
    assert latency >= 40  # what the runtime's AAL is computed from


@pytest.mark.parametrize("token", [None, "wrong"])
def test_unauthenticated_clients_are_refused(remote_cfg, loaded, monkeypatch, token):
    monkeypatch.setenv("NOVA_UAD_TOKEN", "s3cret")
    engine = InferenceEngine(loaded, EngineSettings.from_config(remote_cfg), remote_cfg.policy.features.action_layout)
    srv, port = start_server(remote_cfg, engine, "127.0.0.1:0")
    try:
        if token is None:
            monkeypatch.delenv("NOVA_UAD_TOKEN")
        else:
            monkeypatch.setenv("NOVA_UAD_TOKEN", token)
        with pytest.raises(ConnectionError, match="UNAUTHENTICATED: missing or wrong token"):
            RemoteEngine(client_cfg(remote_cfg, f"127.0.0.1:{port}")).connect()
        monkeypatch.setenv("NOVA_UAD_TOKEN", "s3cret")
        RemoteEngine(client_cfg(remote_cfg, f"127.0.0.1:{port}")).connect().close()
    finally:
        srv.stop(grace=0).wait()
        engine.close()


def test_oversized_messages_and_second_sessions_are_refused(remote_cfg, server):
    address, _ = server
    # the client allows large sends, so that it is the server (2 MB limit) that refuses
    first = RemoteEngine(client_cfg(remote_cfg, address, max_message_bytes=64 * 1024**2)).connect()
    try:
        with pytest.raises(ConnectionError, match="FAILED_PRECONDITION: another robot session is active"):
            RemoteEngine(client_cfg(remote_cfg, address)).connect()
        big = observation()
        rng = np.random.default_rng(0)
        noise = rng.random((3, 1500, 1500), dtype=np.float32)  # incompressible: megabytes of JPEG
        import torch

        big["observation.images.front"] = torch.from_numpy(noise)
        handle = first.start_chunk(big)
        with pytest.raises(Exception, match="RESOURCE_EXHAUSTED"):
            handle.wait_all(timeout=30)
    finally:
        first.close()


def test_garbage_frames_are_refused_with_a_reason(remote_cfg, server):
    address, _ = server
    from app.remote import uad_pb2, uad_pb2_grpc
    from app.remote.server import SESSION_KEY

    stub = uad_pb2_grpc.UADInferenceStub(grpc.insecure_channel(address))
    msg = uad_pb2.Observation(frames=[uad_pb2.Frame(key="front", jpeg=b"not a jpeg"),
                                      uad_pb2.Frame(key="wrist", jpeg=b"x")], state=[0.0] * 7)  # fmt: skip
    with pytest.raises(grpc.RpcError) as exc:
        list(stub.Infer(msg, metadata=[(SESSION_KEY, "s")]))
    assert exc.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "not a JPEG" in exc.value.details()


def test_config_names_the_remote_settings():
    from app.config import load_config

    cfg = load_config(CONFIG_DIR / "sim.yaml", ["policy.remote=127.0.0.1:50051"])
    assert cfg.policy.remote == "127.0.0.1:50051" and cfg.remote.bind == "127.0.0.1:50051"


def test_a_robot_pc_that_would_convert_the_server_s_actions_differently_is_refused_in_one_line(remote_cfg, server):
    """The server's checkpoint decides what its actions are (a use_relative_actions checkpoint's are absolute): a
    robot PC configured for another representation would add the state to absolute poses; it is refused at
    connect, before any action, and the server's session is freed for a correct one."""
    import dataclasses

    from app.errors import UserError

    address, _ = server
    cfg = client_cfg(remote_cfg, address)
    absolute = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, action_representation="ee_absolute"))
    with pytest.raises(UserError, match="its checkpoint's actions are ee_chunk_relative, this config's "
                                        "policy.action_representation is ee_absolute: set it to ee_chunk_relative"):
        RemoteEngine(absolute).connect()
    RemoteEngine(cfg).connect().close()  # the refused one left no session behind


@pytest.mark.parametrize("address", ["policy-host.invalid:50051", "10.0.0.7:50051", "[fd00::7]:50051"])
def test_a_non_loopback_server_without_tls_is_refused_before_anything_is_dialed(remote_cfg, monkeypatch, address):
    def dialed(*_args, **_kwargs):
        raise AssertionError("a channel was opened")

    monkeypatch.setattr(grpc, "insecure_channel", dialed)
    monkeypatch.setattr(grpc, "secure_channel", dialed)
    with pytest.raises(UserError, match="not a loopback address: set remote.tls_cert") as refused:
        RemoteEngine(client_cfg(remote_cfg, address)).connect()
    assert "\n" not in str(refused.value)


@pytest.mark.parametrize(
    ("kind", "rows", "cols", "values", "reason"),
    [
        ("TAIL", 51, 7, 51 * 7, "tail has 51 x 7 actions, the chunk is 50 x 7"),
        ("TAIL", 49, 7, 49 * 7, "tail has 49 x 7 actions"),
        ("URGENT", 3, 8, 24, "urgent part has 3 x 8 actions"),
        ("URGENT", 3, 7, 20, "a 3 x 7 matrix with 20 values"),
    ],
)
def test_a_chunk_part_that_does_not_fit_the_chunk_is_refused_with_its_reason(kind, rows, cols, values, reason):
    from app.policy.engine import InferenceError
    from app.remote import uad_pb2
    from app.remote.client import checked_actions

    part = uad_pb2.ChunkPart(kind=getattr(uad_pb2.ChunkPart, kind))
    part.actions.rows, part.actions.cols = rows, cols
    part.actions.values.extend([0.0] * values)
    with pytest.raises(InferenceError, match=reason):
        checked_actions(part, 50, 7)
    part.actions.rows = 3 if kind == "URGENT" else 50
    del part.actions.values[:]
    part.actions.cols = 7
    part.actions.values.extend([0.0] * part.actions.rows * 7)
    assert checked_actions(part, 50, 7).shape == (part.actions.rows, 7)
