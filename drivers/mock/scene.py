"""The mock's calibration scene: known camera models and mounts, and where the board is.

The synthetic cameras render the checkerboard with these so the calibration tools can be run on
the mock and checked against the truth: the wrist camera (eye-in-hand) looks at a board fixed on
the table; the front camera (eye-to-hand) sees a board held by the gripper.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from calibration.board import Board, render

BOARD = Board()
WRIST_TOOL_T_CAM = pin.SE3(pin.exp3(np.array([0.05, -0.03, 0.02])), np.array([0.0, 0.06, 0.04]))
TOOL_T_BOARD = pin.SE3(np.eye(3), np.array([-0.1, -0.06, 0.05]))
HOME = np.array([0.0, 0.0, -np.pi / 2, 0.0, np.pi / 2, 0.0])


def camera_matrix(width: int, height: int) -> np.ndarray:
    f = 0.9 * width
    return np.array([[f, 0.0, width / 2 + 2.0], [0.0, f, height / 2 - 1.5], [0.0, 0.0, 1.0]])


def base_T_board_for_wrist(kinematics) -> pin.SE3:
    """A board 0.5 m in front of the wrist camera at home."""
    return kinematics.fk(HOME) * WRIST_TOOL_T_CAM * pin.SE3(np.eye(3), np.array([-0.1, -0.06, 0.5]))


def base_T_front_camera(kinematics) -> pin.SE3:
    look = pin.SE3(pin.exp3(np.array([np.pi, 0, 0])), np.zeros(3))
    return kinematics.fk(HOME) * TOOL_T_BOARD * pin.SE3(np.eye(3), np.array([0.1, 0.06, 0.6])) * look


def render_board_view(view: str, q: np.ndarray, kinematics, width: int, height: int) -> np.ndarray:
    k = camera_matrix(width, height)
    base_T_tool = kinematics.fk(q)
    if view == "wrist":
        cam_T_board = (base_T_tool * WRIST_TOOL_T_CAM).inverse() * base_T_board_for_wrist(kinematics)
    else:
        cam_T_board = base_T_front_camera(kinematics).inverse() * base_T_tool * TOOL_T_BOARD
    if cam_T_board.translation[2] <= 0.05:
        return np.full((height, width, 3), 200, np.uint8)  # the board is behind the camera
    return render(BOARD, k, np.zeros(5), cam_T_board, width, height, supersample=2)
