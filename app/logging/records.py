"""Run records: ``runs/<run-id>/`` with run.json, config.yaml, one .rrd per episode and episodes.jsonl.

Every append is one ``write`` of one complete line followed by ``fsync``, so a crash or power cut
loses at most the episode in progress; a torn last line (no newline) is ignored when reading.
Relabelling rewrites the file through a synced temporary file and an atomic rename.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from app.config import REPO_ROOT
from app.errors import UserError

RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
LABELS = ("success", "failure", "discard")
REQUIRED = {"task": str, "index": int, "mode": str, "label": (str, type(None)), "aal_ms": (int, float),
            "dbl_ms": (int, float), "warmup": bool, "stop_reason": str}  # fmt: skip


def file_sha256(path: Path, chunk: int = 16 * 1024**2) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def checkpoint_identity(checkpoint_dir: Path) -> dict:
    weights = Path(checkpoint_dir) / "model.safetensors"
    return {
        "path": str(Path(checkpoint_dir).resolve()),
        "model_sha256": file_sha256(weights) if weights.exists() else None,
    }


def code_version() -> str:
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=REPO_ROOT, capture_output=True,
                             text=True, timeout=5)  # fmt: skip
        if out.returncode == 0 and out.stdout.strip():
            return f"git {out.stdout.strip()}"
    except (OSError, subprocess.TimeoutExpired):
        pass
    from importlib.metadata import version

    return f"nova-uad {version('nova-uad')}"


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


@dataclass
class RunDir:
    path: Path

    @classmethod
    def create(cls, base: Path, run_id: str, meta: dict, config_yaml: str) -> RunDir:
        path = Path(base) / run_id
        path.mkdir(parents=True, exist_ok=False)
        write_atomic(path / "config.yaml", config_yaml)
        write_atomic(path / RUN_FILE, json.dumps(meta, indent=2) + "\n")
        (path / EPISODES_FILE).touch()
        return cls(path)

    @classmethod
    def open(cls, path: str | Path) -> RunDir:
        path = Path(path)
        if not (path / RUN_FILE).is_file() or not (path / EPISODES_FILE).is_file():
            raise UserError(f"{path}: not a run directory (no {RUN_FILE} and {EPISODES_FILE})")
        return cls(path)

    @property
    def meta(self) -> dict:
        try:
            return json.loads((self.path / RUN_FILE).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UserError(f"{self.path / RUN_FILE}: unreadable run metadata ({exc})") from None

    def append(self, record: dict) -> None:
        line = (json.dumps(record) + "\n").encode()
        fd = os.open(self.path / EPISODES_FILE, os.O_WRONLY | os.O_APPEND)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)

    def episodes(self) -> list[dict]:
        return read_episodes(self.path / EPISODES_FILE)

    def set_label(self, index: int, label: str, note: str | None) -> dict:
        if label not in LABELS:
            raise UserError(f"label must be one of {', '.join(LABELS)}, got {label!r}")
        records = self.episodes()
        matches = [r for r in records if r["index"] == index]
        if not matches:
            known = ", ".join(str(r["index"]) for r in records) or "none"
            raise UserError(f"{self.path}: no episode {index} (episodes: {known})")
        for r in matches:
            r["label"] = label
            if note is not None:
                r["note"] = note
        write_atomic(self.path / EPISODES_FILE, "".join(json.dumps(r) + "\n" for r in records))
        return matches[-1]

    def finished(self) -> list[dict]:
        """Episodes that count towards --episodes: every recorded one not labelled discard."""
        return [r for r in self.episodes() if r.get("label") != "discard"]


def read_episodes(path: Path) -> list[dict]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror})") from None
    lines = text.split("\n")
    torn = lines[-1]  # no newline after it: an append cut short by a crash
    records = []
    for number, line in enumerate(lines[:-1], start=1):
        if not line.strip():
            continue
        records.append(_parse_record(path, number, line))
    if torn.strip():
        try:
            records.append(_parse_record(path, len(lines), torn))
        except UserError:
            pass  # the episode in progress when the process died: not recorded
    return records


def _parse_record(path: Path, number: int, line: str) -> dict:
    try:
        record = json.loads(line)
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}:{number}: malformed record ({exc.msg})") from None
    if not isinstance(record, dict):
        raise UserError(f"{path}:{number}: malformed record (not an object)")
    for key, types in REQUIRED.items():
        if key not in record:
            raise UserError(f"{path}:{number}: malformed record (no {key})")
        if not isinstance(record[key], types) or (types is int and isinstance(record[key], bool)):
            raise UserError(f"{path}:{number}: malformed record ({key} has the wrong type)")
    if record["label"] is not None and record["label"] not in LABELS:
        raise UserError(f"{path}:{number}: malformed record (label {record['label']!r})")
    return record
