"""Every CLI number is range-checked, --resume keeps the run's settings, cheap errors come first."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from app.config import CONFIG_DIR
from app.logging.records import RunDir
from tests.cli import run_cli
from tests.headroom import TIMING_HEADROOM_ARGS

CLI = [sys.executable, "-m", "app.cli"]
SIM = str(CONFIG_DIR / "sim.yaml")


@pytest.mark.parametrize(
    "args, option",
    [
        (["run", "--task", "button", "--mock", "--time-limit-s", "-1"], "--time-limit-s"),
        (["run", "--task", "button", "--mock", "--time-limit-s", "nan"], "--time-limit-s"),
        (["run", "--task", "button", "--mock", "--episodes", "0"], "--episodes"),
        (["episode", "--mock", "--seconds", "0"], "--seconds"),
        (["calibrate", "intrinsics", "--mock", "--camera", "front", "--seconds", "-5"], "--seconds"),
        (["calibrate", "intrinsics", "--mock", "--camera", "front", "--views", "0"], "--views"),
        (["calibrate", "workspace", "--mock", "--margin-m", "-0.1"], "--margin-m"),
        (["doctor", "--timeout-s", "0"], "--timeout-s"),
        (["tune-u", "--trials", "0"], "--trials"),
        (["bench", "control", "--ticks", "-3"], "--ticks"),
    ],
)
def test_out_of_range_numbers_are_refused_before_anything_runs(args, option):
    proc = subprocess.run([*CLI, *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    last = proc.stderr.strip().splitlines()[-1]
    assert f"argument {option}:" in last and "allowed" in last and "Traceback" not in proc.stderr


def test_config_and_task_errors_come_before_torch_and_lerobot_are_imported(tmp_path):
    probe = (
        "import sys\n"
        "from app.cli import main\n"
        f"codes = [main(['run', '--task', 'button', '--mock', '--config', {SIM!r}, '--set', 'uad.num_steps=-3']),\n"
        "         main(['run', '--task', 'juggling', '--mock'])]\n"
        "print(codes, 'torch' in sys.modules, 'lerobot' in sys.modules)\n"
    )
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert proc.stdout.strip() == "[2, 2] False False", proc.stdout + proc.stderr
    assert "uad.num_steps" in proc.stderr and "unknown task 'juggling'" in proc.stderr


def test_piped_progress_then_resume_takes_episodes_in_all_and_refuses_contradictions(tmp_path):
    run = run_cli("run", "--task", "button", "--mock", "--sleeping-policy", "--config", SIM, "--episodes", "1",
                  "--time-limit-s", "3", "--runs-dir", tmp_path, "--non-interactive",
                  *TIMING_HEADROOM_ARGS)  # fmt: skip
    assert run.returncode == 0, run.stderr
    # Piped (not a terminal): progress lines instead of a silent episode.
    assert re.search(r"^episode 0 +\d+\.\d s  chunks \d+  AAL", run.stdout, re.MULTILINE), run.stdout
    run_dir = Path(run.stdout.strip().splitlines()[-1].removeprefix("run directory: "))
    assert json.loads((run_dir / "run.json").read_text())["episodes"] == 1

    done = subprocess.run([*CLI, "run", "--resume", str(run_dir), "--episodes", "1", "--non-interactive"],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 0 and "1 of 1 episodes finished; nothing to do" in done.stdout, done.stderr
    for flag, value in (("--mode", "vanilla"), ("--task", "stack"), ("--set", "uad.num_steps=5")):
        refused = subprocess.run([*CLI, "run", "--resume", str(run_dir), flag, value], capture_output=True,
                                 text=True, timeout=60)  # fmt: skip
        assert refused.returncode == 2 and f"refusing {flag}" in refused.stderr, refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1
    assert len(RunDir.open(run_dir).episodes()) == 1


def test_tasks_lists_the_good_files_and_names_each_broken_one_with_line_and_column(tmp_path):
    good = (Path(__file__).resolve().parents[2] / "tasks" / "button.yaml").read_text()
    (tmp_path / "button.yaml").write_text(good)
    (tmp_path / "colour.yaml").write_text(good + "colour: red\n")
    (tmp_path / "syntax.yaml").write_text("instruction: [press the button\nreset: x\n")
    proc = subprocess.run([*CLI, "tasks", "--tasks-dir", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stdout.startswith("button ") and "press the button" in proc.stdout
    errors = proc.stderr.strip().splitlines()
    assert errors[0] == f"error: {tmp_path / 'colour.yaml'}:7:1: colour: unknown key; allowed: " + ", ".join(
        sorted(
            [
                "instruction",
                "instruction_verified",
                "time_limit_s",
                "home_joints_rad",
                "reset",
                "success",
                "checkpoint_dir",
                "tokenizer_dir",
                "overrides",
                "description",
            ]
        )  # fmt: skip
    )
    assert re.match(rf"error: {re.escape(str(tmp_path / 'syntax.yaml'))}:2:\d+: YAML syntax error", errors[1])
