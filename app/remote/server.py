"""`nova-uad serve`: the UAD engine on a GPU host, streaming each chunk back as it is released.

One robot session at a time (a second is refused with the reason until the first has been
silent for ``remote.session_timeout_s``); an optional shared token (``authorization: Bearer``
metadata) and TLS; messages over ``remote.max_message_bytes`` are refused by gRPC itself. Only
the declared protobuf fields are read: a frame is decoded as JPEG only after its header's size
was found within its camera's configured size (a small file can declare a huge image), nothing is evaluated.

``start_server`` applies :func:`app.remote.serving_checks.check_serving` first (TLS halves, non-loopback
binds, the placeholder token).
"""

from __future__ import annotations

import hmac
import os
import threading
import time
from concurrent import futures

import cv2
import grpc
import numpy as np
import torch

from app.config import Config
from app.policy.engine import InferenceError
from app.remote import uad_pb2, uad_pb2_grpc
from app.remote.serving_checks import check_serving

SESSION_KEY = "nova-uad-session"
# JPEG markers with a frame header (ITU-T T.81 table B.1): SOF0..SOF15 except DHT, JPG and DAC
SOF_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD9)})  # TEM, RSTn, SOI: no length field
START_OF_SCAN = 0xDA


def matrix(array) -> uad_pb2.Matrix:
    a = np.asarray(array, dtype=np.float64)
    a = a.reshape(a.shape[0], -1) if a.ndim > 1 else a.reshape(1, -1)
    return uad_pb2.Matrix(rows=a.shape[0], cols=a.shape[1], values=a.ravel().tolist())


def noise_from_seed(seed: int, chunk_size: int, max_action_dim: int) -> torch.Tensor:
    return torch.randn(1, chunk_size, max_action_dim, generator=torch.Generator().manual_seed(int(seed)))


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's frame header (SOFn), without decoding; ValueError if there is none."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG image (no SOI marker)")
    at = 2
    while at + 4 <= len(data):
        if data[at] != 0xFF:
            raise ValueError(f"not a JPEG image (no marker at byte {at})")
        marker = data[at + 1]
        if marker == 0xFF:  # fill byte
            at += 1
            continue
        if marker in STANDALONE_MARKERS:
            at += 2
            continue
        if marker == START_OF_SCAN:
            break
        length = int.from_bytes(data[at + 2 : at + 4], "big")
        if marker in SOF_MARKERS and at + 9 <= len(data):
            height = int.from_bytes(data[at + 5 : at + 7], "big")
            width = int.from_bytes(data[at + 7 : at + 9], "big")
            return width, height
        at += 2 + length
    raise ValueError("not a JPEG image (no frame header)")


def decode_observation(request: uad_pb2.Observation, cfg: Config) -> dict:
    """The LeRobot observation from the declared fields; raises ValueError on anything else."""
    expected = set(cfg.policy.features.images)
    got = [f.key for f in request.frames]
    if sorted(got) != sorted(expected):
        raise ValueError(f"frames {sorted(got)} do not match the policy's images {sorted(expected)}")
    cameras = {c.name: c for c in cfg.cameras}
    obs = {}
    for frame in request.frames:
        cam = cameras[cfg.policy.features.images[frame.key]]
        try:
            width, height = jpeg_size(frame.jpeg)
        except ValueError as exc:
            raise ValueError(f"frame {frame.key}: {exc}") from None
        if width > cam.width or height > cam.height:  # decoding would allocate what the header says
            raise ValueError(f"frame {frame.key}: {width}x{height} JPEG, larger than camera {cam.name}'s configured "
                             f"{cam.width}x{cam.height}")  # fmt: skip
        image = cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"frame {frame.key}: not a JPEG image")
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        obs[f"observation.images.{frame.key}"] = torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0
    state_dim = sum(c.size for c in cfg.policy.features.state)
    if len(request.state) != state_dim:
        raise ValueError(f"state has {len(request.state)} values, the policy expects {state_dim}")
    obs["observation.state"] = torch.tensor(list(request.state), dtype=torch.float32)
    obs["task"] = request.instruction
    return obs


class UADServicer(uad_pb2_grpc.UADInferenceServicer):
    def __init__(self, cfg: Config, engine, token: str | None):
        self.cfg, self.engine, self.token = cfg, engine, token
        self._lock = threading.Lock()
        self._infer_lock = threading.Lock()
        self._session: str | None = None
        self._last_seen = 0.0

    def _admit(self, context) -> str:
        meta = dict(context.invocation_metadata())
        if self.token is not None:
            given = meta.get("authorization", "")
            if not hmac.compare_digest(given, f"Bearer {self.token}"):
                context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or wrong token")
        session = meta.get(SESSION_KEY, "")
        if not session:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"no {SESSION_KEY} metadata")
        now = time.monotonic()
        with self._lock:
            expired = now - self._last_seen > self.cfg.remote.session_timeout_s
            if self._session not in (None, session) and not expired:
                context.abort(grpc.StatusCode.FAILED_PRECONDITION,
                              "another robot session is active; only one robot at a time")  # fmt: skip
            self._session, self._last_seen = session, now
        return session

    def Ping(self, request, context):
        session = self._admit(context)
        if request.end_session:
            with self._lock:
                if self._session == session:
                    self._session = None
        p = self.cfg.policy
        return uad_pb2.Heartbeat(sent_unix_ns=time.time_ns(), session=session,
                                 action_representation=p.action_representation,
                                 action_dim=p.features.action_dim)  # fmt: skip

    def Infer(self, request, context):
        self._admit(context)
        received = time.monotonic_ns()
        try:
            obs = decode_observation(request, self.cfg)
        except ValueError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))
        pcfg = self.engine.loaded.policy.config if hasattr(self.engine, "loaded") else None
        noise = None
        if request.has_noise_seed and pcfg is not None:
            noise = noise_from_seed(request.noise_seed, pcfg.chunk_size, pcfg.max_action_dim)
        left_over = None
        if request.left_over_rows:
            left_over = torch.tensor(list(request.left_over), dtype=torch.float32).reshape(request.left_over_rows, -1)
        with self._infer_lock:
            handle = self.engine.start_chunk(obs, noise=noise, inference_delay=request.inference_delay or None,
                                             prev_chunk_left_over=left_over)  # fmt: skip
            ms = lambda ns: (ns - received) / 1e6  # noqa: E731
            try:
                if handle.num_urgent:
                    urgent = handle.wait_urgent(timeout=self.cfg.safety.inference_stall_s * 10)
                    t = handle.times
                    yield uad_pb2.ChunkPart(kind=uad_pb2.ChunkPart.URGENT, chunk_id=request.chunk_id,
                                            actions=matrix(urgent), num_urgent=handle.num_urgent,
                                            server_prefix_done_ms=ms(t.prefix_done_ns),
                                            server_release_ms=ms(t.urgent_release_ns))  # fmt: skip
                chunk = handle.wait_all(timeout=self.cfg.safety.inference_stall_s * 10)
            except InferenceError as exc:
                context.abort(grpc.StatusCode.INTERNAL, str(exc))
            t = handle.times
            part = uad_pb2.ChunkPart(kind=uad_pb2.ChunkPart.TAIL, chunk_id=request.chunk_id, actions=matrix(chunk),
                                     num_urgent=handle.num_urgent, server_prefix_done_ms=ms(t.prefix_done_ns),
                                     server_release_ms=ms(t.tail_release_ns),
                                     server_step_done_ms=[ms(s) for s in t.step_done_ns])  # fmt: skip
            if handle.ghost is not None:
                part.ghost.CopyFrom(matrix(handle.ghost))
            if handle.model_actions is not None:
                part.model_actions.CopyFrom(matrix(np.asarray(handle.model_actions)))
            yield part


def _credentials_or_none(cfg: Config):
    r = cfg.remote
    if r.tls_cert and r.tls_key:
        with open(r.tls_key, "rb") as k, open(r.tls_cert, "rb") as c:
            return grpc.ssl_server_credentials([(k.read(), c.read())])
    return None


def start_server(cfg: Config, engine, bind: str | None = None) -> tuple[grpc.Server, int]:
    """Serve ``engine``; returns (server, bound port). ``bind`` overrides remote.bind (port 0: any free)."""
    r = cfg.remote
    token = os.environ.get(r.token_env) or None
    check_serving(cfg, bind or r.bind, token)
    options = [("grpc.max_receive_message_length", r.max_message_bytes),
               ("grpc.max_send_message_length", r.max_message_bytes)]  # fmt: skip
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), options=options)
    uad_pb2_grpc.add_UADInferenceServicer_to_server(UADServicer(cfg, engine, token), server)
    address = bind or r.bind
    creds = _credentials_or_none(cfg)
    port = server.add_secure_port(address, creds) if creds else server.add_insecure_port(address)
    if port == 0:
        raise OSError(f"cannot bind {address}")
    server.start()
    return server, port
