import dataclasses
import time
import uuid

import can
import pytest

from app.config import CONFIG_DIR, load_config
from drivers.gripper.can_gripper import CanGripper, GripperFault, GripperTimeout, encode_command
from drivers.mock.gripper import MockCanGripper


@pytest.fixture
def cfg():
    base = load_config(CONFIG_DIR / "sim.yaml").gripper
    return dataclasses.replace(base, can_channel=f"test-{uuid.uuid4().hex[:8]}", reply_timeout_s=0.3)


def test_command_frames_are_literal(cfg):
    profile = cfg.can_profile
    # opcode 1, position 0.25 * 1000 = 250 = 0x00FA little-endian, speed 50, force 30
    assert encode_command(profile, 1, 0.25, 0.5, 0.3) == bytes([0x01, 0xFA, 0x00, 50, 30, 0, 0, 0])
    big = dataclasses.replace(profile, byte_order="big")
    assert encode_command(big, 1, 0.25, 0.5, 0.3) == bytes([0x01, 0x00, 0xFA, 50, 30, 0, 0, 0])
    assert encode_command(profile, 2) == bytes([0x02, 0, 0, 0, 0, 0, 0, 0])


def test_gripper_over_virtual_bus_moves_and_reports(cfg):
    with MockCanGripper(cfg) as sim:
        gripper = CanGripper(cfg)
        try:
            assert gripper.status().position == pytest.approx(1.0)
            gripper.move(0.0, speed=1.0, force=0.4)
            sent = sim.frames[-1]
            assert sent.arbitration_id == 0x201 and bytes(sent.data) == bytes([1, 0, 0, 100, 40, 0, 0, 0])
            deadline = time.monotonic() + 3
            while (s := gripper.status()).moving and time.monotonic() < deadline:
                time.sleep(0.02)
            assert s.position == pytest.approx(0.0, abs=1e-3) and not s.moving
        finally:
            gripper.close()


def test_gripper_that_does_not_answer_raises(cfg):
    with MockCanGripper(cfg) as sim:
        sim.silent = True
        gripper = CanGripper(cfg)
        try:
            with pytest.raises(GripperTimeout, match="no status within 0.3 s"):
                gripper.status()
        finally:
            gripper.close()


def test_gripper_fault_raises(cfg):
    with MockCanGripper(cfg) as sim:
        sim.fault = True
        gripper = CanGripper(cfg)
        try:
            with pytest.raises(GripperFault):
                gripper.status()
        finally:
            gripper.close()


def test_frames_for_other_nodes_are_ignored(cfg):
    bus = can.Bus(interface="virtual", channel=cfg.can_channel)
    other = can.Bus(interface="virtual", channel=cfg.can_channel)
    try:
        other.send(can.Message(arbitration_id=0x185, data=bytes(8), is_extended_id=False))  # node 5's status
        with pytest.raises(GripperTimeout):
            CanGripper(cfg, bus=bus).status()
    finally:
        bus.shutdown()
        other.shutdown()
