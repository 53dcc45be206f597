import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given
from hypothesis import strategies as st

from app.config import ActionLayout
from app.policy.gac import GACError, ghost_action_correction

LAYOUT = ActionLayout(translation=(0, 1, 2), rotation=(3, 4, 5), gripper=(6,))


def chunk_of(h=12, seed=0):
    rng = np.random.default_rng(seed)
    c = rng.normal(scale=0.01, size=(h, 7))
    c[:, 3:6] = rng.normal(scale=0.05, size=(h, 3))
    c[:, 6] = rng.integers(0, 2, size=h)
    return c


def test_translation_error_spread_evenly_over_executable_tail():
    chunk = np.zeros((12, 7))
    ghost = np.zeros((2, 7))
    ghost[0, 0], ghost[1, 0] = 0.03, 0.01  # E_x = 0.04 over S-U = 8 actions
    out = ghost_action_correction(chunk, ghost, 2, 10, LAYOUT, "ee_incremental")
    np.testing.assert_allclose(out[2:10, 0], 0.005)
    np.testing.assert_allclose(out[:2], 0.0)  # released urgent actions untouched
    np.testing.assert_allclose(out[10:], 0.0)  # non-executable tail untouched
    assert np.sum(out[2:10, 0]) == pytest.approx(0.04)


def test_rotation_corrected_on_so3_and_gripper_masked():
    chunk = chunk_of()
    ghost = chunk[:3].copy()
    ghost[:, 3:6] += 0.02
    ghost[:, 6] = 1 - ghost[:, 6]  # a gripper disagreement must not toggle anything
    u, s = 3, 10
    out = ghost_action_correction(chunk, ghost, u, s, LAYOUT, "ee_incremental")
    np.testing.assert_array_equal(out[:, 6], chunk[:, 6])

    def compose(rvs):
        r = np.eye(3)
        for v in rvs:
            r = pin.exp3(v) @ r
        return r

    e_r = compose(ghost[:, 3:6]) @ compose(chunk[:u, 3:6]).T
    step = pin.exp3(pin.log3(e_r) / (s - u))
    for j in range(u, s):
        np.testing.assert_allclose(pin.exp3(out[j, 3:6]), step @ pin.exp3(chunk[j, 3:6]), atol=1e-12)
    # the S-U equal shares compose back to the whole error
    np.testing.assert_allclose(np.linalg.matrix_power(step, s - u), e_r, atol=1e-12)


@given(st.floats(-0.05, 0.05), st.integers(1, 8))
def test_additive_total_compensation_is_preserved(err, u):
    s = 9
    chunk = chunk_of()
    ghost = chunk[:u].copy()
    ghost[:, 1] += err
    out = ghost_action_correction(chunk, ghost, u, s, LAYOUT, "ee_incremental")
    assert np.sum(out[u:s, 1] - chunk[u:s, 1]) == pytest.approx(err * u, abs=1e-12)


@pytest.mark.parametrize("rep", ["ee_chunk_relative", "joint_chunk_relative", "joint_absolute", "ee_absolute"])
def test_refused_for_non_incremental_representations(rep):
    with pytest.raises(GACError, match="only to incremental"):
        ghost_action_correction(chunk_of(), chunk_of()[:2], 2, 10, LAYOUT, rep)


def test_refused_without_tr_or_with_bad_sizes():
    with pytest.raises(GACError, match="Trajectory Reconciliation"):
        ghost_action_correction(chunk_of(), None, 2, 10, LAYOUT, "ee_incremental", reconcile=False)
    with pytest.raises(GACError, match="1 <= U < S"):
        ghost_action_correction(chunk_of(), chunk_of()[:10], 10, 10, LAYOUT, "ee_incremental")
    with pytest.raises(GACError, match="ghost actions have shape"):
        ghost_action_correction(chunk_of(), chunk_of()[:3], 2, 10, LAYOUT, "ee_incremental")


def _pose_after(actions, frame):
    """The pose the ActionConverter reaches from the identity through incremental actions."""
    pose = pin.SE3.Identity()
    for a in actions:
        delta = pin.SE3(pin.exp3(a[3:6]), a[0:3])
        pose = pose * delta if frame == "tool" else pin.SE3(delta.rotation @ pose.rotation, pose.translation + a[0:3])
    return pose


@pytest.mark.parametrize("frame", ["base", "tool"])
def test_zero_tail_ends_exactly_on_the_ghost_pose(frame):
    u, s = 3, 10
    chunk = chunk_of(seed=3)
    chunk[u:, :6] = 0.0  # the tail holds still: the corrections alone must close the whole error
    ghost = chunk[:u] + np.random.default_rng(4).normal(scale=0.05, size=(u, 7))
    ghost[:, 6] = chunk[:u, 6]
    out = ghost_action_correction(chunk, ghost, u, s, LAYOUT, "ee_incremental", frame=frame)
    reached = _pose_after(out[:s], frame)
    wanted = _pose_after(ghost, frame)
    np.testing.assert_allclose(reached.rotation, wanted.rotation, atol=1e-12)
    np.testing.assert_allclose(reached.translation, wanted.translation, atol=1e-12)
    np.testing.assert_array_equal(out[:, 6], chunk[:, 6])


def test_tool_frame_correction_composes_on_the_right():
    u, s = 2, 6
    chunk = chunk_of(seed=5)
    ghost = chunk[:u] + np.random.default_rng(6).normal(scale=0.05, size=(u, 7))
    out = ghost_action_correction(chunk, ghost, u, s, LAYOUT, "ee_incremental", frame="tool")
    released = _pose_after(chunk[:u], "tool")
    step = pin.exp6(pin.log6(released.inverse() * _pose_after(ghost, "tool")) / (s - u))
    for j in range(u, s):
        expected = pin.SE3(pin.exp3(chunk[j, 3:6]), chunk[j, 0:3]) * step
        np.testing.assert_allclose(pin.exp3(out[j, 3:6]), expected.rotation, atol=1e-12)
        np.testing.assert_allclose(out[j, 0:3], expected.translation, atol=1e-12)
    np.testing.assert_array_equal(out[s:], chunk[s:])
    np.testing.assert_array_equal(out[:u], chunk[:u])


def test_tool_frame_needs_translation_and_rotation():
    rotation_only = ActionLayout(translation=(), rotation=(3, 4, 5), gripper=(6,))
    with pytest.raises(GACError, match="tool frame needs"):
        ghost_action_correction(chunk_of(), chunk_of()[:2], 2, 10, rotation_only, "ee_incremental", frame="tool")
