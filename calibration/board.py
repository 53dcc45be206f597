"""Checkerboard geometry, detection, and rendering with a known camera model (for the tests; the mock has its own)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pinocchio as pin


@dataclass(frozen=True)
class Board:
    inner_cols: int = 9  # inner corners per row
    inner_rows: int = 6
    square_m: float = 0.025

    def object_points(self) -> np.ndarray:
        """Inner corners in the board frame (z = 0), metres, in OpenCV's detection order."""
        grid = np.mgrid[0 : self.inner_cols, 0 : self.inner_rows].T.reshape(-1, 2)
        return np.hstack([grid * self.square_m, np.zeros((len(grid), 1))]).astype(np.float64)

    @property
    def pattern(self) -> tuple[int, int]:
        return (self.inner_cols, self.inner_rows)


def detect(board: Board, image: np.ndarray) -> np.ndarray | None:
    """Sub-pixel inner corners (N x 2) or None when the whole board is not seen."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    found, corners = cv2.findChessboardCorners(
        gray, board.pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    return cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria).reshape(-1, 2)


def sharpness(image: np.ndarray) -> float:
    """Variance of the Laplacian: low for blurred views."""
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def render(board: Board, camera_matrix: np.ndarray, distortion: np.ndarray, cam_T_board: pin.SE3, width: int,
           height: int, supersample: int = 3) -> np.ndarray:  # fmt: skip
    """An RGB image of the board seen by a pinhole camera (board pose in the camera frame)."""
    s = board.square_m
    cols, rows = board.inner_cols + 1, board.inner_rows + 1
    # Squares start one square before the first inner corner (the corner grid's origin).
    big_k = camera_matrix.copy()
    big_k[:2] *= supersample
    img = np.full((height * supersample, width * supersample), 200, np.uint8)
    margin = [(-1.5 * s, -1.5 * s), ((cols - 0.5) * s, -1.5 * s), ((cols - 0.5) * s, (rows - 0.5) * s),
              (-1.5 * s, (rows - 0.5) * s)]  # fmt: skip
    rvec, _ = cv2.Rodrigues(cam_T_board.rotation)
    tvec = cam_T_board.translation.reshape(3, 1)

    def project(points):
        pts = np.array([[x, y, 0.0] for x, y in points])
        uv, _ = cv2.projectPoints(pts, rvec, tvec, big_k, distortion)
        return uv.reshape(-1, 2)

    cv2.fillConvexPoly(img, np.round(project(margin) * 16).astype(np.int32), 255, cv2.LINE_AA, 4)
    for i in range(cols):
        for j in range(rows):
            if (i + j) % 2 == 0:
                x0, y0 = (i - 1) * s, (j - 1) * s
                quad = project([(x0, y0), (x0 + s, y0), (x0 + s, y0 + s), (x0, y0 + s)])
                cv2.fillConvexPoly(img, np.round(quad * 16).astype(np.int32), 0, cv2.LINE_AA, 4)
    small = cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    return np.repeat(small[:, :, None], 3, axis=2)


def board_pose(board: Board, corners: np.ndarray, camera_matrix: np.ndarray, distortion: np.ndarray) -> pin.SE3:
    """The board's pose in the camera frame from its detected corners (solvePnP)."""
    ok, rvec, tvec = cv2.solvePnP(board.object_points(), corners, camera_matrix, distortion,
                                  flags=cv2.SOLVEPNP_ITERATIVE)  # fmt: skip
    if not ok:
        raise ValueError("solvePnP failed on the detected corners")
    return pin.SE3(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
