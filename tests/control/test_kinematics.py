import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.config import ToolOffset
from app.control.kinematics import IKError, Nova2Kinematics

# Standard DH of the Nova 2 (reference table), an implementation independent of the URDF.
A = [0, -0.28, -0.22501, 0, 0, 0]
D = [0.2234, 0, 0, 0.1175, 0.12, 0.088004]
ALPHA = [np.pi / 2, 0, 0, np.pi / 2, -np.pi / 2, 0]
OFFSET = [0, -np.pi / 2, 0, -np.pi / 2, 0, 0]


def dh_fk(q):
    t = np.eye(4)
    for i in range(6):
        th = q[i] + OFFSET[i]
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(ALPHA[i]), np.sin(ALPHA[i])
        t = t @ np.array(
            [[ct, -st * ca, st * sa, A[i] * ct], [st, ct * ca, -ct * sa, A[i] * st], [0, sa, ca, D[i]], [0, 0, 0, 1]]
        )
    return t


def test_fk_matches_standard_dh_on_random_joints():
    kin = Nova2Kinematics()
    rng = np.random.default_rng(0)
    for _ in range(200):
        q = rng.uniform(kin.lower, kin.upper)
        m, t = kin.fk(q), dh_fk(q)
        assert np.abs(m.translation - t[:3, 3]).max() <= 1e-6
        assert np.linalg.norm(pin.log3(m.rotation.T @ t[:3, :3])) <= 1e-6


def test_tool_frame_comes_from_the_offset():
    offset = ToolOffset(translation_m=(0.0, 0.0, 0.15), rotation_axis_angle_rad=(0.0, 0.0, np.pi / 4))
    kin, flange = Nova2Kinematics(offset), Nova2Kinematics()
    q = np.array([0.3, -0.4, 1.1, 0.2, -0.7, 0.5])
    expected = flange.fk(q) * pin.SE3(pin.exp3(np.array([0, 0, np.pi / 4])), np.array([0, 0, 0.15]))
    assert np.allclose(kin.fk(q).homogeneous, expected.homogeneous, atol=1e-12)


def test_ik_round_trips_on_1000_random_poses():
    kin = Nova2Kinematics()
    rng = np.random.default_rng(42)
    solved = 0
    for _ in range(1000):
        q = rng.uniform(kin.lower, kin.upper)
        target = kin.fk(q)
        try:
            sol = kin.ik(target, q + rng.uniform(-0.2, 0.2, 6))
        except IKError:
            continue
        err = pin.log6(kin.fk(sol).actInv(target)).vector
        assert np.all(sol >= kin.lower) and np.all(sol <= kin.upper)
        solved += np.linalg.norm(err[:3]) <= 1e-4 and np.linalg.norm(err[3:]) <= 1e-3
    assert solved >= 995


def test_unreachable_target_raises_with_residual():
    kin = Nova2Kinematics()
    far = pin.SE3(np.eye(3), np.array([1.5, 0.0, 0.3]))  # reach is 0.625 m
    with pytest.raises(IKError, match="residual") as exc:
        kin.ik(far, np.zeros(6))
    assert exc.value.position_error_m > 0.5


@settings(max_examples=300, deadline=None)
@given(q=st.lists(st.floats(-2 * np.pi, 2 * np.pi), min_size=6, max_size=6),
       tool=st.lists(st.floats(-0.3, 0.3), min_size=3, max_size=3))  # fmt: skip
def test_every_pose_the_arm_can_take_is_within_the_reach_ik_refuses_beyond(q, tool):
    """The reach bound refuses a target without iterating, so it must never refuse one the arm reaches."""
    kin = Nova2Kinematics(ToolOffset(translation_m=tuple(tool)))
    distance = np.linalg.norm(kin.fk(np.array(q)).translation - kin.model.jointPlacements[1].translation)
    assert distance <= kin.reach_m[0] * (1 + 1e-12)


def test_a_target_beyond_the_reach_is_refused_at_once(monkeypatch):
    kin = Nova2Kinematics()
    calls = []
    real = pin.framesForwardKinematics
    monkeypatch.setattr(pin, "framesForwardKinematics", lambda *a: calls.append(1) or real(*a))
    far = pin.SE3(np.eye(3), np.array([0.34, 0.8, 0.48]))  # 0.91 m from joint 1
    with pytest.raises(IKError, match="beyond the arm's reach of 0.742 m") as exc:
        kin.ik(far, np.zeros(6))
    assert calls == []  # no iteration: 200 of them cost tens of ms in a servo tick
    assert exc.value.position_error_m == pytest.approx(0.906 - 0.742, abs=2e-3)


def test_jacobian_and_manipulability():
    kin = Nova2Kinematics()
    q = np.array([0.1, -0.5, 1.2, 0.3, -0.8, 0.2])
    j = kin.jacobian(q)
    dq = np.full(6, 1e-6)
    numeric = (kin.fk(q + dq).translation - kin.fk(q).translation) / 1e-6
    assert np.allclose(j[:3] @ np.ones(6), numeric, atol=1e-5)
    assert kin.manipulability(q) > 1e-3
    assert kin.manipulability(np.zeros(6)) < kin.manipulability(q)  # straight up: wrist singular
