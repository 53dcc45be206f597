"""The safety properties with a CI-sized number of examples (`nova-uad bench safety` runs 100,000)."""

import dataclasses

import numpy as np
import pytest

from app.benches.safety import braking_margin_keeps_the_arm_inside, hypothesis_test, inside, setup
from app.control.kinematics import Nova2Kinematics
from app.control.motion import MotionController
from app.control.safety import SafetyChecker, SafetyLimits, SafetyViolation


@pytest.mark.parametrize(("name", "examples"), [("checker passes only safe commands", 300),
                                                ("streamer holds its limits", 60),
                                                ("hand-over holds the limits", 60),
                                                ("braking margin keeps the arm inside", 15),
                                                ("chunked paces stay below the planning margin", 15),
                                                ("quick stop bound holds", 300)])  # fmt: skip
def test_safety_property(name, examples):
    hypothesis_test(name, examples)()


def test_streaming_into_the_box_floor_stops_early_enough_to_rest_inside():
    """Down at 0.4 m/s towards a floor 3 cm below the tool: stopped from where the stop still ends inside
    (before the braking margin the stop began at the first command outside, and braking itself was refused)."""
    braking_margin_keeps_the_arm_inside([0.0, 0.0, -1.0], 0.4, [0.2, 0.2, 0.03], 1.0)


def test_the_margin_stops_before_the_command_that_would_leave_and_says_why():
    s = setup()
    tool = s.kinematics.fk(s.home).translation
    box = (tuple(tool - [0.2, 0.2, 0.03]), tuple(tool + 0.2))
    cfg = dataclasses.replace(s.cfg, safety=dataclasses.replace(s.cfg.safety, workspace_box_m=box))
    motion = MotionController(cfg, s.kinematics)
    motion.reset(s.home)
    motion.start_chunk(s.home)
    with pytest.raises(SafetyViolation, match="braking from here: tool position .* outside the workspace box"):
        for i in range(1, 40):
            motion.push_action(
                np.array([0, 0, -0.02 * i, 0, 0, 0, 0.5]), np.array([0, 0, -0.02 * (i + 1), 0, 0, 0, 0.5])
            )
            for _ in range(6):
                motion.tick()
    assert inside(s, motion.last_command, SafetyLimits.from_config(cfg))


def test_a_link_below_the_table_is_refused_while_the_tool_is_inside_the_box():
    s = setup()
    q = np.array([0.0, -2.496, 1.796, 1.723, -1.564, 0.0])  # reaching low: the elbow down at the table
    tool, links = s.kinematics.points(q)
    assert np.all(tool > s.limits.workspace_min_m) and np.all(tool < s.limits.workspace_max_m)
    with pytest.raises(SafetyViolation, match=r"elbow at z -?0\.0\d+ m, below the table \(0\.0 m\) plus 0\.05 m"):
        SafetyChecker(s.limits, s.kinematics, 0.008).check(q, None)


def test_speed_scale_scales_every_limit_of_the_checker_and_the_streamer():
    full, quarter = setup(1.0), setup(0.25)
    for name in ("max_velocity_rad_s", "max_acceleration_rad_s2", "max_jerk_rad_s3"):
        assert np.allclose(getattr(quarter.limits, name), 0.25 * getattr(full.limits, name))
    assert quarter.limits.max_tool_speed_m_s == pytest.approx(0.25 * full.limits.max_tool_speed_m_s)
    step = full.limits.max_velocity_rad_s[5] * 0.008 * 0.5  # half the full-speed step: 2x the scaled one
    q = full.home + [0, 0, 0, 0, 0, step]
    SafetyChecker(full.limits, full.kinematics, 0.008).check(q, full.home)
    with pytest.raises(SafetyViolation, match="velocity limit"):
        SafetyChecker(quarter.limits, full.kinematics, 0.008).check(q, full.home)
    motion = MotionController(quarter.cfg, Nova2Kinematics(quarter.cfg.robot.tool_offset))
    assert np.allclose(motion.streamer.max_velocity, quarter.limits.max_velocity_rad_s)


def far_target_controller(s):
    """A controller at ``s``'s speed scale, at home, given an absolute target 0.3 m sideways: a segment that
    joint limits alone would plan at twice the tool-speed limit."""
    import pinocchio as pin

    cfg = dataclasses.replace(s.cfg, policy=dataclasses.replace(s.cfg.policy, action_representation="ee_absolute"))
    motion = MotionController(cfg, s.kinematics)
    motion.reset(s.home)
    motion.start_chunk(s.home)
    pose = s.kinematics.fk(s.home)
    target = pose.translation + [0, 0.3, 0]
    motion.push_action(np.concatenate([target, pin.log3(pose.rotation), [0.5]]))
    return motion, target


def test_a_far_target_is_planned_below_the_tool_speed_limit_and_reached():
    """The streamer time-scales the segment: no tick above the planning margin of the tool-speed limit, no
    trip of the checker, and the arm comes to rest on the target."""
    s = setup(0.25)
    motion, target = far_target_controller(s)
    sent = [s.home]
    for _ in range(2000):
        sent.append(motion.tick())
        if motion.streamer.at_rest:
            break
    assert motion.streamer.at_rest
    tool = np.array([s.kinematics.fk(q).translation for q in sent])
    speeds = np.linalg.norm(np.diff(tool, axis=0), axis=1) / s.cfg.robot.servo_period_s
    planned = s.cfg.safety.tool_speed_planning_margin * s.limits.max_tool_speed_m_s
    assert speeds.max() <= planned * (1 + 1e-6) and speeds.max() > 0.8 * planned
    assert np.linalg.norm(tool[-1] - target) < 1e-3


def test_a_tool_speed_fault_still_brakes_to_rest_within_the_limits():
    """A checker stricter than the speed the streamer plans for (the checker is the last line) trips on the
    tool speed: the command is taken back and the stop that follows runs to rest within every joint limit
    (it used to be refused at once: Stop() at speed)."""
    from app.benches.safety import BRAKE_TICKS, assert_within_limits

    s = setup(0.25)
    motion, _ = far_target_controller(s)
    stricter = dataclasses.replace(s.limits, max_tool_speed_m_s=0.5 * s.limits.max_tool_speed_m_s)
    motion.safety = SafetyChecker(stricter, s.kinematics, s.cfg.robot.servo_period_s)
    sent = [s.home]
    with pytest.raises(SafetyViolation, match="tool speed"):
        for _ in range(500):
            sent.append(motion.tick())
    motion.hold()
    for _ in range(BRAKE_TICKS):
        if motion.streamer.at_rest:
            break
        sent.append(motion.tick())
    assert motion.streamer.at_rest and len(sent) > 5
    assert_within_limits(np.array(sent), s.limits, s.cfg.robot.servo_period_s)


def test_a_chunk_from_an_arm_just_below_the_planning_limit_is_planned_not_refused():
    """Hypothesis's examples, each of which ended in a refused target (a stop the targets do not call for) while
    the re-planning was being built: chunks that start or turn while the arm is at the planning limit. Where no
    re-plan gets under the margin, the slowest one is followed (and counted); the property bounds it."""
    from hypothesis import Phase, example, given, settings

    from app.benches.safety import PROPERTIES, SCALES

    prop, strategies = PROPERTIES["chunked paces stay below the planning margin"]
    run = given(*strategies, SCALES)(prop)
    for chunks, start, scale in (
        ([([0.0, 0.625, -0.1875], 0.9375, 7, 0.0)], [-0.0625, -0.0625, 0.125, 0.0, 0.0, 0.0], 1.0),
        ([([0.0, 0.0, 0.5], 1.0, 1, 0.0), ([0.0, 1.0, -0.5], 1.0, 9, 0.0), ([0.0, 0.0, 1.0], 1.0, 1, 0.0)],
         [-0.125, 0.125, 0.0, 0.0, 0.0, 0.0], 1.0),
        ([([0.0, -1.0, 0.0], 0.6875, 4, 0.0), ([0.0, 1.0, -1.0], 0.75, 8, 0.1), ([0.0, 0.0, 1.0], 1.0, 1, 0.0)],
         [0.0] * 6, 0.25),
    ):  # fmt: skip
        run = example(chunks, start, scale)(run)
    settings(phases=[Phase.explicit], database=None, deadline=None)(run)()


def test_a_non_finite_following_action_keeps_the_plan_within_the_limits():
    """Hypothesis's falsifying example in a fresh clone's run: a NaN following handed mid-segment made Ruckig
    refuse its input (ValueError) instead of the plan being kept."""
    from app.benches.safety import hand_over_holds_the_limits

    segments = [(np.zeros(6), None, 0), (np.array([0.0, 0.0, 0.0, -1.0, 0.0, 0.0]), np.full(6, np.nan), 0)]
    hand_over_holds_the_limits(segments, [0.0, 1.0, 1.0, 0.0, 0.0, 0.0], 1.0)


def test_a_plan_longer_than_ruckig_computes_is_no_plan_not_an_error():
    """Hypothesis's falsifying example in a fresh clone's run: a 1 rad jump handed a following action, re-planned
    for the tool-speed limit with ever longer durations (9,154 s asked), got a result code ruckig 0.19.4's Python
    binding has no name for (-101, a trajectory longer than 7,600 s) as a ValueError out of the planning."""
    from app.benches.safety import hand_over_holds_the_limits

    segments = [(np.array([0.0, 0.0, 0.0, -1.0, 0.0, 0.0]), None, 0), (None, None, 0),
                (np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.0]), np.zeros(6), 0)]  # fmt: skip
    hand_over_holds_the_limits(segments, [0.0, 0.0, -1.0, -1.0, 0.0, 0.0], 1.0)
