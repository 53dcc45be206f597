"""Calibration recovers known ground truth from synthetic board images, and fails cleanly."""

import cv2
import numpy as np
import pinocchio as pin
import pytest

from app.config import CONFIG_DIR, ConfigError, load_config
from app.control.kinematics import Nova2Kinematics
from calibration.board import Board, board_pose, detect, render
from calibration.handeye import eye_in_hand, eye_to_hand, viewing_poses
from calibration.intrinsics import CalibrationError, calibrate_intrinsics
from calibration.overlay import write_overlay
from calibration.tcp import pivot, workspace_box

BOARD = Board()
W, H = 640, 480
K = np.array([[520.0, 0, 322.0], [0, 518.0, 236.0], [0, 0, 1]])
DIST = np.zeros(5)
HOME = np.array([0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, 0.0])


def view(rx, ry, rz, x, y, z):
    return pin.SE3(pin.exp3(np.array([rx, ry, rz])), np.array([x, y, z]))


def board_views(n=14, seed=0):
    rng = np.random.default_rng(seed)
    centre = np.array([-4 * BOARD.square_m, -2.5 * BOARD.square_m, 0])  # so the board is centred on the axis
    out = []
    for _ in range(n):
        pose = view(*rng.uniform(-0.45, 0.45, 3), *rng.uniform([-0.05, -0.04, 0.45], [0.05, 0.04, 0.7]))
        out.append(pose * pin.SE3(np.eye(3), centre))
    return out


def test_intrinsics_recover_the_camera_model():
    frames = [render(BOARD, K, DIST, pose, W, H) for pose in board_views()]
    result = calibrate_intrinsics(BOARD, frames)
    assert result.camera_matrix[0, 0] == pytest.approx(520.0, rel=0.01)  # tolerance: 1% focal length
    assert result.camera_matrix[1, 1] == pytest.approx(518.0, rel=0.01)
    assert result.camera_matrix[0, 2] == pytest.approx(322.0, abs=3.0)  # 3 px principal point
    assert result.camera_matrix[1, 2] == pytest.approx(236.0, abs=3.0)
    assert result.rms_px < 0.5 and len(result.per_view_px) == result.used


def test_blurred_duplicate_and_too_few_views_are_refused():
    poses = board_views(6)
    frames = [render(BOARD, K, DIST, p, W, H) for p in poses]
    blurred = [cv2.GaussianBlur(f, (0, 0), 6) for f in frames[:2]]
    with pytest.raises(CalibrationError, match=r"only \d usable views .*duplicate"):
        calibrate_intrinsics(BOARD, frames + [frames[0]] * 3 + blurred)
    with pytest.raises(CalibrationError, match="no frames"):
        calibrate_intrinsics(BOARD, [])


def camera_views(kin, poses, tool_T_cam=None, base_T_cam=None, base_T_board=None, tool_T_board=None):
    """(tool poses, board poses in the camera measured from rendered images)."""
    tools, boards = [], []
    for q in poses:
        base_T_tool = kin.fk(q)
        if tool_T_cam is not None:
            cam_T_board = (base_T_tool * tool_T_cam).inverse() * base_T_board
        else:
            cam_T_board = base_T_cam.inverse() * base_T_tool * tool_T_board
        corners = detect(BOARD, render(BOARD, K, DIST, cam_T_board, W, H))
        if corners is None:
            continue
        tools.append(base_T_tool)
        boards.append(board_pose(BOARD, corners, K, DIST))
    return tools, boards


def test_eye_in_hand_recovers_the_wrist_camera_mount():
    kin = Nova2Kinematics()
    tool_T_cam = view(0.05, -0.03, 0.02, 0.0, 0.06, 0.04)  # ground truth
    base_T_tool_home = kin.fk(HOME)
    base_T_board = base_T_tool_home * tool_T_cam * view(0, 0, 0, -0.1, -0.06, 0.5)  # 0.5 m in front of the camera
    poses = viewing_poses(kin, HOME, [0.0, 0.0, 0.54], [-0.7, -0.7, 0.0], [0.7, 0.7, 1.0], 15, seed=1)
    tools, boards = camera_views(kin, poses, tool_T_cam=tool_T_cam, base_T_board=base_T_board)
    result = eye_in_hand(tools, boards)
    err = pin.log6(result.transform.actInv(tool_T_cam)).vector
    assert np.linalg.norm(err[:3]) < 2e-3 and np.linalg.norm(err[3:]) < 5e-3  # 2 mm, 5 mrad
    assert result.position_residual_m < 2e-3 and result.mount == "wrist"


def test_eye_to_hand_recovers_the_front_camera_pose():
    kin = Nova2Kinematics()
    tool_T_board = view(0, 0, 0, -0.1, -0.06, 0.05)
    base_T_tool_home = kin.fk(HOME)
    camera_target = base_T_tool_home * tool_T_board
    look = pin.SE3(pin.exp3(np.array([np.pi, 0, 0])), np.zeros(3))
    base_T_cam = camera_target * pin.SE3(np.eye(3), np.array([0.1, 0.06, 0.6])) * look  # ground truth
    poses = viewing_poses(kin, HOME, [0.0, 0.0, 0.0], [-0.7, -0.7, 0.0], [0.7, 0.7, 1.0], 20, seed=2)
    tools, boards = camera_views(kin, poses, base_T_cam=base_T_cam, tool_T_board=tool_T_board)
    result = eye_to_hand(tools[:15], boards[:15])
    err = pin.log6(result.transform.actInv(base_T_cam)).vector
    assert np.linalg.norm(err[:3]) < 3e-3 and np.linalg.norm(err[3:]) < 5e-3
    assert result.mount == "world"


def test_degenerate_hand_eye_sets_are_refused():
    kin = Nova2Kinematics()
    same = [kin.fk(HOME)] * 6
    with pytest.raises(CalibrationError, match="degenerate"):
        eye_in_hand(same, same)
    with pytest.raises(CalibrationError, match="only 2 poses"):
        eye_in_hand(same[:2], same[:2])


def test_pivot_recovers_the_tool_tip_and_workspace_box():
    tip = np.array([0.01, -0.005, 0.16])
    point = np.array([0.35, 0.05, 0.1])
    poses = []
    for rot in ([0.3, 0, 0], [-0.3, 0.1, 0], [0, 0.35, 0.2], [0.1, -0.3, -0.4], [0.2, 0.2, 1.0]):
        r = pin.exp3(np.array(rot)) @ pin.exp3(np.array([np.pi, 0, 0]))
        poses.append(pin.SE3(r, point - r @ tip))
    found_tip, found_point, residual = pivot(poses)
    assert np.allclose(found_tip, tip, atol=1e-9) and np.allclose(found_point, point, atol=1e-9) and residual < 1e-9
    with pytest.raises(CalibrationError, match="too alike"):
        pivot([poses[0]] * 4)
    box = workspace_box([np.array([0.2, -0.3, 0.05]), np.array([0.6, 0.3, 0.5])], margin_m=0.02)
    assert np.allclose(box, [[0.22, -0.28, 0.07], [0.58, 0.28, 0.48]])
    with pytest.raises(CalibrationError, match="under 5 cm"):
        workspace_box([np.zeros(3), np.full(3, 0.06)], 0.02)


def test_overlay_is_written_validated_and_previous_kept(tmp_path):
    sim = CONFIG_DIR / "sim.yaml"
    write_overlay(sim, "nova2-sim", {"robot": {"home_joints_rad": [0.1, 0, -1.5, 0, 1.5, 0]}}, "home", {},
                  calibration_dir=tmp_path)  # fmt: skip
    cal = {"camera_calibration": {"front": {"camera_matrix": K.tolist(), "distortion": [0.0] * 5, "width": W,
                                            "height": H, "rms_px": 0.2}}}  # fmt: skip
    path = write_overlay(sim, "nova2-sim", cal, "intrinsics", {"rms_px": 0.2}, calibration_dir=tmp_path)
    cfg = load_config(sim, calibration_dir=tmp_path)
    assert cfg.robot.home_joints_rad[0] == 0.1 and cfg.camera_calibration["front"].camera_matrix[0][0] == 520.0
    assert len(list(tmp_path.glob("nova2-sim.*.yaml.bak"))) == 1
    text = path.read_text()
    assert "calibration:" in text and "intrinsics:" in text and "home:" in text


@pytest.mark.parametrize(
    "body, key",
    [
        ({"camera_matrix": [[520, 0, 322], [0, 518, 236]], "distortion": [0] * 5, "width": W, "height": H},
         "camera_calibration.front.camera_matrix"),
        ({"camera_matrix": [[520, 0, 322], [0, 518, 236], [0, 0, 1]], "distortion": [0, 0, float("nan"), 0, 0],
          "width": W, "height": H}, "camera_calibration.front.distortion[2]"),
        ({"camera_matrix": K.tolist(), "width": W, "height": H}, "camera_calibration.front"),
        ({"extrinsics": {"translation_m": [0, 0, 0], "rotation_axis_angle_rad": [0, 0, 0]}},
         "camera_calibration.front.extrinsics.mount"),
    ],
)  # fmt: skip
def test_bad_calibration_files_are_refused_with_the_key_named(tmp_path, body, key):
    (tmp_path / "nova2-sim.yaml").write_text(__import__("yaml").safe_dump({"camera_calibration": {"front": body}}))
    with pytest.raises(ConfigError) as exc:
        load_config(CONFIG_DIR / "sim.yaml", calibration_dir=tmp_path)
    assert key in str(exc.value) and "\n" not in str(exc.value)


def test_the_app_recovers_the_camera_from_the_mocks_independent_rendering():
    from drivers.mock import scene

    k = scene.camera_matrix(W, H)
    frames = [scene.render_board(k, pose, W, H) for pose in scene.WAVED_POSES[:14]]
    result = calibrate_intrinsics(Board(*scene.BOARD_INNER_CORNERS, scene.BOARD_SQUARE_M), frames)
    assert np.allclose(result.camera_matrix, k, atol=1.0) and result.rms_px < 0.2  # 1 px
    assert result.used == 14  # the waved poses differ enough: no duplicates


def test_scaling_intrinsics_to_another_image_size_matches_the_resized_camera():
    from calibration.intrinsics import scale_camera_matrix
    from drivers.mock import scene

    scaled = scale_camera_matrix(scene.camera_matrix(640, 480), (640, 480), (224, 224))
    assert np.allclose(scaled, scene.camera_matrix(224, 224))
    assert np.allclose(scale_camera_matrix(scaled, (224, 224), (640, 480)), scene.camera_matrix(640, 480))


def test_overlays_written_at_once_keep_every_update_and_every_previous_version(tmp_path):
    # Two calibration commands may finish together (the suite runs the README's chain two lines at a time). Before,
    # each read the overlay, merged and wrote it back: one's keys were lost, or its check folder was removed
    # under it; backups stamped within the same second overwrote each other.
    import threading

    sim = CONFIG_DIR / "sim.yaml"
    writers = 6
    start = threading.Barrier(writers)
    errors = []

    def write(i):
        start.wait()
        try:
            for j in range(3):  # each writer's keys under a camera of the sim and a tool block of its own
                write_overlay(sim, "nova2-sim", {"camera_calibration": {("front", "wrist")[i % 2]: {"rms_px": j}}},
                              f"writer{i}-{j}", {}, calibration_dir=tmp_path)  # fmt: skip
        except Exception as exc:  # noqa: BLE001  the test reports every writer's failure
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(i,)) for i in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    overlay = __import__("yaml").safe_load((tmp_path / "nova2-sim.yaml").read_text())
    assert overlay["camera_calibration"] == {"front": {"rms_px": 2}, "wrist": {"rms_px": 2}}
    assert set(overlay["calibration"]) == {f"writer{i}-{j}" for i in range(writers) for j in range(3)}
    assert len(list(tmp_path.glob("nova2-sim.*.yaml.bak"))) == 3 * writers - 1  # each write but the first kept one
