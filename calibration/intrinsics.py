"""Camera intrinsics from checkerboard views (OpenCV), with blur and duplicate rejection."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from app.errors import UserError
from calibration.board import Board, detect, sharpness

MIN_VIEWS = 8
MIN_SHARPNESS = 20.0
DUPLICATE_PX = 8.0  # mean corner displacement below which two views add nothing
OUTLIER_FACTOR = 3.0  # a view with more than 3x the median reprojection error is dropped once


class CalibrationError(UserError, RuntimeError):
    """Not enough good views, a degenerate set, or a result above the quality threshold."""


@dataclass
class IntrinsicsResult:
    camera_matrix: np.ndarray
    distortion: np.ndarray
    rms_px: float
    per_view_px: list[float]
    width: int
    height: int
    used: int
    rejected: dict[str, int]


def select_views(board: Board, frames: list[np.ndarray]) -> tuple[list[np.ndarray], dict[str, int]]:
    kept: list[np.ndarray] = []
    rejected = {"blurred": 0, "no board": 0, "duplicate": 0}
    for frame in frames:
        if sharpness(frame) < MIN_SHARPNESS:
            rejected["blurred"] += 1
            continue
        corners = detect(board, frame)
        if corners is None:
            rejected["no board"] += 1
            continue
        if any(np.mean(np.linalg.norm(corners - k, axis=1)) < DUPLICATE_PX for k in kept):
            rejected["duplicate"] += 1
            continue
        kept.append(corners)
    return kept, rejected


def calibrate_intrinsics(board: Board, frames: list[np.ndarray], min_views: int = MIN_VIEWS) -> IntrinsicsResult:
    if not frames:
        raise CalibrationError("no frames captured")
    height, width = frames[0].shape[:2]
    views, rejected = select_views(board, frames)
    if len(views) < min_views:
        raise CalibrationError(
            f"only {len(views)} usable views of the board (need {min_views}; rejected: "
            + ", ".join(f"{v} {k}" for k, v in rejected.items())
            + "); move the board through more poses"
        )
    rms, k, dist, per_view = _calibrate(board, views, (width, height))
    # One pass of outlier rejection: a view far worse than the rest is a bad detection, not information.
    worst = float(np.median(per_view)) * OUTLIER_FACTOR
    good = [v for v, e in zip(views, per_view) if e <= worst]
    if len(good) < len(views) and len(good) >= min_views:
        rejected["outlier"] = len(views) - len(good)
        views = good
        rms, k, dist, per_view = _calibrate(board, views, (width, height))
    return IntrinsicsResult(k, dist.reshape(-1)[:5], float(rms), per_view, width, height, len(views), rejected)


def scale_camera_matrix(k: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]) -> np.ndarray:
    """The same camera's matrix for its image resized from ``from_size`` to ``to_size`` (width, height).

    Pixel centres sit at integer coordinates (OpenCV's convention), so a centre c maps to
    (c + 0.5) * scale - 0.5. Distortion acts on normalised coordinates and does not change.
    """
    sx, sy = to_size[0] / from_size[0], to_size[1] / from_size[1]
    out = np.array(k, dtype=float)
    out[0, :2] *= sx
    out[1, 1] *= sy
    out[0, 2] = (out[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (out[1, 2] + 0.5) * sy - 0.5
    return out


def _calibrate(board: Board, views: list[np.ndarray], size: tuple[int, int]):
    obj = [board.object_points().astype(np.float32)] * len(views)
    img = [v.astype(np.float32).reshape(-1, 1, 2) for v in views]
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None)
    if not np.all(np.isfinite(k)) or k[0, 0] <= 0:
        raise CalibrationError("calibration diverged (degenerate views: tilt the board more)")
    per_view = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, k, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - i) ** 2, axis=2)))))
    return rms, k, dist, per_view
