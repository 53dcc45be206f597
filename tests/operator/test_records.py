"""episodes.jsonl under faults: short writes, torn lines, concurrent relabelling and resuming, a full disk."""

import errno
import json
import os
import subprocess
import sys
import threading
import time

import pytest

from app.errors import UserError
from app.logging import records
from app.logging.records import RunDir

CLI = [sys.executable, "-m", "app.cli"]


def rec(index=0, label=None):
    return {"task": "button", "index": index, "mode": "uad", "label": label, "aal_ms": 1.0, "dbl_ms": 2.0,
            "warmup": False, "stop_reason": "time limit", "note": ""}  # fmt: skip


@pytest.fixture
def run(tmp_path):
    return RunDir.create(tmp_path, "r1", {"task": "button", "mode": "uad", "episodes": 3}, "x: 1\n")


def test_a_short_write_is_continued_until_the_whole_line_is_written(run, monkeypatch):
    real_write = os.write
    monkeypatch.setattr(os, "write", lambda fd, data: real_write(fd, bytes(data[:7])))
    run.append(rec())
    run.append(rec())
    monkeypatch.undo()
    assert [r["index"] for r in run.episodes()] == [0, 1]


def test_a_torn_last_line_is_kept_aside_said_and_never_joined(run):
    run.append(rec())
    torn = b'{"task": "button", "ind'
    with open(run.path / "episodes.jsonl", "ab") as f:
        f.write(torn)
    reopened = RunDir.open(run.path)
    assert len(reopened.warnings) == 1 and "torn last line" in reopened.warnings[0]
    assert (run.path / "episodes.jsonl.torn").read_bytes() == torn + b"\n"
    assert reopened.append(rec()) == 1
    assert [r["index"] for r in reopened.episodes()] == [0, 1]  # the next record stands on its own line
    reopened.set_label(0, "success", None)
    assert (run.path / "episodes.jsonl.torn").read_bytes() == torn + b"\n"  # kept, never dropped


def test_a_record_that_lost_only_its_newline_is_kept(run):
    with open(run.path / "episodes.jsonl", "a") as f:
        f.write(json.dumps(rec()))
    reopened = RunDir.open(run.path)
    assert reopened.append(rec()) == 1
    assert [r["index"] for r in reopened.episodes()] == [0, 1] and not (run.path / "episodes.jsonl.torn").exists()


def test_label_and_report_say_that_they_repaired_a_torn_line(run):
    run.append(rec())
    with open(run.path / "episodes.jsonl", "ab") as f:
        f.write(b'{"task": "but')
    label = subprocess.run([*CLI, "label", str(run.path), "0", "success"], capture_output=True, text=True)
    assert label.returncode == 0, label.stderr
    assert "torn last line" in label.stderr and "episodes.jsonl.torn" in label.stderr
    assert (run.path / "episodes.jsonl.torn").read_bytes() == b'{"task": "but\n'
    assert RunDir.open(run.path).episodes()[0]["label"] == "success"
    with open(run.path / "episodes.jsonl", "ab") as f:
        f.write(b'{"task": "butt')
    report = subprocess.run([*CLI, "report", str(run.path)], capture_output=True, text=True)
    assert report.returncode == 0 and "torn last line" in report.stderr, report.stderr
    assert (run.path / "episodes.jsonl.torn").read_bytes() == b'{"task": "but\n{"task": "butt\n'  # appended


def test_relabelling_never_loses_an_append_of_a_running_session(run, monkeypatch):
    run.append(rec())
    session = RunDir.open(run.path)  # another process's view of the run
    appended = threading.Thread(target=session.append, args=(rec(),))
    real_write_atomic = records.write_atomic

    def slow_rewrite(path, text):  # the session appends while the relabeller is between read and rename
        appended.start()
        time.sleep(0.3)
        real_write_atomic(path, text)

    monkeypatch.setattr(records, "write_atomic", slow_rewrite)
    run.set_label(0, "success", "ok")
    appended.join(timeout=5)
    assert [(r["index"], r["label"]) for r in run.episodes()] == [(0, "success"), (1, None)]


def test_two_sessions_resuming_one_run_never_write_the_same_index(run):
    first, second = RunDir.open(run.path), RunDir.open(run.path)
    # both computed "the next index is 0" before their episodes ended
    assert (first.append(rec(0)), second.append(rec(0))) == (0, 1)
    assert [r["index"] for r in run.episodes()] == [0, 1]


def test_run_ids_are_unique_within_one_second(tmp_path):
    meta = {"task": "button", "mode": "uad", "episodes": 1}
    made = {RunDir.create_new(tmp_path, "button-uad", meta, "x: 1\n").path for _ in range(20)}
    assert len(made) == 20 and all(p.name.endswith("-button-uad") for p in made)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT])
def test_a_full_disk_is_one_line_and_leaves_the_file_readable(run, monkeypatch, code):
    run.append(rec())
    real_write = os.write

    def fills_up(fd, data):  # a few bytes make it, then the disk is full
        if len(data) > 10:
            return real_write(fd, bytes(data[:10]))
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "write", fills_up)
    with pytest.raises(UserError, match=r"episodes.jsonl: disk full \(.*\): episode 1 is not recorded$"):
        run.append(rec())
    with pytest.raises(UserError, match=r"disk full .*episode 0 keeps its previous label$"):
        run.set_label(0, "success", None)
    monkeypatch.undo()
    assert [(r["index"], r["label"]) for r in run.episodes()] == [(0, None)]
    assert [p.name for p in run.path.iterdir() if p.name.endswith(".tmp")] == []


def test_a_full_disk_ends_the_run_in_one_line_saying_the_arm_is_stopped(run, monkeypatch):
    from app.commands.run import _record

    monkeypatch.setattr(os, "write", lambda fd, data: (_ for _ in ()).throw(OSError(errno.ENOSPC, "No space left")))
    with pytest.raises(UserError) as err:
        _record(run, rec(0), print)
    monkeypatch.undo()
    assert "disk full" in str(err.value) and "the arm is stopped" in str(err.value) and "\n" not in str(err.value)
    assert run.episodes() == []
