"""Hand-eye calibration: a wrist camera on the tool (eye-in-hand) or a fixed front camera (eye-to-hand)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin

from calibration.intrinsics import CalibrationError

MIN_POSES = 5
MIN_ROTATION_SPREAD_RAD = 0.2  # the gripper must turn about more than one axis, or the solution is degenerate


@dataclass
class HandEyeResult:
    mount: str  # wrist: camera in the tool frame; world: camera in the base frame
    transform: pin.SE3
    position_residual_m: float  # spread of the board pose implied by each view
    rotation_residual_rad: float
    poses: int


def _split(poses):
    return [p.rotation for p in poses], [p.translation.reshape(3, 1) for p in poses]


def _check_spread(base_T_tool: list[pin.SE3]) -> None:
    if len(base_T_tool) < MIN_POSES:
        raise CalibrationError(f"only {len(base_T_tool)} poses with the board seen (need {MIN_POSES})")
    rel = [pin.log3(base_T_tool[0].rotation.T @ p.rotation) for p in base_T_tool[1:]]
    axes = np.array(rel)
    if np.linalg.matrix_rank(axes, tol=MIN_ROTATION_SPREAD_RAD) < 2:
        raise CalibrationError("the poses do not rotate the tool about two different axes: the solution is degenerate")


def _residual(frames: list[pin.SE3]) -> tuple[float, float]:
    positions = np.array([f.translation for f in frames])
    mean_rot = frames[0].rotation
    rot = [np.linalg.norm(pin.log3(mean_rot.T @ f.rotation)) for f in frames]
    return float(np.sqrt(np.mean(np.sum((positions - positions.mean(0)) ** 2, axis=1)))), float(np.max(rot))


def eye_in_hand(base_T_tool: list[pin.SE3], cam_T_board: list[pin.SE3]) -> HandEyeResult:
    """Camera on the tool, board fixed in the world: returns tool_T_cam."""
    _check_spread(base_T_tool)
    r_g, t_g = _split(base_T_tool)
    r_b, t_b = _split(cam_T_board)
    r, t = cv2.calibrateHandEye(r_g, t_g, r_b, t_b, method=cv2.CALIB_HAND_EYE_PARK)
    tool_T_cam = pin.SE3(r, t.reshape(3))
    board_in_base = [g * tool_T_cam * b for g, b in zip(base_T_tool, cam_T_board)]
    pos, rot = _residual(board_in_base)
    return HandEyeResult("wrist", tool_T_cam, pos, rot, len(base_T_tool))


def eye_to_hand(base_T_tool: list[pin.SE3], cam_T_board: list[pin.SE3]) -> HandEyeResult:
    """Camera fixed, board on the tool: returns base_T_cam (the tool poses enter inverted)."""
    _check_spread(base_T_tool)
    r_g, t_g = _split([p.inverse() for p in base_T_tool])
    r_b, t_b = _split(cam_T_board)
    r, t = cv2.calibrateHandEye(r_g, t_g, r_b, t_b, method=cv2.CALIB_HAND_EYE_PARK)
    base_T_cam = pin.SE3(r, t.reshape(3))
    board_in_tool = [g.inverse() * base_T_cam * b for g, b in zip(base_T_tool, cam_T_board)]
    pos, rot = _residual(board_in_tool)
    return HandEyeResult("world", base_T_cam, pos, rot, len(base_T_tool))


def generate_poses(kinematics, q_center: np.ndarray, box_min, box_max, count: int, seed: int = 0) -> list[np.ndarray]:
    """Joint configurations near ``q_center`` whose tool lies inside the workspace box, varied in orientation."""
    rng = np.random.default_rng(seed)
    poses, attempts = [], 0
    lo, hi = np.asarray(box_min), np.asarray(box_max)
    while len(poses) < count and attempts < 2000:
        attempts += 1
        q = q_center + rng.uniform(-1, 1, 6) * np.array([0.35, 0.25, 0.25, 0.4, 0.4, 0.5])
        if np.any(q < kinematics.lower) or np.any(q > kinematics.upper):
            continue
        p = kinematics.fk(q).translation
        if np.all(p >= lo) and np.all(p <= hi):
            poses.append(q)
    if len(poses) < count:
        raise CalibrationError(f"found only {len(poses)} poses inside the workspace box; widen it or move home")
    return poses
