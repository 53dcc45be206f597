"""V4L2 camera discovery without pyrealsense2: sysfs names and stable /dev/v4l/by-id paths.

A RealSense exposes several video nodes (depth, infrared, colour, metadata); the colour node
is the one whose sysfs name ends in "RGB" with ``index`` 0 (metadata nodes have index 1).
Node names were taken from public udev/V4L2 listings of D4xx cameras, not checked on a D405
here: ``COLOUR_NAME_MARKERS`` is the one place to correct them.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

SYSFS_ROOT = Path("/sys/class/video4linux")
BY_ID_ROOT = Path("/dev/v4l/by-id")
COLOUR_NAME_MARKERS = ("RGB", "Color")


@dataclass(frozen=True)
class VideoDevice:
    node: str  # /dev/videoN
    name: str  # sysfs name
    index: int  # sysfs index (0: a capture stream, 1: its metadata)
    by_id: str | None  # the stable path, when udev made one
    realsense_model: str | None  # "D455", "D405", ... or None for other cameras
    colour: bool

    @property
    def stable_path(self) -> str:
        return self.by_id or self.node


def _read(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError:
        return ""


def discover(
    sysfs_root: Path = SYSFS_ROOT, by_id_root: Path = BY_ID_ROOT, dev_root: Path = Path("/dev")
) -> list[VideoDevice]:
    by_id: dict[str, str] = {}
    if by_id_root.is_dir():
        for link in sorted(by_id_root.iterdir()):
            target = os.path.realpath(link)
            by_id.setdefault(os.path.basename(target), str(link))
    devices = []
    if not sysfs_root.is_dir():
        return devices
    for entry in sorted(sysfs_root.iterdir(), key=lambda p: int(re.sub(r"\D", "", p.name) or 0)):
        if not entry.name.startswith("video"):
            continue
        name = _read(entry / "name")
        index = int(_read(entry / "index") or 0)
        model = None
        m = re.search(r"RealSense.*?(D?4\d\d)", name)
        if m:
            model = "D" + m.group(1).lstrip("D")
        colour = index == 0 and (model is None or any(k in name for k in COLOUR_NAME_MARKERS))
        devices.append(VideoDevice(str(dev_root / entry.name), name, index, by_id.get(entry.name), model, colour))
    return devices


def colour_cameras(devices: list[VideoDevice]) -> list[VideoDevice]:
    """The nodes that deliver colour frames: RealSense colour nodes and other UVC capture nodes."""
    return [d for d in devices if d.colour]
