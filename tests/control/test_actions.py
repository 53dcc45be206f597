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
