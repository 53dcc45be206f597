"""The `nova-uad calibrate` argument definitions (import-light: the CLI builds its parser from them)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.argtypes import bounded

SECONDS = bounded(float, 0, 3600, lo_open=True)


def add_arguments(sub) -> None:
    cal = sub.add_parser("calibrate", help="camera roles, intrinsics, hand-eye, tool offset, home pose, workspace box")
    which = cal.add_subparsers(dest="calibration", metavar="TOOL", required=True)

    def common(p, camera=False):
        p.add_argument("--config", default=str(Path(__file__).resolve().parent.parent / "configs" / "sim.yaml"))
        p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
        p.add_argument("--mock", action="store_true", help="on the simulator (its cameras render a known board)")
        p.add_argument("--calibration-dir", help=argparse.SUPPRESS)
        if camera:
            p.add_argument("--camera", required=True, help="camera name from the config (front, wrist)")
            p.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
            p.add_argument(
                "--square-m",
                type=bounded(float, 0, 0.2, lo_open=True),
                default=0.025,
                help="square size in m (default 0.025)",
            )

    cams = which.add_parser(
        "cameras", help="list the colour cameras (V4L2, or the mock's), write a contact sheet, bind roles to them"
    )
    common(cams)
    cams.add_argument("--bind", action="append", default=[], metavar="ROLE=INDEX|PATH",
                      help="a role and a camera as the listing prints it: its [index] or its path, e.g. front=0; "
                           "refused unless it delivers a frame")  # fmt: skip
    cams.add_argument("--sheet", help="contact sheet PNG (default: <calibration dir>/<robot.id>-cameras.png)")
    cams.add_argument("--sysfs-root", default="/sys/class/video4linux", help=argparse.SUPPRESS)
    cams.add_argument("--by-id-root", default="/dev/v4l/by-id", help=argparse.SUPPRESS)

    intr = which.add_parser("intrinsics", help="capture checkerboard views, calibrate, report RMS and per-view errors")
    common(intr, camera=True)
    intr.add_argument("--views", type=bounded(int, 5, 200), default=15, help="views to collect (default 15)")
    intr.add_argument("--seconds", type=SECONDS, default=60.0, help="give up collecting after this long (default 60)")
    intr.add_argument("--move-arm", action="store_true", help="move the arm through poses (board on the gripper or "
                      "wrist camera over a fixed board) instead of waving the board by hand")  # fmt: skip
    intr.add_argument(
        "--max-rms-px",
        type=bounded(float, 0, 10, lo_open=True),
        default=1.0,
        help="refuse to save above this RMS (default 1 px)",
    )

    he = which.add_parser("hand-eye", help="wrist: camera on the tool (eye-in-hand); front: fixed camera (eye-to-hand)")
    common(he, camera=True)
    he.add_argument("--poses", type=bounded(int, 5, 100), default=12, help="views to collect (default 12)")
    he.add_argument("--drag", action="store_true", help="hand-guide the arm to each pose instead of moving it")
    he.add_argument(
        "--max-residual-m",
        type=bounded(float, 0, 0.05, lo_open=True),
        default=0.005,
        help="refuse to save above this (default 5 mm)",
    )

    tcp = which.add_parser("tcp", help="tool offset from the gripper's spec (--offset) or a 4-point pivot (--pivot)")
    common(tcp)
    tcp.add_argument(
        "--offset",
        type=bounded(float),
        nargs="+",
        metavar="V",
        help="X Y Z [RX RY RZ] in m and rad (axis-angle); the tip within 0.5 m of the flange",
    )
    tcp.add_argument("--pivot", action="store_true", help="touch one point from 4+ orientations in drag mode")

    home = which.add_parser("home", help="record the arm's current joints as the robot's home pose (asks first)")
    common(home)

    ws = which.add_parser("workspace", help="hand-guide the tool to the corners of the safe box (drag mode); "
                          "refused unless the box holds the home pose")  # fmt: skip
    common(ws)
    ws.add_argument(
        "--margin-m", type=bounded(float, 0, 0.2), default=0.02, help="shrink the box by this much (default 2 cm)"
    )
