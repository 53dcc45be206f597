"""The mock's calibration scene: known camera models and mounts, where the board is, and its rendering.

The synthetic cameras render a checkerboard with these so the calibration tools can be run on
the mock and checked against the truth: the wrist camera (eye-in-hand) looks at a board fixed on
the table; the front camera (eye-to-hand) sees a board held by the gripper; in the "waved" scene
a hand moves the board in front of either camera through WAVED_POSES, one every WAVE_PERIOD_S,
as an operator waving it would.

The board is rendered here from its geometry alone (squares and their size), by warping a
texture of the board through the plane-to-image homography K [r1 r2 t]; the app's detector and
calibration are checked against this independent rendering, not against their own.

The camera model is a 640x480 sensor (SENSOR_SIZE); a stream at another size is that sensor's
image resized, so its intrinsics are the sensor's scaled per axis (``camera_matrix``).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pinocchio as pin

# The board the calibration tools default to: 9x6 inner corners, 25 mm squares.
BOARD_INNER_CORNERS = (9, 6)
BOARD_SQUARE_M = 0.025
BACKGROUND, PAPER, INK = 200, 255, 0
TEXTURE_PX_PER_SQUARE = 48
SUPERSAMPLE = 2

SENSOR_SIZE = (640, 480)
SENSOR_FOCAL_PX = 0.9 * 640
SENSOR_CENTRE_PX = (320 + 2.0, 240 - 1.5)

WRIST_TOOL_T_CAM = pin.SE3(pin.exp3(np.array([0.05, -0.03, 0.02])), np.array([0.0, 0.06, 0.04]))
TOOL_T_BOARD = pin.SE3(np.eye(3), np.array([-0.1, -0.06, 0.05]))
HOME = np.array([0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, 0.0])
WAVE_PERIOD_S = 0.4


def camera_matrix(width: int, height: int) -> np.ndarray:
    """The sensor's intrinsics for a stream resized to width x height (pixel centres at integers)."""
    sx, sy = width / SENSOR_SIZE[0], height / SENSOR_SIZE[1]
    cx, cy = SENSOR_CENTRE_PX
    return np.array([[SENSOR_FOCAL_PX * sx, 0.0, (cx + 0.5) * sx - 0.5],
                     [0.0, SENSOR_FOCAL_PX * sy, (cy + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])  # fmt: skip


def _board_centre() -> pin.SE3:
    """From the board frame (first inner corner) to its centre, so a pose can aim the centre at the axis."""
    cols, rows = BOARD_INNER_CORNERS
    return pin.SE3(np.eye(3), np.array([-(cols - 1) / 2 * BOARD_SQUARE_M, -(rows - 1) / 2 * BOARD_SQUARE_M, 0.0]))


def _waved_poses(count: int = 24, seed: int = 7) -> list[pin.SE3]:
    """Board poses in the camera frame: tilted up to 0.5 rad, 0.4-0.65 m away, centre near the axis."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(count):
        rotation = pin.exp3(rng.uniform(-0.5, 0.5, 3))
        position = rng.uniform([-0.05, -0.04, 0.4], [0.05, 0.04, 0.65])
        poses.append(pin.SE3(rotation, position) * _board_centre())
    return poses


WAVED_POSES = _waved_poses()


def base_T_board_for_wrist(kinematics) -> pin.SE3:
    """A board 0.5 m in front of the wrist camera at home, its centre on the optical axis."""
    return kinematics.fk(HOME) * WRIST_TOOL_T_CAM * pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.5])) * _board_centre()


def base_T_front_camera(kinematics) -> pin.SE3:
    look = pin.SE3(pin.exp3(np.array([np.pi, 0, 0])), np.zeros(3))
    return kinematics.fk(HOME) * TOOL_T_BOARD * pin.SE3(np.eye(3), np.array([0.1, 0.06, 0.6])) * look


def _board_texture() -> tuple[np.ndarray, float]:
    """The board with a one-square paper margin as an image, and the board x (= y) of its pixel (0, 0) centre."""
    cols, rows = BOARD_INNER_CORNERS[0] + 1, BOARD_INNER_CORNERS[1] + 1  # squares per side
    p = TEXTURE_PX_PER_SQUARE
    squares = (np.add.outer(np.arange(rows), np.arange(cols)) % 2 == 0).repeat(p, 0).repeat(p, 1)
    texture = np.full(((rows + 2) * p, (cols + 2) * p), PAPER, np.uint8)
    texture[p:-p, p:-p][squares] = INK
    # Squares start one square before the first inner corner; the margin adds one more.
    return texture, -2 * BOARD_SQUARE_M + 0.5 * BOARD_SQUARE_M / p


TEXTURE, TEXTURE_ORIGIN_M = _board_texture()


def render_board(k: np.ndarray, cam_T_board: pin.SE3, width: int, height: int) -> np.ndarray:
    """The board seen by a distortion-free pinhole camera ``k`` at ``cam_T_board``, as an RGB image."""
    # Board plane -> image: H = K [r1 r2 t]; texture pixel -> board metres: A.
    metres_per_px = BOARD_SQUARE_M / TEXTURE_PX_PER_SQUARE
    a = np.array([[metres_per_px, 0, TEXTURE_ORIGIN_M], [0, metres_per_px, TEXTURE_ORIGIN_M], [0, 0, 1]])
    big = np.array([[SUPERSAMPLE, 0, (SUPERSAMPLE - 1) / 2], [0, SUPERSAMPLE, (SUPERSAMPLE - 1) / 2], [0, 0, 1]])
    r, t = cam_T_board.rotation, cam_T_board.translation
    h = big @ k @ np.column_stack([r[:, 0], r[:, 1], t]) @ a
    size = (width * SUPERSAMPLE, height * SUPERSAMPLE)
    image = cv2.warpPerspective(TEXTURE, h, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                borderValue=BACKGROUND)  # fmt: skip
    small = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    return np.repeat(small[:, :, None], 3, axis=2)


def _in_front(cam_T_board: pin.SE3) -> bool:
    """Every corner of the board's paper at least 5 cm in front of the camera (else the homography folds)."""
    cols, rows = BOARD_INNER_CORNERS
    s = BOARD_SQUARE_M
    corners = [(-2 * s, -2 * s), ((cols + 1) * s, -2 * s), (-2 * s, (rows + 1) * s), ((cols + 1) * s, (rows + 1) * s)]
    return all(cam_T_board.act(np.array([x, y, 0.0]))[2] > 0.05 for x, y in corners)


def render_board_view(view: str, scene: str, q: np.ndarray, kinematics, width: int, height: int) -> np.ndarray:
    """One frame of the calibration scene: ``scene`` "mounted" (board fixed or on the gripper) or "waved"."""
    k = camera_matrix(width, height)
    if scene == "waved":
        cam_T_board = WAVED_POSES[int(time.monotonic() / WAVE_PERIOD_S) % len(WAVED_POSES)]
    elif view == "wrist":
        cam_T_board = (kinematics.fk(q) * WRIST_TOOL_T_CAM).inverse() * base_T_board_for_wrist(kinematics)
    else:
        cam_T_board = base_T_front_camera(kinematics).inverse() * kinematics.fk(q) * TOOL_T_BOARD
    if not _in_front(cam_T_board):
        return np.full((height, width, 3), BACKGROUND, np.uint8)
    return render_board(k, cam_T_board, width, height)
