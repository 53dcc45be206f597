"""The mock's own tables of the Nova 2 controller, written from ../shared/reference/dobot-nova2.md.

Nothing here comes from the application: the mock has to be able to disagree with the app, so it
keeps its own robot modes, error codes, SafetyState bits, ServoJ parameter ranges, joint limits,
command grammar and forward kinematics (from the reference's standard DH table, not the URDF the
app loads). Only the feedback packet's byte layout is shared (``drivers.dobot.protocol``'s dtype,
which Dobot's own client was checked against).
"""

from __future__ import annotations

import math
import re
import time

import numpy as np

# Robot modes (reference: "Robot modes").
INIT, BRAKE_OPEN, POWEROFF, DISABLED, ENABLE = 1, 2, 3, 4, 5
BACKDRIVE, RUNNING, SINGLE_MOVE, ERROR, PAUSE, COLLISION = 6, 7, 8, 9, 10, 11

# First field of a reply (reference: "Error codes").
OK, FAILED, IN_ALARM, ESTOP_ACTIVE, POWERED_OFF = 0, -1, -2, -3, -4
UNKNOWN_COMMAND, WRONG_PARAMETER_COUNT = -10000, -20000
REQUIRED_WRONG_TYPE, REQUIRED_OUT_OF_RANGE = -30000, -40000  # + parameter number (1-based)
OPTIONAL_WRONG_TYPE, OPTIONAL_OUT_OF_RANGE = -50000, -60000
NOT_TCP_MODE_TEXT = "Control Mode Is Not Tcp"

# SafetyState (byte 1420), active-low: a cleared bit means the condition is present.
SAFETY_BIT_ESTOP, SAFETY_BIT_PROTECTIVE_STOP = 0, 1

# Button signals (bytes 1032-1036), in feedback order.
BUTTONS = ("drag", "enable", "record", "reappear", "jaw")

NOVA2_ROBOT_TYPE = 101
TEST_VALUE = 0x0123456789ABCDEF

# Smallest ServoJ `t` per firmware: [0.02, 3600] s in guide V4.5.1, [0.004, 3600] s from V4.6.0.
SERVOJ_MIN_T_S = {"v3": 0.02, "v4": 0.02, "v4.6": 0.004}
SERVOJ_MAX_T_S = 3600.0
AHEADTIME_RANGE = (20.0, 100.0)
GAIN_RANGE = (200.0, 1000.0)

# Joint limits (rad) from the reference's URDF table.
JOINT_LIMITS_RAD = np.array([(-6.28, 6.28), (-3.14, 3.14), (-2.79, 2.79), (-6.28, 6.28), (-6.28, 6.28),
                             (-6.28, 6.28)])  # fmt: skip

# Standard DH (reference: "Equivalent standard DH").
DH_A = np.array([0.0, -0.28, -0.22501, 0.0, 0.0, 0.0])
DH_D = np.array([0.2234, 0.0, 0.0, 0.1175, 0.12, 0.088004])
DH_ALPHA = np.array([math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0])
DH_THETA_OFFSET = np.array([0.0, -math.pi / 2, 0.0, -math.pi / 2, 0.0, 0.0])


def forward_kinematics(q_rad) -> np.ndarray:
    """The flange's 4x4 pose in the base frame (m) by the standard DH convention."""
    pose = np.eye(4)
    for a, d, alpha, theta in zip(DH_A, DH_D, DH_ALPHA, np.asarray(q_rad, dtype=float) + DH_THETA_OFFSET):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        pose = pose @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                                [0.0, sa, ca, d], [0.0, 0.0, 0.0, 1.0]])  # fmt: skip
    return pose


def tool_vector(q_rad) -> list[float]:
    """ToolVectorActual: x, y, z in mm and the rotation as roll-pitch-yaw (ZYX) in degrees."""
    pose = forward_kinematics(q_rad)
    r = pose[:3, :3]
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    roll, yaw = math.atan2(r[2, 1], r[2, 2]), math.atan2(r[1, 0], r[0, 0])
    return [*(pose[:3, 3] * 1000.0), *np.degrees([roll, pitch, yaw])]


def minimum_jerk(x: float) -> float:
    """The minimum-jerk profile 10x^3 - 15x^4 + 6x^5 on [0, 1] (0 before, 1 after): rest to rest."""
    x = min(max(x, 0.0), 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x * x)


def _rotation_log(r: np.ndarray) -> np.ndarray:
    """The axis-angle vector of a rotation matrix (angles below pi)."""
    angle = math.acos(min(1.0, max(-1.0, (np.trace(r) - 1.0) / 2.0)))
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    return w / 2.0 if angle < 1e-9 else w * angle / (2.0 * math.sin(angle))


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def hand_path(q0, translation_m, rotation_rad: float, tool_offset_m, limits, waypoints: int = 101):
    """(s, joints) for a hand that moves the tool by ``translation_m`` along the base axes while turning it by
    ``rotation_rad`` about its own z axis, linearly in s from 0 to 1: damped least squares on the DH model
    (numerical Jacobian), each waypoint seeded with the previous one. The tool is ``tool_offset_m`` from the
    flange (flange frame)."""
    q0 = np.asarray(q0, dtype=float)
    start = forward_kinematics(q0)
    r0, offset = start[:3, :3], np.asarray(tool_offset_m, dtype=float)
    p0 = start[:3, 3] + r0 @ offset
    s_grid = np.linspace(0.0, 1.0, waypoints)
    path, q = [q0.copy()], q0.copy()
    for s in s_grid[1:]:
        r_goal = r0 @ _rot_z(s * rotation_rad)
        p_goal = p0 + s * np.asarray(translation_m, dtype=float) - r_goal @ offset  # the flange
        for _ in range(50):
            pose = forward_kinematics(q)
            err = np.concatenate([p_goal - pose[:3, 3], r_goal @ _rotation_log(r_goal.T @ pose[:3, :3]) * -1.0])
            if np.linalg.norm(err) < 1e-10:
                break
            jac = np.zeros((6, 6))
            for j in range(6):
                dq = np.zeros(6)
                dq[j] = 1e-7
                moved = forward_kinematics(q + dq)
                jac[:3, j] = (moved[:3, 3] - pose[:3, 3]) / 1e-7
                jac[3:, j] = pose[:3, :3] @ _rotation_log(pose[:3, :3].T @ moved[:3, :3]) / 1e-7
            q = q + jac.T @ np.linalg.solve(jac @ jac.T + 1e-9 * np.eye(6), err)
            q = np.clip(q, limits[:, 0], limits[:, 1])
        path.append(q.copy())
        time.sleep(0)  # let the mock's physics and feedback thread in: planning takes ~0.1 s of pure Python
    return s_grid, np.array(path)


class MalformedCommand(ValueError):
    """Text that is not ``Name(args)``."""


_COMMAND = re.compile(r"^([A-Za-z][A-Za-z0-9]*)\s*\((.*)\)$", re.DOTALL)


def split_command(text: str) -> tuple[str, list[str], dict[str, str]]:
    """``Name(a,{b,c},key=value)`` -> (name, positional, keyword), keeping braces together."""
    m = _COMMAND.match(text.strip().rstrip(";"))
    if not m:
        raise MalformedCommand(text[:80])
    parts, depth, current = [], 0, []
    for ch in m.group(2):
        depth += ch in "{[("
        depth -= ch in "}])"
        if ch == "," and depth == 0:
            parts.append("".join(current).strip())
            current = []
        else:
            current.append(ch)
    if "".join(current).strip():
        parts.append("".join(current).strip())
    positional, keyword = [], {}
    for part in parts:
        key, sep, value = part.partition("=")
        if sep and re.fullmatch(r"[A-Za-z_]\w*", key.strip()):
            keyword[key.strip().lower()] = value.strip()
        else:
            positional.append(part)
    return m.group(1), positional, keyword


def numbers(items) -> list[float] | None:
    """The items as finite floats, or None if one is not a number."""
    out = []
    for item in items:
        try:
            value = float(str(item).strip())
        except ValueError:
            return None
        if not math.isfinite(value):
            return None
        out.append(value)
    return out


def command_end(text: str) -> int:
    """Index of the ')' closing a command's first '(' (commands may arrive split or merged), or -1."""
    depth, opened = 0, False
    for i, ch in enumerate(text):
        if ch == "(":
            depth, opened = depth + 1, True
        elif ch == ")":
            depth -= 1
            if opened and depth == 0:
                return i
    return -1
