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


def test_a_tool_speed_fault_still_brakes_to_rest_within_the_limits():
    """A far absolute target at a quarter speed trips the tool-speed check: the command is taken back and the
    stop that follows runs to rest within every joint limit (it used to be refused at once: Stop() at speed)."""
    import pinocchio as pin

    from app.benches.safety import BRAKE_TICKS, assert_within_limits

    s = setup(0.25)
    cfg = dataclasses.replace(s.cfg, policy=dataclasses.replace(s.cfg.policy, action_representation="ee_absolute"))
    motion = MotionController(cfg, s.kinematics)
    motion.reset(s.home)
    motion.start_chunk(s.home)
    pose = s.kinematics.fk(s.home)
    motion.push_action(np.concatenate([pose.translation + [0, 0.3, 0], pin.log3(pose.rotation), [0.5]]))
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
    assert_within_limits(np.array(sent), s.limits, cfg.robot.servo_period_s)
