"""The README's doctor, bring-up and calibration commands, run on the mock exactly as printed (tests/readme.py
runs them once per session, in a copy of the repository); afterwards the overlay they wrote must hold the mock
scene's ground truth and a mock episode must run with it.
"""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import yaml

from app.config import load_config
from app.control.kinematics import Nova2Kinematics
from drivers.mock.scene import HOME, WRIST_TOOL_T_CAM, base_T_front_camera, camera_matrix
from tests.readme import readme_commands


def test_readme_doctor_bringup_and_calibration_commands_run_on_the_mock_as_printed(calibrated_copy):
    repo_copy = calibrated_copy.root
    assert list(calibrated_copy.results) == readme_commands()
    for line, proc in calibrated_copy.results.items():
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
