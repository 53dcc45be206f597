"""Ghost Action Correction (paper Sec. 4.4), applied after the post-processor, in robot units.

The early-release error of the U released urgent actions is estimated from their ghost actions
(the reconciled, fully denoised urgent states) and spread over the S - U executable tail
actions: additive dimensions get E / (S - U) each, with E = sum_i (ghost_i - released_i);
rotations (axis-angle) get an equal share of E_R = (R'_{U-1}...R'_0)(R_{U-1}...R_0)^T, each
R_j <- Exp(Log(E_R) / (S - U)) R_j; gripper and other decision dimensions are untouched.

That is the base frame (``policy.action_frame: base``), where an increment rotates the pose from
the left and translates it in the base frame, so translation errors add. In the tool frame an
increment D_j = (R_j, t_j) composes on the right of the pose, P_{j+1} = P_j D_j, and its
translation is expressed in the rotating tool frame, so translation and rotation are one SE(3)
error: E = (D_0 ... D_{U-1})^-1 (D'_0 ... D'_{U-1}) with D'_i the ghost increments, and each tail
increment is corrected on the right, D_j <- D_j Exp(Log(E) / (S - U)). In both frames the S - U
shares compose back to the whole error, so zero tail increments end exactly on the ghost pose.

It only makes sense for incremental (per-step delta) actions: a chunk-relative or absolute
action is not compensable by later steps, so anything else is refused (the real-robot
deployment uses UAER + TR).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from app.config import INCREMENTAL_REPRESENTATIONS, ActionLayout


class GACError(ValueError):
    """GAC asked for where it does not apply."""


def _compose(rotvecs: np.ndarray) -> np.ndarray:
    """R_{n-1} ... R_1 R_0 for a sequence of axis-angle vectors."""
    total = np.eye(3)
    for r in rotvecs:
        total = pin.exp3(r) @ total
    return total


def ghost_action_correction(
    chunk: np.ndarray,
    ghost: np.ndarray,
    num_urgent: int,
    executed: int,
    layout: ActionLayout,
    representation: str,
    reconcile: bool = True,
    frame: str = "base",
) -> np.ndarray:
    """Return a corrected copy of ``chunk`` [H, A]; ``ghost`` is [U, A], both in robot units."""
    if representation not in INCREMENTAL_REPRESENTATIONS:
        raise GACError(
            f"GAC applies only to incremental actions ({', '.join(INCREMENTAL_REPRESENTATIONS)}), not "
            f"{representation}; use UAER + TR"
        )
    if not reconcile or ghost is None:
        raise GACError("GAC needs ghost actions, which only exist with Trajectory Reconciliation on")
    u, s = num_urgent, executed
    if not 1 <= u < s <= chunk.shape[0]:
        raise GACError(f"GAC needs 1 <= U < S <= H, got U={u}, S={s}, H={chunk.shape[0]}")
    if ghost.shape != (u, chunk.shape[1]):
        raise GACError(f"ghost actions have shape {ghost.shape}, expected {(u, chunk.shape[1])}")

    out = np.array(chunk, dtype=np.float64, copy=True)
    released = out[:u]
    rotation = list(layout.rotation)
    share = 1.0 / (s - u)
    if frame == "tool":
        return _correct_in_tool_frame(out, ghost, u, s, layout, share)
    if frame != "base":
        raise GACError(f"policy.action_frame must be base or tool, got {frame}")
    additive = [i for i in (*layout.translation, *layout.joints) if i not in rotation]
    if additive:
        error = (ghost[:, additive] - released[:, additive]).sum(axis=0)
        out[u:s, additive] += error * share
    if rotation:
        if len(rotation) != 3:
            raise GACError(f"rotation dimensions must be one axis-angle triple, got {rotation}")
        error_rot = _compose(ghost[:, rotation]) @ _compose(released[:, rotation]).T
        step = pin.exp3(pin.log3(error_rot) * share)
        for j in range(u, s):
            out[j, rotation] = pin.log3(step @ pin.exp3(out[j, rotation]))
    return out


def _increment(action: np.ndarray, translation: list[int], rotation: list[int]) -> pin.SE3:
    return pin.SE3(pin.exp3(action[rotation]), action[translation])


def _correct_in_tool_frame(
    out: np.ndarray, ghost: np.ndarray, u: int, s: int, layout: ActionLayout, share: float
) -> np.ndarray:
    translation, rotation = list(layout.translation), list(layout.rotation)
    if len(translation) != 3 or len(rotation) != 3:
        raise GACError(
            f"GAC in the tool frame needs a translation and an axis-angle triple, got translation "
            f"{translation}, rotation {rotation}"
        )
    released, ghosted = pin.SE3.Identity(), pin.SE3.Identity()
    for i in range(u):
        released = released * _increment(out[i], translation, rotation)
        ghosted = ghosted * _increment(ghost[i], translation, rotation)
    step = pin.exp6(pin.log6(released.inverse() * ghosted) * share)
    for j in range(u, s):
        corrected = _increment(out[j], translation, rotation) * step
        out[j, translation] = corrected.translation
        out[j, rotation] = pin.log3(corrected.rotation)
    joints = [i for i in layout.joints if i not in rotation and i not in translation]
    if joints:
        out[u:s, joints] += (ghost[:, joints] - out[:u, joints]).sum(axis=0) * share
    return out
