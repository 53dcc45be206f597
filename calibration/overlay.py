"""The per-robot calibration overlay configs/calibration/<robot-id>.yaml: merged, validated, never lost.

Each tool merges its keys into the overlay with a ``calibration.<tool>`` block (date, version,
residuals). A previous file is kept as ``<robot-id>.<timestamp>.yaml.bak`` before the new one
replaces it, and the merged result must load as part of the config before it is written. Commands that
write at once take turns (a lock on the calibration directory), so none loses another's keys.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
from datetime import UTC, datetime
from importlib.metadata import version
from pathlib import Path

import yaml

from app.config import CONFIG_DIR, load_config
from app.logging.records import write_atomic


def _merge(base: dict, top: dict) -> dict:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def write_overlay(config_path: Path, robot_id: str, updates: dict, tool: str, residuals: dict,
                  calibration_dir: Path | None = None) -> Path:  # fmt: skip
    cal_dir = Path(calibration_dir) if calibration_dir else CONFIG_DIR / "calibration"
    cal_dir.mkdir(parents=True, exist_ok=True)
    path = cal_dir / f"{robot_id}.yaml"
    with _locked(cal_dir):
        current = yaml.safe_load(path.read_text()) if path.exists() else {}
        meta = {"date": datetime.now(UTC).isoformat(timespec="seconds"), "version": version("nova-uad"),
                "residuals": residuals}  # fmt: skip
        merged = _merge(current or {}, {**updates, "calibration": {tool: meta}})
        text = f"# written by nova-uad calibrate {tool}; previous versions are kept as {robot_id}.*.yaml.bak\n"
        text += yaml.safe_dump(merged, sort_keys=False)
        staging = cal_dir / f".{robot_id}.check"
        staging.mkdir(exist_ok=True)
        try:
            (staging / f"{robot_id}.yaml").write_text(text)
            load_config(config_path, calibration_dir=staging)  # refuse to write what the loader would refuse
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        if path.exists():
            shutil.copy2(path, _backup_path(cal_dir, robot_id))
        write_atomic(path, text)
    return path


@contextlib.contextmanager
def _locked(directory: Path):
    """The directory's own flock: nothing is left behind, and a killed holder releases it."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _backup_path(cal_dir: Path, robot_id: str) -> Path:
    """A name no earlier backup has: two writes within one second keep both previous versions."""
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    candidate, n = cal_dir / f"{robot_id}.{stamp}.yaml.bak", 1
    while candidate.exists():
        candidate, n = cal_dir / f"{robot_id}.{stamp}-{n}.yaml.bak", n + 1
    return candidate
