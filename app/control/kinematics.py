"""Nova 2 kinematics on Pinocchio, from drivers/dobot/nova2.urdf.

The tool (TCP) frame is added to the model from ``robot.tool_offset`` (flange-relative
translation in m and rotation as axis-angle in rad), never baked into the URDF.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from app.config import URDF_PATH, ToolOffset
from app.errors import MotionStopped

FLANGE_FRAME = "Link6"
TOOL_FRAME = "tool"
# The points the safety checker keeps above the table: the elbow (joint 3), the wrist centre (joint 5), the
# flange; the tool point is checked against the workspace box as well.
LINK_POINTS = {"elbow": "Link3", "wrist": "Link5", "flange": FLANGE_FRAME}


class IKError(MotionStopped):
    """No joint solution reaches the target; carries the residual of the best attempt (or, for a target beyond
    the arm's reach, how far beyond it is: no attempt is made, and the rotation's residual is None)."""

    def __init__(self, message: str, position_error_m: float, rotation_error_rad: float | None):
        residual = f"at least {position_error_m:.2e} m" if rotation_error_rad is None else \
            f"{position_error_m:.2e} m, {rotation_error_rad:.2e} rad"  # fmt: skip
        super().__init__(f"{message} (residual {residual})")
        self.position_error_m = position_error_m
        self.rotation_error_rad = rotation_error_rad


class Nova2Kinematics:
    """fk / ik / Jacobian / manipulability of the Nova 2's tool frame in the base frame."""

    def __init__(self, tool_offset: ToolOffset | None = None, joint_limits_rad=None, urdf_path=URDF_PATH):
        tool_offset = tool_offset or ToolOffset()
        self.model = pin.buildModelFromUrdf(str(urdf_path))
        flange = self.model.getFrameId(FLANGE_FRAME)
        placement = pin.SE3(
            pin.exp3(np.asarray(tool_offset.rotation_axis_angle_rad, dtype=float)),
            np.asarray(tool_offset.translation_m, dtype=float),
        )
        parent = self.model.frames[flange]
        self.tool_frame = self.model.addFrame(
            pin.Frame(TOOL_FRAME, parent.parentJoint, flange, parent.placement * placement, pin.FrameType.OP_FRAME)
        )
        self._link_frames = [self.model.getFrameId(name) for name in LINK_POINTS.values()]
        # reach_m[j]: no checked point (elbow, wrist, flange, tool) is further than this from joint j+1's axis
        # (the chain's lengths from that joint to the tool point, added up).
        lengths = [np.linalg.norm(self.model.jointPlacements[k].translation) for k in range(2, self.model.njoints)]
        tool_length = float(np.linalg.norm(self.model.frames[self.tool_frame].placement.translation))
        self.reach_m = np.array([sum(lengths[j:]) + tool_length for j in range(self.model.nq)])
        # joint 1's origin is fixed in the base: every point of the arm is within reach_m[0] of it
        self._base_joint_origin = self.model.jointPlacements[1].translation.copy()
        self.data = self.model.createData()
        if joint_limits_rad is None:
            self.lower = self.model.lowerPositionLimit.copy()
            self.upper = self.model.upperPositionLimit.copy()
        else:
            limits = np.asarray(joint_limits_rad, dtype=float)
            self.lower, self.upper = limits[:, 0].copy(), limits[:, 1].copy()

    def fk(self, q: np.ndarray) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return self.data.oMf[self.tool_frame].copy()

    def tool_position(self, q: np.ndarray) -> np.ndarray:
        """The tool point in the base frame (one FK, of the tool frame only)."""
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return pin.updateFramePlacement(self.model, self.data, self.tool_frame).translation.copy()

    def points(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(tool position [3], the LINK_POINTS positions [3, 3] in that order), base frame, one FK."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        oMf = self.data.oMf
        return oMf[self.tool_frame].translation.copy(), np.array([oMf[f].translation for f in self._link_frames])

    def jacobian(self, q: np.ndarray, reference=pin.LOCAL_WORLD_ALIGNED) -> np.ndarray:
        """6x6 Jacobian of the tool frame (linear rows first)."""
        q = np.asarray(q, dtype=float)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.framesForwardKinematics(self.model, self.data, q)
        return pin.getFrameJacobian(self.model, self.data, self.tool_frame, reference)

    def manipulability(self, q: np.ndarray) -> float:
        """Yoshikawa's measure sqrt(det(J J^T)); zero at a singularity."""
        j = self.jacobian(q)
        return float(np.sqrt(max(np.linalg.det(j @ j.T), 0.0)))

    def ik(
        self,
        target: pin.SE3,
        q_seed: np.ndarray,
        max_iterations: int = 200,
        position_tolerance_m: float = 5e-5,
        rotation_tolerance_rad: float = 5e-4,
    ) -> np.ndarray:
        """Damped least squares on the SE(3) error, warm-started from ``q_seed``, within limits.

        The damping grows as the manipulability falls, so steps stay bounded near singularities.
        Raises :class:`IKError` unless the result is within both tolerances; at once for a target beyond the
        arm's reach, which the iterations cannot reach either (200 of them cost tens of ms in a servo tick).
        """
        distance = float(np.linalg.norm(target.translation - self._base_joint_origin))
        if distance > self.reach_m[0]:
            raise IKError(f"IK target {distance:.3f} m from joint 1, beyond the arm's reach of {self.reach_m[0]:.3f} m",
                          distance - float(self.reach_m[0]), None)  # fmt: skip
        q = np.clip(np.asarray(q_seed, dtype=float), self.lower, self.upper)
        model, data, frame = self.model, self.data, self.tool_frame
        damping_max, manip_threshold = 1e-4, 1e-3
        pos_err = rot_err = np.inf
        for _ in range(max_iterations):
            pin.framesForwardKinematics(model, data, q)
            current_to_target = data.oMf[frame].actInv(target)
            err = pin.log6(current_to_target).vector  # in the tool frame
            pos_err, rot_err = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
            if pos_err <= position_tolerance_m and rot_err <= rotation_tolerance_rad:
                return q
            pin.computeJointJacobians(model, data, q)
            j = pin.getFrameJacobian(model, data, frame, pin.LOCAL)
            j_err = pin.Jlog6(current_to_target) @ j
            jjt = j_err @ j_err.T
            w = np.sqrt(max(np.linalg.det(jjt), 0.0))
            damping = damping_max * (1.0 - w / manip_threshold) ** 2 if w < manip_threshold else 1e-8
            dq = j_err.T @ np.linalg.solve(jjt + damping * np.eye(6), err)
            q = np.clip(pin.integrate(model, q, dq), self.lower, self.upper)
        raise IKError("IK did not reach the target", pos_err, rot_err)
