"""Grippers: a CAN gripper over python-can (layout from the config's profile) and a tool-DO one."""

from __future__ import annotations

import time
from dataclasses import dataclass

import can

from app.config import CanGripperProfile, GripperConfig

OP_MOVE, OP_STATUS = 1, 2
FLAG_MOVING, FLAG_HOLDING, FLAG_FAULT = 0x01, 0x02, 0x80


class GripperTimeout(TimeoutError):
    """The gripper did not answer within its reply timeout."""


class GripperFault(RuntimeError):
    """The gripper reported a fault."""


@dataclass(frozen=True)
class GripperStatus:
    position: float  # 0 closed .. 1 fully open
    force: float  # 0..1
    moving: bool
    holding: bool
    fault: bool
    received_ns: int


def encode_command(profile: CanGripperProfile, opcode: int, position: float = 0.0, speed: float = 0.0,
                   force: float = 0.0) -> bytes:  # fmt: skip
    def scaled(value: float, full: int) -> int:
        return int(round(min(max(value, 0.0), 1.0) * full))

    pos = scaled(position, profile.position_full_scale).to_bytes(2, profile.byte_order)
    return bytes([opcode, *pos, scaled(speed, profile.speed_full_scale), scaled(force, profile.force_full_scale),
                  0, 0, 0])  # fmt: skip


def decode_status(profile: CanGripperProfile, data: bytes, received_ns: int) -> GripperStatus:
    if len(data) < 4:
        raise ValueError(f"gripper status frame has {len(data)} bytes, expected at least 4")
    flags = data[0]
    return GripperStatus(
        position=int.from_bytes(data[1:3], profile.byte_order) / profile.position_full_scale,
        force=data[3] / profile.force_full_scale,
        moving=bool(flags & FLAG_MOVING),
        holding=bool(flags & FLAG_HOLDING),
        fault=bool(flags & FLAG_FAULT),
        received_ns=received_ns,
    )


class CanGripper:
    def __init__(self, cfg: GripperConfig, bus: can.BusABC | None = None):
        self.cfg = cfg
        self.profile = cfg.can_profile
        self.command_id = self.profile.command_id + cfg.node_id
        self.status_id = self.profile.status_id + cfg.node_id
        self._own_bus = bus is None
        self.bus = bus or can.Bus(interface=cfg.can_interface, channel=cfg.can_channel, bitrate=cfg.can_bitrate)

    def close(self) -> None:
        if self._own_bus:
            self.bus.shutdown()

    def _exchange(self, data: bytes) -> GripperStatus:
        self.bus.send(can.Message(arbitration_id=self.command_id, data=data, is_extended_id=False))
        deadline = time.monotonic() + self.cfg.reply_timeout_s
        while (remaining := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=remaining)
            if msg is not None and msg.arbitration_id == self.status_id and not msg.is_error_frame:
                status = decode_status(self.profile, bytes(msg.data), time.monotonic_ns())
                if status.fault:
                    raise GripperFault(f"gripper {self.profile.name} (node {self.cfg.node_id}) reports a fault")
                return status
        raise GripperTimeout(
            f"gripper {self.profile.name} (node {self.cfg.node_id}) on {self.cfg.can_channel}: "
            f"no status within {self.cfg.reply_timeout_s} s"
        )

    def move(self, position: float, speed: float = 1.0, force: float = 0.5) -> GripperStatus:
        """Command an opening (0 closed .. 1 open); returns the gripper's acknowledging status."""
        return self._exchange(encode_command(self.profile, OP_MOVE, position, speed, force))

    def status(self) -> GripperStatus:
        return self._exchange(encode_command(self.profile, OP_STATUS))


class ToolDoGripper:
    """A simple gripper switched by one of the Nova's tool digital outputs (closed when on)."""

    def __init__(self, arm, index: int):
        self.arm, self.index = arm, index

    def move(self, position: float, speed: float = 1.0, force: float = 0.5) -> None:
        self.arm.tool_do(self.index, position < 0.5)

    def close(self) -> None:
        pass
