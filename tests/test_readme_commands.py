"""The README's doctor, bring-up and calibration commands, run on the mock exactly as printed.

They run in a copy of the repository (code and configs, a fresh tiny checkpoint), because the
calibration tools and `bringup` write into `configs/calibration/` by design; afterwards the
overlay they wrote must hold the mock scene's ground truth and a mock episode must run with it.
"""

import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from app.config import REPO_ROOT, load_config
from app.control.kinematics import Nova2Kinematics
from drivers.mock.scene import HOME, WRIST_TOOL_T_CAM, base_T_front_camera, camera_matrix

SECTIONS = {"Checking a machine (doctor)": 1, "Bring-up of a new arm (app/bringup.py)": 1,
            "Calibration (calibration/)": 8}  # fmt: skip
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


@pytest.fixture(scope="module")
def repo_copy(tmp_path_factory):
    from app.policy.tiny import make_tiny_policy

    copy = tmp_path_factory.mktemp("readme") / "nova-uad"
    shutil.copytree(REPO_ROOT, copy, ignore=shutil.ignore_patterns(".venv", ".git", "models", "runs", "__pycache__",
                                                                   "*.egg-info", ".*_cache"))  # fmt: skip
    for path in (copy / "configs" / "calibration").iterdir():
        if path.name != "README.md":
            path.unlink()  # start from an uncalibrated robot
    make_tiny_policy(copy / "models" / "tiny-pi05", load_config(copy / "configs" / "sim.yaml"))
    return copy


def test_readme_doctor_bringup_and_calibration_commands_run_on_the_mock_as_printed(repo_copy):
    for line in readme_commands():
        stdin = next((text for key, text in OPERATOR_INPUT.items() if f" {key} " in f"{line} "), None)
        proc = subprocess.run(argv(line), cwd=repo_copy, input=stdin, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, f"{line}\n{proc.stdout}\n{proc.stderr}"
        assert "Traceback" not in proc.stderr

    calibration = repo_copy / "configs" / "calibration"
    assert sorted(p.name for p in calibration.glob("nova2-sim*") if not p.name.endswith(".bak")) == [
        "nova2-sim-cameras.png", "nova2-sim.bringup.yaml", "nova2-sim.yaml"]  # fmt: skip
    assert yaml.safe_load((calibration / "nova2-sim.bringup.yaml").read_text())["passed"]
    cfg = load_config(repo_copy / "configs" / "sim.yaml", calibration_dir=calibration)
    assert {c.name: c.source for c in cfg.cameras} == {"front": "synthetic", "wrist": "synthetic"}
    for name in ("front", "wrist"):
        cal = cfg.camera_calibration[name]
        assert (cal.width, cal.height) == (224, 224) and cal.rms_px < 0.5
        assert np.allclose(cal.camera_matrix, camera_matrix(224, 224), atol=1.0), name  # 1 px
    wrist = cfg.camera_calibration["wrist"].extrinsics
    error = pin.log6(pin.SE3(pin.exp3(np.array(wrist.rotation_axis_angle_rad)), np.array(wrist.translation_m))
                     .actInv(WRIST_TOOL_T_CAM)).vector  # fmt: skip
    assert wrist.mount == "wrist" and np.linalg.norm(error[:3]) < 3e-3 and np.linalg.norm(error[3:]) < 0.01
    front = cfg.camera_calibration["front"].extrinsics
    truth = base_T_front_camera(Nova2Kinematics())
    assert front.mount == "world" and np.allclose(front.translation_m, truth.translation, atol=3e-3)  # 3 mm
    assert cfg.robot.tool_offset.translation_m == (0.0, 0.0, 0.16)
    assert np.allclose(cfg.robot.home_joints_rad, HOME, atol=1e-6)

    # The calibrated robot runs: bound cameras open, and the box holds the home pose.
    episode = subprocess.run(
        [sys.executable, "-m", "app.cli", "episode", "--mock", "--seconds", "3", "--sleeping-policy"],
        cwd=repo_copy,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert episode.returncode == 0, episode.stdout + episode.stderr
    assert "stop: time limit (at rest)" in episode.stdout
    assert not list(Path(repo_copy).glob("*.png"))  # nothing written into the current directory
