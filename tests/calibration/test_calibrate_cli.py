"""Every calibration command on the mock, through the CLI, writing a temporary overlay."""

import os
import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest

from app.config import CONFIG_DIR, load_config
from app.control.kinematics import Nova2Kinematics
from drivers.mock.scene import HOME, base_T_front_camera
from tests.drivers.test_cameras import fake_tree

CLI = [sys.executable, "-m", "app.cli", "calibrate"]
SIM = str(CONFIG_DIR / "sim.yaml")


def calibrate(tmp_path, *args, stdin=None, timeout=240):
    proc = subprocess.run([*CLI, *args, "--config", SIM, "--calibration-dir", str(tmp_path)], input=stdin,
                          capture_output=True, text=True, timeout=timeout)  # fmt: skip
    return proc


def loaded(tmp_path):
    return load_config(SIM, calibration_dir=tmp_path)


def test_intrinsics_then_hand_eye_on_the_mock_recover_the_scene(tmp_path):
    intr = calibrate(tmp_path, "intrinsics", "--mock", "--camera", "front", "--move-arm", "--views", "8")
    assert intr.returncode == 0, intr.stderr
    cal = loaded(tmp_path).camera_calibration["front"]
    assert cal.camera_matrix[0][0] == pytest.approx(0.9 * 640, rel=0.01) and cal.rms_px < 0.5
    he = calibrate(tmp_path, "hand-eye", "--mock", "--camera", "front", "--poses", "6")
    assert he.returncode == 0, he.stderr
    ext = loaded(tmp_path).camera_calibration["front"].extrinsics
    truth = base_T_front_camera(Nova2Kinematics())
    assert ext.mount == "world"
    assert np.allclose(ext.translation_m, truth.translation, atol=3e-3)  # 3 mm
    assert np.linalg.norm(pin.log3(pin.exp3(np.array(ext.rotation_axis_angle_rad)).T @ truth.rotation)) < 0.01
    assert len(list(tmp_path.glob("nova2-sim.*.yaml.bak"))) == 1  # the intrinsics-only file was kept


def test_hand_eye_without_intrinsics_is_refused_in_one_line(tmp_path):
    proc = calibrate(tmp_path, "hand-eye", "--mock", "--camera", "front")
    assert proc.returncode != 0 and "no intrinsics yet" in proc.stderr and "Traceback" not in proc.stderr


def test_home_and_workspace_by_hand_guiding(tmp_path):
    home = calibrate(tmp_path, "home", "--mock")
    assert home.returncode == 0, home.stderr
    assert np.allclose(loaded(tmp_path).robot.home_joints_rad, HOME, atol=1e-6)
    a = HOME + [0.5, 0.3, 0.4, 0, 0, 0]
    b = HOME + [-0.5, -0.1, -0.5, 0, 0, 0]
    script = f"q {' '.join(map(str, a))}\nq {' '.join(map(str, b))}\ndone\n"
    ws = calibrate(tmp_path, "workspace", "--mock", stdin=script)
    assert ws.returncode == 0, ws.stderr
    kin = Nova2Kinematics()
    pa, pb = kin.fk(a).translation, kin.fk(b).translation
    box = np.array(loaded(tmp_path).safety.workspace_box_m)
    assert np.allclose(box[0], np.minimum(pa, pb) + 0.02, atol=1e-4)
    assert np.allclose(box[1], np.maximum(pa, pb) - 0.02, atol=1e-4)


def test_tcp_from_spec_and_from_a_pivot(tmp_path):
    spec = calibrate(tmp_path, "tcp", "--offset", "0", "0", "0.15")
    assert spec.returncode == 0, spec.stderr
    assert loaded(tmp_path).robot.tool_offset.translation_m == (0.0, 0.0, 0.15)
    kin = Nova2Kinematics()
    tip = np.array([0.0, 0.0, 0.12])
    point = kin.fk(HOME).act(tip)
    lines = []
    for rot in ([0.2, 0, 0], [-0.2, 0.1, 0], [0, 0.25, 0.3], [0.1, -0.2, -0.3]):
        r = pin.exp3(np.array(rot)) @ kin.fk(HOME).rotation
        q = kin.ik(pin.SE3(r, point - r @ tip), HOME)
        lines.append("q " + " ".join(map(str, q)))
    pv = calibrate(tmp_path, "tcp", "--mock", "--pivot", stdin="\n".join(lines) + "\ndone\n")
    assert pv.returncode == 0, pv.stderr
    assert np.allclose(loaded(tmp_path).robot.tool_offset.translation_m, tip, atol=2e-4)


def test_camera_roles_bind_to_stable_paths(tmp_path):
    sysfs, by_id, _ = fake_tree(tmp_path / "tree")
    proc = calibrate(tmp_path, "cameras", "--sysfs-root", str(sysfs), "--by-id-root", str(by_id), "--bind", "front=0",
                     "--bind", "wrist=1", "--sheet", str(tmp_path / "sheet.png"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "RealSense D455" in proc.stdout
    cameras = {c.name: c.source for c in loaded(tmp_path).cameras}
    assert os.path.basename(cameras["front"]) == "usb-Intel_R__RealSense_TM__Depth_Camera_455_AB12-video-index0"
    assert os.path.basename(cameras["wrist"]) == "usb-Intel_R__RealSense_TM__Depth_Camera_405_CD34-video-index0"
    bad = calibrate(tmp_path, "cameras", "--sysfs-root", str(sysfs), "--by-id-root", str(by_id), "--bind", "top=0")
    assert bad.returncode != 0 and "no camera named 'top'" in bad.stderr
