"""`nova-uad doctor`'s look at the CANopen gripper: it only listens and reads by SDO, it changes nothing."""

from __future__ import annotations

import time

from app.config import GripperConfig

HEARTBEAT_PERIODS_TO_WAIT = 3


def state_of(statusword: int) -> str:
    from canopen.profiles.p402 import State402

    for state, (mask, bits) in State402.SW_MASK.items():
        if statusword & mask == bits:
            return state
    return "UNKNOWN"


def check_canopen_gripper(cfg: GripperConfig, timeout_s: float) -> list:
    """Checks of the node: it answers SDO, its heartbeat and NMT state, its statusword, its error register."""
    if cfg.kind != "canopen":
        return []
    from canopen import RemoteNode
    from canopen.nmt import NMT_STATES
    from canopen.sdo import SdoAbortedError, SdoCommunicationError

    from app.doctor import Check
    from drivers.gripper.base import GripperSetupError
    from drivers.gripper.cia402 import describe_error, load_object_dictionary, open_network
    from drivers.gripper.factory import start_simulated_node

    label = f"gripper node {cfg.node_id}"
    where = f"{cfg.can_interface}:{cfg.can_channel}"
    try:
        od = load_object_dictionary(cfg)
        network = open_network(cfg)
    except GripperSetupError as exc:
        return [Check(label, False, str(exc))]
    simulated = start_simulated_node(cfg) if cfg.can_interface == "virtual" else None
    if simulated is not None:
        where += " (the mock's node)"
    heartbeats: list[tuple[float, int]] = []
    node = RemoteNode(cfg.node_id, od)
    node.sdo.RESPONSE_TIMEOUT = timeout_s
    network.add_node(node)
    node.nmt.add_heartbeat_callback(lambda state: heartbeats.append((time.monotonic(), state)))
    checks = []
    try:
        try:
            device_type = node.sdo[0x1000].raw
            period_ms = node.sdo[0x1017].raw
            statusword = node.sdo[0x6041].raw
            error_register = node.sdo[0x1001].raw
            error_code = node.sdo[0x603F].raw
        except (SdoCommunicationError, SdoAbortedError) as exc:
            return [Check(label, False, f"{where}: no SDO answer ({exc}); check power, node id and bitrate")]
        profile = device_type & 0xFFFF
        checks.append(Check(label, profile == 402, f"{where}: device type 0x{device_type:08X} (profile {profile})"))
        if period_ms == 0:
            checks.append(Check(f"{label} heartbeat", True, "off (0x1017 = 0); the app sets it at start"))
        else:
            deadline = time.monotonic() + HEARTBEAT_PERIODS_TO_WAIT * period_ms / 1000
            while len(heartbeats) < 2 and time.monotonic() < deadline:
                time.sleep(0.005)
            if not heartbeats:
                checks.append(Check(f"{label} heartbeat", False, f"none within {HEARTBEAT_PERIODS_TO_WAIT} periods of "
                                                               f"{period_ms} ms (0x1017)"))  # fmt: skip
            else:
                nmt = NMT_STATES.get(heartbeats[-1][1], f"unknown {heartbeats[-1][1]}")
                ok = nmt in ("PRE-OPERATIONAL", "OPERATIONAL")
                checks.append(Check(f"{label} heartbeat", ok, f"every {period_ms} ms, NMT state {nmt}"))
        state = state_of(statusword)
        detail = f"0x{statusword:04X}, {state}"
        if state == "FAULT":
            detail += f", error code {describe_error(error_code)}"
        checks.append(Check(f"{label} statusword", state != "FAULT", detail))
        checks.append(Check(f"{label} error register", error_register == 0, f"0x{error_register:02X} (0x1001)"))
        return checks
    finally:
        network.disconnect()
        if simulated is not None:
            simulated.stop()
