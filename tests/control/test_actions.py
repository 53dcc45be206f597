import numpy as np
import pinocchio as pin

from app.config import ActionLayout
from app.control.actions import ActionConverter
from app.control.kinematics import Nova2Kinematics

EE = ActionLayout(translation=(0, 1, 2), rotation=(3, 4, 5), gripper=(6,))
JOINT = ActionLayout(translation=(), rotation=(), joints=(0, 1, 2, 3, 4, 5), gripper=(6,))
Q0 = np.array([0.2, -0.3, 1.2, 0.1, -0.9, 0.4])


def test_ee_chunk_relative_is_relative_to_chunk_start_not_previous_action():
    kin = Nova2Kinematics()
    conv = ActionConverter("ee_chunk_relative", EE, "base", kin)
    conv.start_chunk(Q0)
    start = kin.fk(Q0)
    a = np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.05, 1.0])
    first = conv.convert(a)
    second = conv.convert(a)  # the same chunk-relative action twice: the same target
    assert np.allclose(first.q, second.q, atol=1e-6)
    pose = kin.fk(first.q)
    assert np.allclose(pose.translation, start.translation + [0.01, 0, 0], atol=1e-4)
    assert np.allclose(pose.rotation, pin.exp3(np.array([0, 0, 0.05])) @ start.rotation, atol=1e-3)
    assert first.gripper.tolist() == [1.0]


def test_ee_tool_frame_and_incremental_compose_on_so3():
    kin = Nova2Kinematics()
    start = kin.fk(Q0)
    tool = ActionConverter("ee_chunk_relative", EE, "tool", kin)
    tool.start_chunk(Q0)
    a = np.array([0.0, 0.0, 0.02, 0.0, 0.1, 0.0, 0.0])
    expected = start * pin.SE3(pin.exp3(np.array([0, 0.1, 0])), np.array([0, 0, 0.02]))
    assert np.allclose(kin.fk(tool.convert(a).q).homogeneous, expected.homogeneous, atol=1e-3)

    inc = ActionConverter("ee_incremental", EE, "base", kin)
    inc.start_chunk(Q0)
    step = np.array([0.005, 0.0, 0.0, 0.0, 0.0, 0.02, 0.0])
    inc.convert(step)
    second = kin.fk(inc.convert(step).q)
    assert np.allclose(second.translation, start.translation + [0.01, 0, 0], atol=1e-4)
    assert np.allclose(second.rotation, pin.exp3(np.array([0, 0, 0.04])) @ start.rotation, atol=1e-3)


def test_joint_and_absolute_representations():
    kin = Nova2Kinematics()
    rel = ActionConverter("joint_chunk_relative", JOINT, "base", kin)
    rel.start_chunk(Q0)
    a = np.array([0.1, 0, 0, 0, 0, -0.1, 0.5])
    assert np.allclose(rel.convert(a).q, Q0 + [0.1, 0, 0, 0, 0, -0.1])
    assert np.allclose(rel.convert(a).q, Q0 + [0.1, 0, 0, 0, 0, -0.1])  # still the chunk start
    absolute = ActionConverter("joint_absolute", JOINT, "base", kin)
    absolute.start_chunk(Q0)
    assert np.allclose(absolute.convert(a).q, a[:6])
    ee_abs = ActionConverter("ee_absolute", EE, "base", kin)
    ee_abs.start_chunk(Q0)
    target = kin.fk(Q0 + 0.05)
    action = np.concatenate([target.translation, pin.log3(target.rotation), [0.0]])
    assert np.allclose(kin.fk(ee_abs.convert(action).q).homogeneous, target.homogeneous, atol=1e-4)


class CountingKinematics(Nova2Kinematics):
    def __init__(self):
        super().__init__()
        self.ik_calls = 0

    def ik(self, *args, **kwargs):
        self.ik_calls += 1
        return super().ik(*args, **kwargs)


def test_each_pose_action_is_solved_once_and_the_kept_solution_is_what_solving_again_gives():
    """push_action converts the due action and looks at the following one: the look is kept and taken when that
    action becomes due from the same state, for chunk-relative and incremental actions alike."""
    path = [np.array([0.01 * np.sin(i), 0.005 * np.cos(i), 0.0, 0.0, 0.0, 0.02 * np.sin(i), 0.5]) for i in range(11)]
    for representation in ("ee_chunk_relative", "ee_incremental"):
        kin, fresh = CountingKinematics(), Nova2Kinematics()
        kept = ActionConverter(representation, EE, "base", kin)
        solved_each_time = ActionConverter(representation, EE, "base", fresh)
        for conv in (kept, solved_each_time):
            conv.start_chunk(Q0)
        for i, action in enumerate(path[:-1]):
            target = kept.convert(action).q
            kept.convert(path[i + 1], commit=False)
            expected = solved_each_time.convert(action).q
            assert np.array_equal(target, expected), representation
        assert kin.ik_calls == len(path), f"{representation}: {kin.ik_calls} IK solutions for {len(path)} actions"
        kept.start_chunk(Q0 + 0.01)  # a new reference: what was kept no longer applies
        before = kin.ik_calls
        kept.convert(path[-1])
        assert kin.ik_calls == before + 1


def test_a_chunk_released_in_parts_composes_each_action_once_and_as_a_whole_release_would():
    actions = np.array([[0.004, 0.0, 0.001 * i, 0.0, 0.0, 0.01, 0.5] for i in range(10)])
    for representation in ("ee_chunk_relative", "ee_incremental"):
        kin = Nova2Kinematics()
        whole = ActionConverter(representation, EE, "base", kin).tool_path(Q0).extend(actions)
        converter = ActionConverter(representation, EE, "base", kin)
        path = converter.tool_path(Q0)
        composed = []
        scratch = path._scratch
        original = scratch.target_pose

        def counted(action, composed=composed, original=original):
            composed.append(action)
            return original(action)

        scratch.target_pose = counted
        parts = np.concatenate([path.extend(actions[:4]), path.extend(actions[4:])])  # urgent, then the tail
        assert np.allclose(parts, whole, atol=1e-12), representation
        assert len(composed) == len(actions), f"{representation}: {len(composed)} compositions"
