"""`nova-uad gripper`: drive and read the CiA 402 gripper alone, for bring-up."""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

ACTIONS = ("open", "close", "status", "reset", "scan")
SCAN_LISTEN_S = 0.3  # answers to the SDO probes come back within a few ms on a healthy bus


def add_arguments(sub) -> None:
    from app.config import DEFAULT_CONFIG

    p = sub.add_parser(
        "gripper",
        help="drive or read the CANopen gripper alone: open, close, status, reset (fault), scan (node ids)",
        description=(
            "Brings the CiA 402 gripper up as an episode does (NMT, PDO mapping from its EDS, profile position, "
            "OPERATION ENABLED), then opens or closes it and waits for the motion to end, prints its status, "
            "resets a fault, or lists the node ids answering on the bus (scan). --mock runs against the mock's "
            "node on python-can's virtual bus."
        ),
    )
    p.add_argument("action", choices=ACTIONS)
    p.add_argument("--config", default=str(DEFAULT_CONFIG), help="config file (default: configs/sim.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config key, e.g. --set gripper.node_id=2 (repeatable)")  # fmt: skip
    p.add_argument("--mock", action="store_true", help="the mock's CiA 402 node on the virtual bus")


def describe(status) -> str:
    return (
        f"{status.state}, open {status.position:.3f} of the stroke, force {status.force:.2f}, "
        f"{'holding an object' if status.holding else 'moving' if status.moving else 'at rest'}"
        + (", FAULT" if status.fault else "")
    )


def run(args: argparse.Namespace) -> int:
    from app.config import load_config
    from app.errors import UserError
    from drivers.gripper.base import GripperFault, GripperSetupError, GripperTimeout

    cfg = load_config(args.config, args.overrides).gripper
    if cfg.kind != "canopen":
        raise UserError(f"{args.config}: gripper.kind is {cfg.kind}; this command drives a canopen gripper")
    if args.mock:
        cfg = dataclasses.replace(cfg, can_interface="virtual")
    try:
        return _run(args.action, cfg)
    except (GripperFault, GripperTimeout, GripperSetupError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 3


def _run(action: str, cfg) -> int:
    from app.runtime.gripper_factory import start_simulated_node
    from drivers.gripper.cia402 import Cia402Gripper, scan

    simulated = start_simulated_node(cfg) if cfg.can_interface == "virtual" else None
    where = f"{cfg.can_interface}:{cfg.can_channel}" + (" (the mock's node)" if simulated else "")
    try:
        if action == "scan":
            found = scan(cfg, SCAN_LISTEN_S)
            print(f"node ids answering on {where}: {', '.join(map(str, found)) or 'none'}")
            return 0 if found else 1
        gripper = Cia402Gripper(cfg)
        try:
            if action == "reset":
                gripper.reset_fault()
            elif action in ("open", "close"):
                gripper.enable()
                status = gripper.move(1.0 if action == "open" else 0.0)
                deadline = time.monotonic() + gripper.full_stroke_s() * 2 + 1.0
                while status.moving and time.monotonic() < deadline:
                    time.sleep(0.02)
                    status = gripper.status()
            print(f"gripper node {cfg.node_id} on {where}: {describe(gripper.status())}")
        finally:
            gripper.close()
    finally:
        if simulated is not None:
            simulated.stop()
    return 0
