"""`nova-uad doctor`: one pass/fail line per thing the application needs."""

from __future__ import annotations

import importlib.metadata
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from app.config import REPO_ROOT, Config
from drivers.gripper.doctor import check_canopen_gripper

LEROBOT_VERSION = "0.6.1"
MIN_FREE_DISK_BYTES = 5 * 1024**3  # an hour of JPEG frames from two cameras, with margin


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str


def check_python() -> Check:
    v = sys.version_info
    return Check("python", v[:2] == (3, 12), f"{v.major}.{v.minor}.{v.micro} (needs 3.12)")


def check_torch(device: str) -> Check:
    try:
        import torch
    except ImportError as exc:
        return Check("torch", False, f"not importable: {exc}")
    cuda = torch.cuda.is_available()
    detail = f"{torch.__version__}, CUDA {'available' if cuda else 'not available'}"
    if device.startswith("cuda") and not cuda:
        return Check("torch", False, f"{detail}, but policy.device is {device}")
    return Check("torch", True, f"{detail} (policy.device {device})")


def check_lerobot() -> Check:
    try:
        version = importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError:
        return Check("lerobot", False, "not installed")
    return Check("lerobot", version == LEROBOT_VERSION, f"{version} (needs {LEROBOT_VERSION})")


def check_camera(name: str, source: str) -> Check:
    if source == "synthetic":
        return Check(f"camera {name}", True, "synthetic (rendered by the mock)")
    if source.startswith("/dev/") and not os.path.exists(source):
        return Check(f"camera {name}", False, f"{source} does not exist")
    import cv2

    cap = cv2.VideoCapture(source)
    try:
        if not cap.isOpened():
            return Check(f"camera {name}", False, f"{source} does not open")
        ok, frame = cap.read()
        if not ok or frame is None:
            return Check(f"camera {name}", False, f"{source} opens but delivers no frame")
        return Check(f"camera {name}", True, f"{source} delivers {frame.shape[1]}x{frame.shape[0]}")
    finally:
        cap.release()


def check_port(label: str, host: str, port: int, timeout_s: float) -> Check:
    start = time.monotonic()
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        return Check(label, False, f"{host}:{port} {reason} after {time.monotonic() - start:.2f} s")
    return Check(label, True, f"{host}:{port} answers")


def check_disk(run_dir: str) -> Check:
    path = Path(run_dir)
    if not path.is_absolute():
        path = REPO_ROOT / path
    probe = path
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    ok = free >= MIN_FREE_DISK_BYTES
    return Check(
        "disk", ok, f"{free / 1024**3:.1f} GiB free under {path} (needs {MIN_FREE_DISK_BYTES / 1024**3:.0f} GiB)"
    )


def run_checks(cfg: Config, timeout_s: float = 1.0) -> list[Check]:
    r = cfg.robot
    checks = [check_python(), check_torch(cfg.policy.device), check_lerobot()]
    checks += [check_camera(c.name, c.source) for c in cfg.cameras]
    checks.append(check_port("robot dashboard", r.address, r.dashboard_port, timeout_s))
    checks.append(check_port("robot feedback", r.address, r.feedback_port, timeout_s))
    if r.firmware == "v3":
        checks.append(check_port("robot motion (V3)", r.address, r.motion_port, timeout_s))
    checks += check_canopen_gripper(cfg.gripper, timeout_s)
    checks.append(check_disk(cfg.logging.run_dir))
    return checks
