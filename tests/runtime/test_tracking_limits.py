"""The tracking-error limit grows with the commanded speed (the arm trails its command by a lag), capped."""

import dataclasses
from types import SimpleNamespace

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from app.config import CONFIG_DIR, load_config
from app.servo.loop import TRACKING_ERROR_CAP_RAD, tracking_fault, tracking_limits

FULL_SPEED = 1.57  # rad/s: base.yaml's joint velocity limit
HOME = np.array([0.0, 0.0, -1.57, 0.0, 1.57, 0.0])


SIM_SAFETY = load_config(CONFIG_DIR / "sim.yaml").safety


def safety(**values):
    return dataclasses.replace(SIM_SAFETY, **values)


def arm_at(q):
    return SimpleNamespace(q_rad=np.asarray(q, dtype=float))


def test_a_lag_just_inside_the_scaled_limit_at_full_speed_runs_and_a_push_trips():
    s = safety(tracking_lag_s=0.06)  # 0.06 x 1.57 + 0.1 = 0.194 rad at full speed
    velocity = np.array([FULL_SPEED, 0, 0, 0, 0, 0])
    trailing = HOME + [0.19, 0, 0, 0, 0, 0]  # the arm 0.19 rad behind its command: over the fixed 0.1 rad
    assert tracking_fault(arm_at(trailing), HOME, s, velocity) is None
    pushed = HOME + [0.21, 0, 0, 0, 0, 0]  # past the cap, whatever the speed
    assert "tracking error: joint 1" in tracking_fault(arm_at(pushed), HOME, s, velocity)
    at_rest = HOME + [0, 0, 0.15, 0, 0, 0]  # pushed at rest: the at-rest limit holds
    assert "joint 3 is 0.150 rad" in tracking_fault(arm_at(at_rest), HOME, s, np.zeros(6))
    assert "joint 3" in tracking_fault(arm_at(at_rest), HOME, s, None)
    sideways = HOME + [0.05, 0.12, 0, 0, 0, 0]  # joint 2 is not the one moving: its limit stays 0.1
    assert "joint 2" in tracking_fault(arm_at(sideways), HOME, s, velocity)


@settings(max_examples=300, deadline=None, database=None)
@given(st.lists(st.floats(-FULL_SPEED, FULL_SPEED), min_size=6, max_size=6),
       st.lists(st.floats(-0.3, 0.3), min_size=6, max_size=6), st.floats(0.0, 0.2), st.floats(0.01, 0.3))
def test_the_limit_is_the_lag_times_the_commanded_speed_plus_the_at_rest_one_capped(velocity, error, lag, at_rest):
    s = safety(tracking_lag_s=lag, max_tracking_error_rad=at_rest)
    allowed = tracking_limits(s, np.array(velocity))
    for j in range(6):  # each joint's own: never below the at-rest limit, never above the cap (or at-rest)
        expected = min(lag * abs(velocity[j]) + at_rest, max(TRACKING_ERROR_CAP_RAD, at_rest))
        assert abs(allowed[j] - expected) < 1e-12 and allowed[j] >= at_rest - 1e-12
    measured = HOME + np.array(error)
    reason = tracking_fault(arm_at(measured), HOME, s, np.array(velocity))
    assert (reason is not None) == bool(np.any(np.abs(measured - HOME) > allowed))


def test_a_measured_joint_that_is_not_a_number_is_a_tracking_error():
    """Feedback with a NaN joint says nothing of where the arm is: it is never within the limit."""
    garbled = HOME.copy()
    garbled[4] = np.nan
    for velocity in (None, np.zeros(6), np.full(6, FULL_SPEED)):
        assert "tracking error: joint 5 is nan rad" in tracking_fault(arm_at(garbled), HOME, SIM_SAFETY, velocity)
