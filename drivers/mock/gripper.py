"""A virtual-CAN gripper that answers the CAN gripper driver with the shipped profile."""

from __future__ import annotations

import threading
import time

import can

from app.config import GripperConfig
from drivers.gripper.can_gripper import FLAG_FAULT, FLAG_HOLDING, FLAG_MOVING, OP_MOVE, OP_STATUS

STROKE_PER_S = 2.0  # fraction of the full stroke per second at full speed


class MockCanGripper:
    def __init__(self, cfg: GripperConfig):
        self.cfg = cfg
        self.profile = cfg.can_profile
        self.position = 1.0
        self.target = 1.0
        self.speed = 1.0
        self.force = 0.0
        self.fault = False
        self.silent = False  # fault injection: stop answering
        self.object_at: float | None = None  # closing stops here, holding an object
        self.frames: list[can.Message] = []
        self._bus = can.Bus(interface="virtual", channel=cfg.can_channel, receive_own_messages=False)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, daemon=True, name="mock-gripper")

    def start(self) -> MockCanGripper:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._bus.shutdown()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _advance(self, dt: float) -> None:
        step = STROKE_PER_S * self.speed * dt
        delta = max(-step, min(step, self.target - self.position))
        self.position += delta
        if self.object_at is not None and self.target < self.object_at <= self.position - delta + 1e-12:
            self.position = max(self.position, self.object_at)

    def _status_frame(self) -> can.Message:
        holding = (
            self.object_at is not None and abs(self.position - self.object_at) < 1e-6 and self.target < self.position
        )
        flags = FLAG_MOVING if abs(self.target - self.position) > 1e-6 and not holding else 0
        flags |= FLAG_HOLDING if holding else 0
        flags |= FLAG_FAULT if self.fault else 0
        pos = int(round(self.position * self.profile.position_full_scale)).to_bytes(2, self.profile.byte_order)
        force = int(round(self.force * self.profile.force_full_scale)) if holding else 0
        data = bytes([flags, *pos, force, 0, 0, 0, 0])
        return can.Message(arbitration_id=self.profile.status_id + self.cfg.node_id, data=data, is_extended_id=False)

    def _run(self) -> None:
        last = time.monotonic()
        command_id = self.profile.command_id + self.cfg.node_id
        while not self._stop.is_set():
            msg = self._bus.recv(timeout=0.01)
            now = time.monotonic()
            with self._lock:
                self._advance(now - last)
                last = now
                if msg is None or msg.arbitration_id != command_id:
                    continue
                self.frames.append(msg)
                data = bytes(msg.data)
                if data[0] == OP_MOVE:
                    raw = int.from_bytes(data[1:3], self.profile.byte_order)
                    self.target = raw / self.profile.position_full_scale
                    self.speed = max(data[3] / self.profile.speed_full_scale, 0.01)
                    self.force = data[4] / self.profile.force_full_scale
                elif data[0] != OP_STATUS:
                    continue
                if not self.silent:
                    self._bus.send(self._status_frame())
