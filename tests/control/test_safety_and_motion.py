"""Safety checks (property and fault-injection tests) and the slow set-up move."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.config import CONFIG_DIR, load_config
from app.control.kinematics import Nova2Kinematics
from app.control.motion import MotionController, move_to_joints
from app.control.safety import SafetyChecker, SafetyLimits, SafetyViolation

CFG = load_config(CONFIG_DIR / "sim.yaml")
KIN = Nova2Kinematics()
LIMITS = SafetyLimits.from_config(CFG)
HOME = np.asarray(CFG.robot.home_joints_rad)


def checker():
    return SafetyChecker(LIMITS, KIN, CFG.robot.servo_period_s)


def test_limits_keep_the_configured_margin():
    assert np.allclose(LIMITS.lower_rad, np.array(CFG.robot.joint_limits_rad)[:, 0] + 0.05)
    assert np.allclose(LIMITS.upper_rad, np.array(CFG.robot.joint_limits_rad)[:, 1] - 0.05)


@pytest.mark.parametrize(
    "command, match",
    [
        (np.full(6, np.nan), "finite"),
        (np.array([np.inf, 0, 0, 0, 0, 0]), "finite"),
        (np.zeros(5), "6 finite"),
        (HOME + [0, 0, 0, 0, 0, 7.0], "joint6 command"),
        (HOME + [0, 0, -1.3, 0, 0, 0], "joint3 command"),
    ],
)
def test_bad_commands_refused_with_reason(command, match):
    with pytest.raises(SafetyViolation, match=match):
        checker().check(command, None)


def test_step_beyond_velocity_limit_and_workspace_are_refused():
    c = checker()
    c.check(HOME, None)
    step = CFG.robot.max_velocity_rad_s[0] * CFG.robot.servo_period_s
    c.check(HOME + [0, 0, 0, 0, 0, step * 0.99], HOME)  # the wrist turns about the tool axis
    with pytest.raises(SafetyViolation, match="velocity limit"):
        c.check(HOME + [0, 0, 0, 0, 0, step * 1.5], HOME)
    with pytest.raises(SafetyViolation, match="tool speed"):
        c.check(HOME + [step * 0.99, 0, 0, 0, 0, 0], HOME)  # joint1 at full speed moves the tool too fast
    low = KIN.fk(HOME).translation
    tight = dataclasses.replace(LIMITS, workspace_min_m=low + 0.01, workspace_max_m=low + 0.2)
    with pytest.raises(SafetyViolation, match="workspace box"):
        SafetyChecker(tight, KIN, 0.008).check(HOME, None)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=6, max_size=6),
    st.lists(st.floats(-0.05, 0.05), min_size=6, max_size=6),
)
def test_checker_either_passes_a_safe_command_or_raises_its_own_error(command, prev_offset):
    q = np.array(command)
    prev = HOME + np.array(prev_offset)
    try:
        checker().check(q, prev)
    except SafetyViolation:
        return
    assert np.all(np.isfinite(q)) and np.all(q >= LIMITS.lower_rad) and np.all(q <= LIMITS.upper_rad)
    assert np.all(np.abs(q - prev) <= LIMITS.max_velocity_rad_s * CFG.robot.servo_period_s * (1 + 1e-6))


def test_fault_injected_bad_streamer_output_stops_instead_of_sending():
    motion = MotionController(CFG, KIN)
    motion.reset(HOME)
    motion.start_chunk(HOME)
    sent = [motion.tick() for _ in range(3)]
    assert all(np.allclose(q, HOME) for q in sent)
    motion.streamer.step = lambda: HOME + [0.5, 0, 0, 0, 0, 0]  # a jump no limit allows
    with pytest.raises(SafetyViolation, match="velocity limit"):
        motion.tick()
    motion.streamer.step = lambda: np.full(6, np.nan)
    with pytest.raises(SafetyViolation, match="finite"):
        motion.tick()


def test_chunk_relative_actions_stream_to_their_ik_targets():
    motion = MotionController(CFG, KIN)
    motion.reset(HOME)
    motion.start_chunk(HOME)
    start = KIN.fk(HOME).translation
    actions = [np.array([0.002 * (i + 1), 0, 0, 0, 0, 0, 0.5]) for i in range(10)]
    for i, action in enumerate(actions):
        motion.push_action(action, actions[i + 1] if i + 1 < len(actions) else None)
        for _ in range(6):
            q = motion.tick()
    motion.hold()
    for _ in range(200):
        q = motion.tick()
    assert motion.streamer.at_rest
    assert np.allclose(KIN.fk(q).translation, start + [0.02, 0, 0], atol=2e-3)


def test_move_to_joints_reaches_goal_slowly_within_limits():
    sent = []
    now = [0.0]
    goal = HOME + [0.3, -0.2, 0.2, 0.1, 0.0, -0.3]
    final = move_to_joints(
        CFG, HOME, goal, sent.append, KIN, clock=lambda: now[0], sleep=lambda s: now.__setitem__(0, now[0] + s)
    )
    assert np.allclose(final, goal, atol=1e-4)
    q = np.array(sent)
    v = np.abs(np.diff(q, axis=0)) / CFG.robot.servo_period_s
    assert v.max() <= 0.25 * max(CFG.robot.max_velocity_rad_s) * (1 + 1e-6)


def test_move_to_joints_refuses_goals_outside_limits_or_workspace():
    with pytest.raises(SafetyViolation, match="outside the joint limits"):
        move_to_joints(CFG, HOME, HOME + [0, 0, 5.0, 0, 0, 0], lambda q: None, KIN)
    with pytest.raises(SafetyViolation, match="finite"):
        move_to_joints(CFG, HOME, np.full(6, np.nan), lambda q: None, KIN)


def test_move_to_joints_timeout_brakes_to_rest_then_raises():
    sent = []
    now = [0.0]

    def clock():
        now[0] += 0.5  # a clock that runs away: the move cannot finish in time
        return now[0]

    with pytest.raises(SafetyViolation, match="not reached"):
        move_to_joints(
            CFG, HOME, HOME + [0, 0, 0, 0, 0, 1.0], sent.append, KIN, timeout_s=5.0, clock=clock, sleep=lambda s: None
        )
    assert len(sent) > 3
    speed = np.abs(np.diff(np.array(sent), axis=0)).max(axis=1) / CFG.robot.servo_period_s
    assert speed[-1] < 1e-3 and speed[-1] < speed[len(speed) // 2]  # braked to rest, not cut off at speed


def test_chunk_reference_is_measured_or_last_commanded_as_configured():
    measured = HOME + 0.01
    for reference, expected in (("measured", measured), ("commanded", HOME)):
        cfg = load_config(CONFIG_DIR / "sim.yaml", [f"policy.chunk_reference={reference}"])
        motion = MotionController(cfg, KIN)
        motion.reset(HOME)
        motion.tick()  # commands HOME (at rest)
        assert np.allclose(motion.chunk_reference(measured), expected)
