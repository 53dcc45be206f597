"""The README's doctor, bring-up and calibration command lines, run once per test session exactly as printed.

They run in a copy of the repository (code and configs, a fresh tiny checkpoint), because the calibration
tools and `bringup` write into `configs/calibration/` by design; the copy's `configs/sim.yaml` takes the timing
headroom of tests/headroom.py. The copy they leave is the one calibrated
sim robot of the suite: `test_readme_commands` checks it against the mock scene's ground truth, and the
tests of bring-up and calibration read their commands' results from it instead of running them again.
"""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from app.config import REPO_ROOT, load_config
from drivers.mock.scene import HOME
from tests.headroom import with_headroom

SECTIONS = {"Checking a machine (doctor)": 1, "Bring-up of a new arm (app/commands/bringup.py)": 1,
            "Calibration (calibration/)": 8}  # fmt: skip
# The wrist camera's two lines run beside the others (each line has its own simulator; the overlay's writers take
# turns), which takes the chain from about 180 s to 105; the tool offset, home and the workspace box (which must hold
# home with the tool offset) follow both, as in the README, and the hand-eye lines see the README's tool.
BESIDE = ("calibrate intrinsics --mock --camera wrist", "calibrate hand-eye --mock --camera wrist")
AFTER_BOTH = ("calibrate tcp", "calibrate home", "calibrate workspace")
# What the operator types: the home pose confirmed; on the mock, workspace corners placed around home.
CORNERS = (HOME + [0.5, -0.3, 0.5, 0, 0, 0], HOME + [-0.5, 0.4, -0.5, 0, 0, 0])
OPERATOR_INPUT = {
    "calibrate home": "y\n",
    "calibrate workspace": "".join(f"q {' '.join(map(str, q))}\n" for q in CORNERS) + "done\n",
}


def readme_commands() -> list[str]:
    """Each `nova-uad ... --mock` line of the sections' sh blocks, as printed (comment and all)."""
    text = (REPO_ROOT / "README.md").read_text()
    commands = []
    for title, expected in SECTIONS.items():
        section = text.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]
        lines = [line for block in re.findall(r"```sh\n(.*?)```", section, re.DOTALL) for line in block.splitlines()]
        found = [line for line in lines if re.match(r"(\.venv/bin/)?nova-uad ", line) and "--mock" in line]
        assert len(found) == expected, f"README section {title!r}: expected {expected} mock commands, got {found}"
        commands += found
    return commands


def argv(line: str) -> list[str]:
    words = shlex.split(line, comments=True)
    assert words[0] in ("nova-uad", ".venv/bin/nova-uad")
    return [sys.executable, "-m", "app.cli", *words[1:]]


@dataclass
class CalibratedCopy:
    """The repository copy after the README's lines, and each line's finished process."""

    root: Path
    results: dict[str, subprocess.CompletedProcess]

    @property
    def calibration_dir(self) -> Path:
        return self.root / "configs" / "calibration"

    def result(self, command: str) -> subprocess.CompletedProcess:
        """The one README line that starts with ``nova-uad <command>``."""
        (line,) = [line for line in self.results if re.match(rf"(\.venv/bin/)?nova-uad {command}( |$)", line)]
        return self.results[line]


def run_readme_chain(base: Path) -> CalibratedCopy:
    from app.policy.tiny import make_tiny_policy

    copy = base / "nova-uad"
    shutil.copytree(REPO_ROOT, copy, ignore=shutil.ignore_patterns(".venv", ".git", "models", "runs", "__pycache__",
                                                                   "*.egg-info", ".*_cache"))  # fmt: skip
    for path in (copy / "configs" / "calibration").iterdir():
        if path.name != "README.md":
            path.unlink()  # start from an uncalibrated robot
    with_headroom(copy / "configs" / "sim.yaml")  # these lines check calibration, not timing
    make_tiny_policy(copy / "models" / "tiny-pi05", load_config(copy / "configs" / "sim.yaml"))
    lines = readme_commands()
    beside = [line for line in lines if _runs_one_of(line, BESIDE)]
    last = [line for line in lines if _runs_one_of(line, AFTER_BOTH)]
    first = [line for line in lines if line not in beside and line not in last]
    with ThreadPoolExecutor(1) as lane:
        beside_done = lane.submit(lambda: {line: run_line(line, copy) for line in beside})
        results = {line: run_line(line, copy) for line in first}
        results |= beside_done.result()
    results |= {line: run_line(line, copy) for line in last}
    return CalibratedCopy(copy, {line: results[line] for line in lines})


def _runs_one_of(line: str, commands) -> bool:
    """Whether the README line runs one of ``commands`` (whole words: a command and its options)."""
    return any(f" {command} " in f"{line} " for command in commands)


def run_line(line: str, cwd: Path) -> subprocess.CompletedProcess:
    stdin = next((text for key, text in OPERATOR_INPUT.items() if _runs_one_of(line, (key,))), None)
    return subprocess.run(argv(line), cwd=cwd, input=stdin, capture_output=True, text=True, timeout=300)
