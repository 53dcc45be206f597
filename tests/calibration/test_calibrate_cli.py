"""Every calibration command on the mock, through the CLI, writing a temporary overlay.

The README's calibration lines run once as printed, in a subprocess (tests/readme.py); the other cases call
the CLI in-process."""

import os

import cv2
import numpy as np
import pinocchio as pin

from app.config import CONFIG_DIR, load_config
from app.control.kinematics import Nova2Kinematics
from drivers.mock.scene import HOME, camera_matrix
from tests.cli import run_cli
from tests.drivers.test_cameras import fake_tree
from tests.readme import CORNERS

SIM = str(CONFIG_DIR / "sim.yaml")


def calibrate(tmp_path, *args, stdin=""):
    return run_cli("calibrate", *args, "--config", SIM, "--calibration-dir", tmp_path, stdin=stdin)


def loaded(tmp_path):
    return load_config(SIM, calibration_dir=tmp_path)


def test_intrinsics_without_moving_the_arm_counts_distinct_views_at_the_configured_size(calibrated_copy):
    # The README's `calibrate intrinsics --mock --camera front` line (15 views by default), run once as printed.
    # On the mock a hand waves the board; before, the still board gave 10 counted views and 1 kept.
    intr = calibrated_copy.result("calibrate intrinsics --mock --camera front")
    assert intr.returncode == 0, intr.stderr
    assert "view 15/15" in intr.stdout and "over 15 views" in intr.stdout
    assert "captured at 640x480, camera front is configured at 224x224: intrinsics scaled" in intr.stdout
    cal = loaded(calibrated_copy.calibration_dir).camera_calibration["front"]
    assert (cal.width, cal.height) == (224, 224)
    assert np.allclose(cal.camera_matrix, camera_matrix(224, 224), atol=0.5) and cal.rms_px < 0.5


def test_hand_eye_without_intrinsics_is_refused_in_one_line(tmp_path):
    proc = calibrate(tmp_path, "hand-eye", "--mock", "--camera", "front")
    assert proc.returncode != 0 and "no intrinsics yet" in proc.stderr and "Traceback" not in proc.stderr


def corners_script(*corners):
    return "".join(f"q {' '.join(map(str, q))}\n" for q in corners) + "done\n"


def test_home_is_printed_and_confirmed_and_the_workspace_must_hold_it(tmp_path, calibrated_copy):
    declined = calibrate(tmp_path, "home", "--mock", stdin="n\n")
    assert declined.returncode != 0 and "not confirmed" in declined.stderr
    assert "current joints [0.0, 0.0, -1.5708, 0.0, 1.5708, 0.0] rad" in declined.stdout
    assert not (tmp_path / "nova2-sim.yaml").exists()
    # Confirmed ("y") and a box around home: the README's `calibrate home` and `calibrate workspace` lines, run once
    # as printed in the suite's calibrated copy with the corners tests/readme.py types.
    home = calibrated_copy.result("calibrate home")
    assert home.returncode == 0, home.stderr
    assert np.allclose(loaded(calibrated_copy.calibration_dir).robot.home_joints_rad, HOME, atol=1e-6)
    # Before, this box was written although it leaves the home pose out: the next episode faulted at once.
    outside = calibrate(
        tmp_path,
        "workspace",
        "--mock",
        stdin=corners_script(HOME + [0.5, 0.3, 0.4, 0, 0, 0], HOME + [-0.5, -0.1, -0.5, 0, 0, 0]),
    )
    assert outside.returncode != 0 and "does not contain the tool at the home pose" in outside.stderr
    a, b = CORNERS
    ws = calibrated_copy.result("calibrate workspace")
    assert ws.returncode == 0, ws.stderr
    calibrated = loaded(calibrated_copy.calibration_dir)
    kin = Nova2Kinematics(calibrated.robot.tool_offset)  # the copy's `calibrate tcp` line ran before this one
    pa, pb = kin.fk(a).translation, kin.fk(b).translation
    box = np.array(calibrated.safety.workspace_box_m)
    assert np.allclose(box[0], np.minimum(pa, pb) + 0.02, atol=1e-4)
    assert np.allclose(box[1], np.maximum(pa, pb) - 0.02, atol=1e-4)


def test_tcp_from_spec_and_from_a_pivot(tmp_path):
    spec = calibrate(tmp_path, "tcp", "--offset", "0", "0", "0.15")
    assert spec.returncode == 0, spec.stderr
    assert "tool offset [0.0, 0.0, 0.15] m" in spec.stdout
    assert loaded(tmp_path).robot.tool_offset.translation_m == (0.0, 0.0, 0.15)
    metres_as_mm = calibrate(tmp_path, "tcp", "--offset", "0", "0", "5")  # before: accepted, a 5 m tool
    assert metres_as_mm.returncode != 0 and "beyond 0.5 m" in metres_as_mm.stderr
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


def test_camera_roles_bind_to_stable_paths_that_deliver(tmp_path, monkeypatch):
    sysfs, by_id, dev = fake_tree(tmp_path / "tree")
    for node in dev.iterdir():  # each fake node a short video, so that it opens and delivers like a camera
        write_video(node)
    tree = ["--sysfs-root", str(sysfs), "--by-id-root", str(by_id)]
    monkeypatch.chdir(tmp_path / "tree")
    proc = calibrate(tmp_path, "cameras", *tree, "--bind", "front=0", "--bind", "wrist=1")
    assert proc.returncode == 0, proc.stderr
    assert "RealSense D455" in proc.stdout
    cameras = {c.name: c.source for c in loaded(tmp_path).cameras}
    assert os.path.basename(cameras["front"]) == "usb-Intel_R__RealSense_TM__Depth_Camera_455_AB12-video-index0"
    assert os.path.basename(cameras["wrist"]) == "usb-Intel_R__RealSense_TM__Depth_Camera_405_CD34-video-index0"
    assert (tmp_path / "nova2-sim-cameras.png").exists() and not list((tmp_path / "tree").glob("*.png"))
    bad = calibrate(tmp_path, "cameras", *tree, "--bind", "top=0")
    assert bad.returncode != 0 and "no camera named 'top'" in bad.stderr
    dead = calibrate(tmp_path, "cameras", *tree, "--bind", "front=/dev/nonexistent-camera")
    assert dead.returncode != 0 and "delivers no frame" in dead.stderr and len(dead.stderr.splitlines()) == 1


def test_the_mock_cameras_are_listed_and_bind_as_the_sim_needs(tmp_path):
    # Before: "no V4L2 colour cameras found", then --bind front=0 wrote source '0' and every episode failed.
    proc = calibrate(tmp_path, "cameras", "--mock", "--bind", "front=0", "--bind", "wrist=1")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("[0] synthetic  (nova-uad mock camera 0") and "[1] synthetic" in proc.stdout
    assert {c.name: c.source for c in loaded(tmp_path).cameras} == {"front": "synthetic", "wrist": "synthetic"}
    missing = calibrate(tmp_path, "cameras", "--mock", "--bind", "front=2")
    assert missing.returncode != 0 and "no camera [2] in the listing" in missing.stderr


def write_video(path, frames=3):
    writer = cv2.VideoWriter(str(path) + ".avi", cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    for i in range(frames):
        writer.write(np.full((48, 64, 3), 60 * i, np.uint8))
    writer.release()
    os.replace(str(path) + ".avi", path)
