"""The robot PC's side of remote inference: the same engine handle the runtime uses locally.

``RemoteEngine.start_chunk`` JPEG-encodes the frames, sends the observation and releases the
urgent actions as soon as their part arrives, then the tail. Each handle's times carry the send,
first-byte and release times on this machine's clock, so AAL and DBL include the link, and
``network_ns`` is the link's share (round trip minus the server's own time to its first part).
A heartbeat thread pings the server; a lost or stalled link fails the chunk in flight and every
later one (the runtime then stops the arm); reconnecting is an explicit ``connect()``.
"""

from __future__ import annotations

import os
import threading
import time
import uuid

import cv2
import grpc
import numpy as np

from app.config import Config
from app.errors import UserError
from app.policy.engine import ChunkHandle, InferenceError
from app.remote import uad_pb2, uad_pb2_grpc
from app.remote.server import SESSION_KEY
from app.remote.serving_checks import check_dialing


def to_array(m: uad_pb2.Matrix) -> np.ndarray:
    if m.rows < 0 or m.cols < 0 or len(m.values) != m.rows * m.cols:
        raise InferenceError(f"the server sent a {m.rows} x {m.cols} matrix with {len(m.values)} values")
    return np.asarray(m.values, dtype=np.float64).reshape(m.rows, m.cols)


def checked_actions(part: uad_pb2.ChunkPart, chunk_size: int, action_dim: int) -> np.ndarray:
    """A part's actions, refused (InferenceError) unless they are finite and fit the chunk: the urgent part at
    most ``chunk_size`` rows, the tail exactly ``chunk_size``, each ``action_dim`` wide."""
    actions = to_array(part.actions)
    rows, cols = actions.shape
    fits = rows == chunk_size if part.kind != uad_pb2.ChunkPart.URGENT else rows <= chunk_size
    if cols != action_dim or not fits:
        what = "urgent part" if part.kind == uad_pb2.ChunkPart.URGENT else "tail"
        raise InferenceError(f"the server's {what} has {rows} x {cols} actions, the chunk is {chunk_size} x "
                             f"{action_dim}; nothing released")  # fmt: skip
    if not np.all(np.isfinite(actions)):
        raise InferenceError("the server sent non-finite actions; nothing released")
    return actions


def encode_frame(image: np.ndarray, quality: int) -> bytes:
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise InferenceError("could not JPEG-encode a camera frame")
    return jpeg.tobytes()


def observation_message(observation: dict, chunk_id: int, quality: int, noise_seed: int | None = None,
                        inference_delay: int | None = None, left_over=None) -> uad_pb2.Observation:  # fmt: skip
    frames = []
    for key, value in observation.items():
        if key.startswith("observation.images."):
            image = (value.permute(1, 2, 0).clamp(0, 1).numpy() * 255).round().astype(np.uint8)
            frames.append(uad_pb2.Frame(key=key.removeprefix("observation.images."), jpeg=encode_frame(image, quality)))
    msg = uad_pb2.Observation(chunk_id=chunk_id, frames=frames, state=observation["observation.state"].tolist(),
                              instruction=observation["task"], sent_unix_ns=time.time_ns())  # fmt: skip
    if noise_seed is not None:
        msg.has_noise_seed, msg.noise_seed = True, noise_seed
    if inference_delay:
        msg.inference_delay = int(inference_delay)
    if left_over is not None and len(left_over):
        rows = np.asarray(left_over, dtype=np.float32)
        msg.left_over.extend(rows.ravel().tolist())
        msg.left_over_rows = rows.shape[0]
    return msg


class RemoteEngine:
    def __init__(self, cfg: Config, address: str | None = None):
        self.cfg = cfg
        self.address = address or cfg.policy.remote
        self.session = uuid.uuid4().hex
        token = os.environ.get(cfg.remote.token_env)
        self._metadata = [(SESSION_KEY, self.session)] + ([("authorization", f"Bearer {token}")] if token else [])
        self._channel = None
        self._stub = None
        self.link_error: str | None = None
        self._inflight: set[ChunkHandle] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._next_id = 0
        self.encode_send_ns: list[int] = []

    # ---------------------------------------------------------------- connection
    def connect(self) -> RemoteEngine:
        """(Re)connect and check the server answers; the heartbeat starts."""
        self.close()
        check_dialing(self.cfg, self.address)
        r = self.cfg.remote
        options = [("grpc.max_send_message_length", r.max_message_bytes),
                   ("grpc.max_receive_message_length", r.max_message_bytes)]  # fmt: skip
        if r.tls_cert:
            with open(r.tls_cert, "rb") as f:
                self._channel = grpc.secure_channel(self.address, grpc.ssl_channel_credentials(f.read()), options)
        else:
            self._channel = grpc.insecure_channel(self.address, options)
        self._stub = uad_pb2_grpc.UADInferenceStub(self._channel)
        self._stop.clear()
        self.link_error = None
        try:
            answer = self._stub.Ping(uad_pb2.Heartbeat(sent_unix_ns=time.time_ns()), timeout=r.link_timeout_s,
                                     metadata=self._metadata)  # fmt: skip
        except grpc.RpcError as exc:
            self.close()
            raise ConnectionError(f"remote policy {self.address}: {_describe(exc)}") from None
        refusal = self._contradiction(answer)
        if refusal:
            self.close()
            raise UserError(refusal)
        threading.Thread(target=self._heartbeat, daemon=True, name="remote-heartbeat").start()
        return self

    def _contradiction(self, answer) -> str | None:
        """Why this robot PC must not use the server's actions, or None: the server's checkpoint (its config,
        checked against the checkpoint when it loaded, e.g. absolute for a use_relative_actions checkpoint)
        produces actions of another representation or size than this config converts."""
        p = self.cfg.policy
        theirs = answer.action_representation
        if theirs and theirs != p.action_representation:
            return (f"remote policy {self.address}: its checkpoint's actions are {theirs}, this config's "
                    f"policy.action_representation is {p.action_representation}: set it to {theirs}")  # fmt: skip
        if answer.action_dim and answer.action_dim != p.features.action_dim:
            return (f"remote policy {self.address}: its actions have {answer.action_dim} values, this config's "
                    f"policy.features.action_dim is {p.features.action_dim}")  # fmt: skip
        return None

    def close(self, timeout: float = 2.0) -> None:
        """End the session (best effort: a dead link ends it by the server's timeout) and the channel."""
        self._stop.set()
        if self._stub is not None and self.link_error is None:
            try:
                self._stub.Ping(uad_pb2.Heartbeat(end_session=True), timeout=timeout, metadata=self._metadata)
            except grpc.RpcError:
                pass
        if self._channel is not None:
            self._channel.close()
        self._channel = self._stub = None

    def _heartbeat(self) -> None:
        r = self.cfg.remote
        while not self._stop.wait(r.heartbeat_period_s):
            try:
                self._stub.Ping(uad_pb2.Heartbeat(sent_unix_ns=time.time_ns()), timeout=r.link_timeout_s,
                                metadata=self._metadata)  # fmt: skip
            except (grpc.RpcError, ValueError, AttributeError) as exc:
                if self._stop.is_set():
                    return
                self._lose(f"link to {self.address} lost: {_describe(exc)}")
                return

    def _lose(self, why: str) -> None:
        self.link_error = why
        with self._lock:
            handles = list(self._inflight)
        for handle in handles:
            handle._fail(InferenceError(why))

    # ---------------------------------------------------------------- chunks
    def start_chunk(self, observation: dict, noise=None, inference_delay=None, prev_chunk_left_over=None,
                    noise_seed: int | None = None) -> ChunkHandle:  # fmt: skip
        if self.link_error or self._stub is None:
            raise InferenceError(self.link_error or f"remote policy {self.address}: not connected (connect())")
        handle = ChunkHandle(self._next_id, 0)
        self._next_id += 1
        with self._lock:
            self._inflight.add(handle)
        args = (handle, observation, noise_seed, inference_delay, prev_chunk_left_over)
        threading.Thread(target=self._run, args=args, daemon=True, name="remote-chunk").start()
        return handle

    def _run(self, handle: ChunkHandle, observation, noise_seed, inference_delay, left_over) -> None:
        t = handle.times
        try:
            start = time.monotonic_ns()
            left = None if left_over is None else np.asarray(left_over)
            quality = self.cfg.remote.jpeg_quality
            msg = observation_message(observation, handle.chunk_id, quality, noise_seed, inference_delay, left)
            t.send_ns = time.monotonic_ns()
            first = None
            for part in self._stub.Infer(msg, metadata=self._metadata, timeout=self.cfg.safety.inference_stall_s * 5):
                now = time.monotonic_ns()
                if first is None:
                    first = part
                    t.first_byte_ns = now
                    self.encode_send_ns.append(t.send_ns - start)
                    # the server's clock mapped onto ours through the first part's arrival
                    offset = now - int(part.server_release_ms * 1e6)
                    t.prefix_done_ns = offset + int(part.server_prefix_done_ms * 1e6)
                    t.network_ns = max(0, (now - t.send_ns) - int(part.server_release_ms * 1e6))
                handle.num_urgent = part.num_urgent
                actions = checked_actions(part, self.cfg.policy.chunk_size, self.cfg.policy.features.action_dim)
                if part.kind == uad_pb2.ChunkPart.URGENT:
                    t.urgent_release_ns = now
                    handle._release_urgent(actions)
                else:
                    t.step_done_ns = [offset + int(ms * 1e6) for ms in part.server_step_done_ms]
                    t.tail_release_ns = now
                    if not handle.num_urgent:
                        t.urgent_release_ns = now
                    handle.ghost = to_array(part.ghost) if part.HasField("ghost") else None
                    handle.model_actions = to_array(part.model_actions) if part.HasField("model_actions") else None
                    handle._release_all(actions)
            if not handle.done:
                raise InferenceError("the server closed the stream before the tail")
        except grpc.RpcError as exc:
            handle._fail(InferenceError(f"remote policy {self.address}: {_describe(exc)}"))
        except InferenceError as exc:
            handle._fail(exc)
        finally:
            with self._lock:
                self._inflight.discard(handle)


def _describe(exc) -> str:
    if isinstance(exc, grpc.RpcError) and hasattr(exc, "code"):
        return f"{exc.code().name}: {exc.details()}"
    return str(exc)
