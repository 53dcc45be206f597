"""Tool (TCP) offset from a four-point (or more) pivot: the tool tip touches one point from several poses."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from calibration.intrinsics import CalibrationError


def pivot(flange_poses: list[pin.SE3]) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares of R_i t + p_i = p: returns (tip in the flange frame t, the touched point p, rms residual m)."""
    if len(flange_poses) < 4:
        raise CalibrationError(f"a pivot needs at least 4 poses, got {len(flange_poses)}")
    a = np.vstack([np.hstack([f.rotation, -np.eye(3)]) for f in flange_poses])
    b = np.concatenate([-f.translation for f in flange_poses])
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    if np.linalg.matrix_rank(a, tol=1e-3) < 6:
        raise CalibrationError("the pivot poses are too alike in orientation: tilt the tool more between them")
    tip, point = sol[:3], sol[3:]
    residual = float(np.sqrt(np.mean((a @ sol - b) ** 2)))
    return tip, point, residual


def workspace_box(points: list[np.ndarray], margin_m: float) -> list[list[float]]:
    """The box spanned by the hand-guided corner points, shrunk by the safety margin."""
    if len(points) < 2:
        raise CalibrationError(f"record at least 2 opposite corners, got {len(points)}")
    pts = np.array(points)
    lo, hi = pts.min(0) + margin_m, pts.max(0) - margin_m
    if np.any(hi - lo <= 0.05):
        raise CalibrationError(f"the box {lo.round(3).tolist()}..{hi.round(3).tolist()} is under 5 cm on an axis "
                               "after the margin: record corners further apart")  # fmt: skip
    return [lo.tolist(), hi.tolist()]
