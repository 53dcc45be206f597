"""Run records: ``runs/<run-id>/`` with run.json, config.yaml, one .rrd per episode and episodes.jsonl.

Every access to episodes.jsonl holds ``RUN/.lock`` (``flock``): appends exclusively, so that a
relabelling (read, rewrite into a uniquely named synced temporary file, atomic rename) never loses
an append of a running session, and the next index is taken under the lock, so that two sessions
resuming one run never write the same index. An append writes one complete line (looping over
short writes) and ``fsync``s it. A torn last line (no newline: a crash mid-append) is repaired
before anything else touches the file: a complete record just gets its newline, anything else is
moved, never dropped, to ``episodes.jsonl.torn`` and named in :attr:`RunDir.warnings`. A full disk
is a one-line :class:`UserError`.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import secrets
import subprocess
import tempfile
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from app.config import REPO_ROOT
from app.errors import UserError

RUN_FILE = "run.json"
EPISODES_FILE = "episodes.jsonl"
TORN_FILE = EPISODES_FILE + ".torn"
LOCK_FILE = ".lock"
DISK_FULL = (errno.ENOSPC, errno.EDQUOT)
# Free disk under the run directory: three thresholds, each with its own job.
DOCTOR_FREE_DISK_BYTES = 5 * 1024**3  # doctor passes: an hour of JPEG frames from two cameras, with margin
RUN_START_FREE_DISK_BYTES = 2 * 1024**3  # `run` starts (its pre-flight)
EPISODE_FREE_DISK_BYTES = 512 * 1024**2  # below this an episode stops the arm (a fault) before the disk fills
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


@contextlib.contextmanager
def _disk_full_is_one_line(path: Path, what: str):
    try:
        yield
    except OSError as exc:
        if exc.errno in DISK_FULL:
            raise UserError(f"{path}: disk full ({exc.strerror}): {what}") from None
        raise


def write_all(fd: int, data: bytes) -> None:
    """os.write until every byte is written: a write may be short (a signal, a nearly full disk)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def write_atomic(path: Path, text: str) -> None:
    """Replace ``path`` by ``text`` through a synced temporary file of its own (unique name) and a rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with _disk_full_is_one_line(path, "not written"):
            write_all(fd, text.encode())
            os.fsync(fd)
        os.close(fd)
        fd = -1
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if fd >= 0:
            os.close(fd)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


@dataclass
class RunDir:
    path: Path
    warnings: list[str] = field(default_factory=list)  # repairs made, for the command to print

    @classmethod
    def create(cls, base: Path, run_id: str, meta: dict, config_yaml: str) -> RunDir:
        path = Path(base) / run_id
        path.mkdir(parents=True, exist_ok=False)
        write_atomic(path / "config.yaml", config_yaml)
        write_atomic(path / RUN_FILE, json.dumps(meta, indent=2) + "\n")
        (path / EPISODES_FILE).touch()
        return cls(path)

    @classmethod
    def create_new(cls, base: Path, name: str, meta: dict, config_yaml: str) -> RunDir:
        """A run under a fresh id: the time to the second, a random suffix (commands started in the same
        second never collide), then ``name``."""
        while True:
            run_id = f"{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}-{name}"
            with contextlib.suppress(FileExistsError):
                return cls.create(base, run_id, meta, config_yaml)

    @classmethod
    def open(cls, path: str | Path) -> RunDir:
        path = Path(path)
        if not (path / RUN_FILE).is_file() or not (path / EPISODES_FILE).is_file():
            raise UserError(f"{path}: not a run directory (no {RUN_FILE} and {EPISODES_FILE})")
        run = cls(path)
        with run._locked():
            run._repair()
        return run

    @property
    def meta(self) -> dict:
        try:
            return json.loads((self.path / RUN_FILE).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise UserError(f"{self.path / RUN_FILE}: unreadable run metadata ({exc})") from None

    @contextlib.contextmanager
    def _locked(self):
        try:
            fd = os.open(self.path / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise UserError(f"{self.path / LOCK_FILE}: cannot open the run's lock file ({exc.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # releases the lock

    def _repair(self) -> None:
        """Under the lock: end the file on a newline; a torn line that is no record goes to TORN_FILE."""
        path = self.path / EPISODES_FILE
        data = path.read_bytes()
        if not data or data.endswith(b"\n"):
            return
        cut = data.rfind(b"\n") + 1
        torn = data[cut:]
        fd = os.open(path, os.O_WRONLY)
        try:
            with _disk_full_is_one_line(path, f"its torn last line ({len(torn)} bytes) is not repaired"):
                if _is_record(torn):
                    os.lseek(fd, 0, os.SEEK_END)
                    write_all(fd, b"\n")
                    os.fsync(fd)
                    return
                torn_fd = os.open(self.path / TORN_FILE, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
                try:
                    write_all(torn_fd, torn + b"\n")
                    os.fsync(torn_fd)
                finally:
                    os.close(torn_fd)
                os.ftruncate(fd, cut)
                os.fsync(fd)
        finally:
            os.close(fd)
        self.warnings.append(f"WARNING: {path}: a torn last line ({len(torn)} bytes, an append cut short by a "
                             f"crash) was moved to {self.path / TORN_FILE}")  # fmt: skip

    def append(self, record: dict) -> int:
        """Append ``record`` under the next free index (taken under the lock, set in the record); returns it."""
        path = self.path / EPISODES_FILE
        with self._locked():
            self._repair()
            record["index"] = max((r["index"] for r in read_episodes(path)), default=-1) + 1
            line = (json.dumps(record) + "\n").encode()
            fd = os.open(path, os.O_WRONLY | os.O_APPEND)
            try:
                size = os.fstat(fd).st_size
                try:
                    with _disk_full_is_one_line(path, f"episode {record['index']} is not recorded"):
                        write_all(fd, line)
                        os.fsync(fd)
                except BaseException:
                    os.ftruncate(fd, size)  # no torn line left behind
                    raise
            finally:
                os.close(fd)
        return record["index"]

    def episodes(self) -> list[dict]:
        with self._locked():
            self._repair()
            return read_episodes(self.path / EPISODES_FILE)

    def set_label(self, index: int, label: str, note: str | None) -> dict:
        if label not in LABELS:
            raise UserError(f"label must be one of {', '.join(LABELS)}, got {label!r}")
        path = self.path / EPISODES_FILE
        with self._locked():
            self._repair()
            records = read_episodes(path)
            matches = [r for r in records if r["index"] == index]
            if not matches:
                known = ", ".join(str(r["index"]) for r in records) or "none"
                raise UserError(f"{self.path}: no episode {index} (episodes: {known})")
            for r in matches:
                r["label"] = label
                if note is not None:
                    r["note"] = note
            try:
                write_atomic(path, "".join(json.dumps(r) + "\n" for r in records))
            except UserError as exc:
                raise UserError(f"{exc}; episode {index} keeps its previous label") from None
        return matches[-1]

    def finished(self) -> list[dict]:
        """Episodes that count towards --episodes: every recorded one not labelled discard."""
        return [r for r in self.episodes() if r.get("label") != "discard"]


def read_episodes(path: Path) -> list[dict]:
    try:
        text = path.read_text()
    except OSError as exc:
        raise UserError(f"{path}: cannot read ({exc.strerror})") from None
    return [_parse_record(path, number, line) for number, line in enumerate(text.split("\n"), start=1) if line.strip()]


def _is_record(line: bytes) -> bool:
    try:
        _parse_record(Path(), 1, line.decode())
    except (UserError, UnicodeDecodeError):
        return False
    return True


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
