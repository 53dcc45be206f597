"""The configured gripper, started in its worker; on the ``virtual`` interface with its simulated node."""

from __future__ import annotations

from app.config import GripperConfig
from app.runtime.gripper_worker import GripperWorker


def start_simulated_node(cfg: GripperConfig):
    """The mock's CiA 402 node for this config (python-can's virtual bus lives in this process)."""
    from drivers.mock.gripper import MockCia402Gripper

    return MockCia402Gripper(cfg.can_channel, cfg.node_id, cfg.eds_path()).start()


def open_gripper(cfg: GripperConfig, arm) -> tuple[GripperWorker | None, object | None]:
    """(the gripper worker or None for ``kind: none``, the simulated node or None)."""
    if cfg.kind == "tool_do":
        from drivers.gripper.tool_do import ToolDoGripper

        return GripperWorker(ToolDoGripper(arm, cfg.tool_do_index)).start(), None
    if cfg.kind != "canopen":
        return None, None
    from drivers.gripper.cia402 import Cia402Gripper

    simulated = start_simulated_node(cfg) if cfg.can_interface == "virtual" else None
    try:
        gripper = Cia402Gripper(cfg)
        try:
            gripper.enable()
            position = gripper.status().position
        except BaseException:
            gripper.close()
            raise
    except BaseException:
        if simulated is not None:
            simulated.stop()
        raise
    return GripperWorker(gripper, initial_position=position).start(), simulated
