"""Policy actions to absolute joint targets, for each action representation a checkpoint may use.

The layout (which action dimensions are translation, axis-angle rotation, joints, gripper)
comes from the config's feature mapping, the same one GAC uses. Chunk-relative actions are
relative to the chunk-start reference (the pose when the chunk's observation was taken,
measured or last commanded as the config says), never to the previous action; incremental
actions are relative to the previous action's target. Rotations compose on SO(3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from app.config import ActionLayout
from app.control.kinematics import Nova2Kinematics


@dataclass
class JointTarget:
    q: np.ndarray  # rad
    gripper: np.ndarray  # the gripper dimensions as the policy gave them (empty if none)


class ActionConverter:
    def __init__(self, representation: str, layout: ActionLayout, frame: str, kinematics: Nova2Kinematics):
        self.representation = representation
        self.layout = layout
        self.frame = frame
        self.kinematics = kinematics
        self._chunk_q: np.ndarray | None = None
        self._chunk_pose: pin.SE3 | None = None
        self._previous_pose: pin.SE3 | None = None
        self._seed: np.ndarray | None = None
        # Each pose action is solved once: the look at the following action (commit=False) is kept, with the
        # state it was solved from, and taken when that action becomes due from the same state.
        self._state_id = 0  # changes with every start_chunk and commit: what a kept solution was solved from
        self._kept: tuple[int, bytes, pin.SE3, np.ndarray] | None = None

    def start_chunk(self, q_reference: np.ndarray) -> None:
        """Set the chunk-start reference joint configuration (measured or last commanded)."""
        self._chunk_q = np.asarray(q_reference, dtype=float).copy()
        self._chunk_pose = self.kinematics.fk(self._chunk_q)
        self._previous_pose = self._chunk_pose
        self._seed = self._chunk_q
        self._state_id += 1

    def _delta(self, action: np.ndarray) -> pin.SE3:
        t = action[list(self.layout.translation)]
        r = action[list(self.layout.rotation)]
        return pin.SE3(pin.exp3(r), t)

    def _apply(self, reference: pin.SE3, delta: pin.SE3) -> pin.SE3:
        if self.frame == "tool":
            return reference * delta
        # base frame: translate in the base frame, rotate the reference orientation from the left
        return pin.SE3(delta.rotation @ reference.rotation, reference.translation + delta.translation)

    def target_pose(self, action: np.ndarray) -> pin.SE3 | None:
        rep = self.representation
        if rep == "ee_chunk_relative":
            return self._apply(self._chunk_pose, self._delta(action))
        if rep == "ee_incremental":
            return self._apply(self._previous_pose, self._delta(action))
        if rep == "ee_absolute":
            return self._delta(action)
        return None

    def tool_path(self, q_reference: np.ndarray) -> ToolPath:
        """Where a chunk's actions put the tool (base frame), from the chunk reference ``q_reference``, as they
        are released (see :class:`ToolPath`): without IK for pose actions, by FK for joint actions. Nothing of
        this converter's own state changes."""
        scratch = ActionConverter(self.representation, self.layout, self.frame, self.kinematics)
        scratch.start_chunk(q_reference)
        return ToolPath(scratch)

    def convert(self, action: np.ndarray, commit: bool = True) -> JointTarget:
        """One action of the current chunk, in order, to a joint target (raises IKError if unreachable).

        ``commit=False`` converts without advancing the incremental reference or the IK seed (to
        look at the following action before it is due).
        """
        if self._chunk_q is None:
            raise RuntimeError("start_chunk() must set the chunk reference first")
        action = np.asarray(action, dtype=float)
        gripper = action[list(self.layout.gripper)]
        rep = self.representation
        if rep == "joint_chunk_relative":
            q = self._chunk_q + action[list(self.layout.joints)]
        elif rep == "joint_absolute":
            q = action[list(self.layout.joints)].copy()
        else:
            key = action.tobytes()
            kept = self._kept
            if kept is not None and kept[0] == self._state_id and kept[1] == key:
                pose, q = kept[2], kept[3].copy()
            else:
                pose = self.target_pose(action)
                q = self.kinematics.ik(pose, self._seed)
                if not commit:
                    self._kept = (self._state_id, key, pose, q.copy())
            if commit:
                self._previous_pose = pose
        if commit:
            self._seed = q
            self._state_id += 1
        return JointTarget(q=q, gripper=gripper)


class ToolPath:
    """A chunk's tool targets, each action composed once: :meth:`extend` takes the actions released since the last
    call (in order) and gives where they put the tool (incremental actions build on the previous target)."""

    def __init__(self, scratch: ActionConverter):
        self._scratch = scratch

    def extend(self, actions: np.ndarray) -> np.ndarray:
        scratch, out = self._scratch, []
        for action in np.asarray(actions, dtype=float):
            pose = scratch.target_pose(action)
            if pose is None:  # joint actions
                out.append(scratch.kinematics.fk(scratch.convert(action).q).translation)
            else:
                scratch._previous_pose = pose
                out.append(pose.translation)
        return np.array(out).reshape(-1, 3)


def absolute_action(layout: ActionLayout, action_dim: int, kinematics: Nova2Kinematics, q, gripper: float):
    """The absolute action (``ee_absolute`` or ``joint_absolute``) that names the arm at joints ``q`` with the
    gripper command ``gripper``: the tool pose by FK (base frame, m, axis-angle rad) or the joints (rad), in the
    layout's dimensions. What a demonstration stores and a replay sends back, the inverse of ``convert``."""
    action = np.zeros(action_dim)
    q = np.asarray(q, dtype=float)
    if layout.joints:
        action[list(layout.joints)] = q[: len(layout.joints)]
    else:
        pose = kinematics.fk(q)
        action[list(layout.translation)] = pose.translation
        action[list(layout.rotation)] = pin.log3(pose.rotation)
    action[list(layout.gripper)] = gripper
    return action
