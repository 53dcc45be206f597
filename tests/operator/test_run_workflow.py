"""The operator workflow end to end on the mock: a scripted operator, resume after a kill, bad input."""

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from app.config import CONFIG_DIR
from app.logging.records import RunDir
from app.runtime import episode as episode_module
from drivers.mock.controller import MockSettings
from drivers.mock.process import MockProcess
from tests.cli import run_cli
from tests.headroom import TIMING_HEADROOM_ARGS

CLI = [sys.executable, "-m", "app.cli"]
RUN = ["run", "--task", "button", "--mock", "--sleeping-policy", "--config", str(CONFIG_DIR / "sim.yaml"),
       *TIMING_HEADROOM_ARGS]
BASE = [*CLI, *RUN]


SIM_CAMERAS = (
    "[{name: front, source: synthetic, width: 224, height: 224, fps: 30}, "
    "{name: wrist, source: synthetic, width: 224, height: 224, fps: 30}]"
)


def last_line(text):
    return text.strip().splitlines()[-1]


def test_scripted_operator_runs_two_labelled_episodes(tmp_path, monkeypatch):
    # reset Enter, label s + note, reset Enter, label f + empty note
    script = "\ns\nlooked good\n\nf\n\n"
    # The first episode of a process is its warm-up: this run's first is, as in a fresh `nova-uad run`.
    monkeypatch.setattr(episode_module, "_FIRST_EPISODE_OF_PROCESS", [True])
    proc = run_cli(*RUN, "--episodes", "2", "--time-limit-s", "2", "--runs-dir", tmp_path, stdin=script)
    assert proc.returncode == 0, proc.stderr
    run_dir = Path(last_line(proc.stdout).removeprefix("run directory: "))
    assert run_dir.parent == tmp_path
    records = RunDir.open(run_dir).episodes()
    assert [(r["index"], r["label"], r["note"]) for r in records] == [(0, "success", "looked good"), (1, "failure", "")]
    for r in records:
        assert r["task"] == "button" and r["mode"] == "uad" and r["stop_reason"] == "time limit"
        assert Path(r["recording"]).exists() and r["chunks"] >= 1 and r["aal_ms"] > 0
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["code_version"] and meta["episodes"] == 2 and (run_dir / "config.yaml").exists()
    assert records[0]["warmup"] is True and records[1]["warmup"] is False


def test_operator_can_end_an_episode_and_discards_do_not_count(tmp_path):
    script = "\ne\nd\n\n\ns\n\n"  # end the first early, discard it; the second runs to its limit
    proc = run_cli(*RUN, "--episodes", "1", "--time-limit-s", "3", "--runs-dir", tmp_path, stdin=script)
    assert proc.returncode == 0, proc.stderr
    records = RunDir.open(last_line(proc.stdout).removeprefix("run directory: ")).episodes()
    assert [r["label"] for r in records] == ["discard", "success"]
    assert records[0]["stop_reason"] == "operator ended the episode" and records[0]["duration_s"] < 2.5


def test_killed_run_resumes_without_losing_or_duplicating(tmp_path):
    cmd = [*BASE, "--episodes", "3", "--time-limit-s", "2", "--runs-dir", str(tmp_path), "--non-interactive"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 180
    run_dir = None
    while time.monotonic() < deadline:  # wait until one episode is recorded, then kill mid-episode
        dirs = list(tmp_path.glob("*-button-uad"))
        if dirs and (dirs[0] / "episodes.jsonl").exists() and (dirs[0] / "episodes.jsonl").read_text().count("\n") >= 1:
            run_dir = dirs[0]
            break
        time.sleep(0.1)
    assert run_dir is not None
    time.sleep(0.8)
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)
    before = RunDir.open(run_dir).episodes()
    assert 1 <= len(before) <= 2
    resumed = run_cli("run", "--resume", run_dir, "--non-interactive", "--sleeping-policy", "--time-limit-s", "2")
    assert resumed.returncode == 0, resumed.stderr
    after = RunDir.open(run_dir).episodes()
    assert [r["index"] for r in after] == [0, 1, 2]
    assert [r["episode_id"] for r in after[: len(before)]] == [r["episode_id"] for r in before]
    assert last_line(resumed.stdout) == f"run directory: {run_dir}"


def test_label_command_sets_and_refuses(tmp_path):
    run = RunDir.create(tmp_path, "r1", {"task": "button", "mode": "uad", "episodes": 1}, "x: 1\n")
    run.append({"task": "button", "index": 0, "mode": "uad", "label": None, "aal_ms": 1.0, "dbl_ms": 2.0,
                "warmup": False, "stop_reason": "time limit", "note": "", "episode_id": "3fa2c0de91b4"})  # fmt: skip
    ok = subprocess.run([*CLI, "label", str(run.path), "0", "success", "--note", "ok"], capture_output=True, text=True)
    assert ok.returncode == 0 and run.episodes()[0]["label"] == "success" and run.episodes()[0]["note"] == "ok"
    by_id = subprocess.run([*CLI, "label", str(run.path), "3fa2c0de91b4", "failure"], capture_output=True, text=True)
    assert by_id.returncode == 0, by_id.stderr  # the id the files are named by (episode-<id>.json)
    assert run.episodes()[0]["label"] == "failure" and by_id.stdout.startswith("episode 0 of")
    missing = subprocess.run([*CLI, "label", str(run.path), "7", "failure"], capture_output=True, text=True)
    assert missing.returncode != 0 and missing.stderr.startswith("error: ") and "no episode 7" in missing.stderr
    not_run = subprocess.run([*CLI, "label", str(tmp_path), "0", "failure"], capture_output=True, text=True)
    assert not_run.returncode != 0 and "not a run directory" in not_run.stderr and "Traceback" not in not_run.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "--task", "juggling", "--mock"], "unknown task 'juggling'"),
        (["run", "--mock"], "run needs --task"),
        (["report", "/nonexistent/run"], "not a run directory"),
        (["run", "--resume", "/nonexistent/run"], "not a run directory"),
    ],
)
def test_bad_input_gives_one_line(args, message):
    proc = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_unverified_instruction_is_confirmed_after_the_cheap_preflight_checks(tmp_path):
    real = ["run", "--task", "button", "--runs-dir", str(tmp_path), "--config", str(CONFIG_DIR / "real.yaml")]
    proc = run_cli(*real, "--non-interactive")
    assert proc.returncode != 0 and "safety.require_calibration" in proc.stderr  # no tool offset or box yet
    real += ["--set", "safety.require_calibration=false", "--set", "robot.address=127.0.0.1"]  # the instruction's turn
    proc = run_cli(*real, "--non-interactive")
    assert proc.returncode != 0 and "unverified" in proc.stderr
    # real.yaml pointed at a mock on loopback, with the sim's cameras and gripper, to reach the question.
    with MockProcess(MockSettings()) as mock:
        sim_parts = ["--set", "robot.address=127.0.0.1", "--set", f"robot.dashboard_port={mock.dashboard_port}",
                     "--set", f"robot.feedback_port={mock.feedback_port}", "--set", f"cameras={SIM_CAMERAS}",
                     "--set", "gripper.can_interface=virtual", "--set", "gripper.can_channel=nova-uad-gripper",
                     "--set", "safety.feedback_stale_s=0.2", "--set", "safety.camera_stale_s=2.0"]  # fmt: skip
        refused = run_cli(*real, *sim_parts, "--sleeping-policy", stdin="no\n")
    assert refused.returncode != 0 and "not confirmed" in refused.stderr, refused.stderr
    out = refused.stdout
    assert "WARNING: no passed bring-up record" in out and "nova2-lab" in out
    assert out.index("pre-flight: camera wrist delivering") < out.index("is not verified against")
    assert "policy loaded" not in out and not list(tmp_path.iterdir())  # nothing loaded, no run written


def test_a_run_from_a_config_with_relative_paths_resumes_from_any_directory(tmp_path, tiny_dir):
    lab, here, elsewhere = tmp_path / "lab", tmp_path / "here", tmp_path / "elsewhere"
    for d in (lab, here, elsewhere):
        d.mkdir()
    shutil.copytree(tiny_dir, lab / "tiny")
    (lab / "my.yaml").write_text(f"extends: {CONFIG_DIR / 'sim.yaml'}\n"
                                 "policy: {checkpoint_dir: tiny, tokenizer_dir: tiny/tokenizer}\n")  # fmt: skip
    first = run_cli("run", "--task", "button", "--mock", "--config", "../lab/my.yaml", "--episodes", "1",
                    "--time-limit-s", "2", "--non-interactive", *TIMING_HEADROOM_ARGS, cwd=here)  # fmt: skip
    assert first.returncode == 0, first.stdout + first.stderr
    assert f"policy loaded from {lab / 'tiny'}" in first.stdout
    run_dir = Path(last_line(first.stdout).removeprefix("run directory: "))
    assert run_dir.parent == here / "runs"  # runs/ of the current directory
    written = yaml.safe_load((run_dir / "config.yaml").read_text())["policy"]
    assert (written["checkpoint_dir"], written["tokenizer_dir"]) == (str(lab / "tiny"), str(lab / "tiny" / "tokenizer"))
    resumed = run_cli("run", "--resume", run_dir, "--episodes", "2", "--time-limit-s", "2", "--non-interactive",
                      cwd=elsewhere)  # fmt: skip
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert [r["index"] for r in RunDir.open(run_dir).episodes()] == [0, 1]
    assert not list(elsewhere.iterdir())  # nothing written where it was resumed from
