"""Hand-eye calibration: a wrist camera on the tool (eye-in-hand) or a fixed front camera (eye-to-hand)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin

from app.control.kinematics import IKError
from calibration.intrinsics import CalibrationError

MIN_POSES = 5
MAX_SHIFT_M = np.array([0.05, 0.04, 0.08])  # viewing poses: across the image (x, y) and towards the board (z)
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


def viewing_poses(kinematics, q_center: np.ndarray, pivot_in_tool_m, box_min, box_max, count: int,
                  max_tilt_rad: float = 0.35, max_roll_rad: float = 0.5, seed: int = 0) -> list:  # fmt: skip
    """Joint configurations that turn the tool about a point fixed in its frame at ``q_center``.

    The pivot is the board's centre for a wrist camera looking at a fixed board (it stays in view
    while the viewing angle changes), or the tool origin for a board held by the gripper in front
    of a fixed camera. Tilts about the tool's x and y up to ``max_tilt_rad``, roll about its z up
    to ``max_roll_rad``, then a shift up to MAX_SHIFT_M so the board also moves across the image and
    changes size; the tool stays inside the workspace box and the joints inside their limits.
    """
    rng = np.random.default_rng(seed)
    centre = kinematics.fk(q_center)
    to_pivot = pin.SE3(np.eye(3), np.asarray(pivot_in_tool_m, dtype=float))
    lo, hi = np.asarray(box_min), np.asarray(box_max)
    poses, attempts = [], 0
    while len(poses) < count and attempts < 20 * count:
        attempts += 1
        tilt = np.array([*rng.uniform(-max_tilt_rad, max_tilt_rad, 2), rng.uniform(-max_roll_rad, max_roll_rad)])
        shift = pin.SE3(np.eye(3), rng.uniform(-1, 1, 3) * MAX_SHIFT_M)
        target = centre * to_pivot * pin.SE3(pin.exp3(tilt), np.zeros(3)) * to_pivot.inverse() * shift
        if not (np.all(target.translation >= lo) and np.all(target.translation <= hi)):
            continue
        try:
            poses.append(kinematics.ik(target, q_center))
        except IKError:
            continue
    if len(poses) < count:
        raise CalibrationError(f"found only {len(poses)} viewing poses inside the workspace box; widen it or move home")
    return _nearest_first(q_center, poses)


def _nearest_first(start: np.ndarray, poses: list) -> list:
    """The poses in a greedy nearest-neighbour order from ``start``: short moves between views."""
    left, ordered, here = list(poses), [], np.asarray(start)
    while left:
        nearest = min(range(len(left)), key=lambda i: float(np.max(np.abs(left[i] - here))))
        here = left.pop(nearest)
        ordered.append(here)
    return ordered
