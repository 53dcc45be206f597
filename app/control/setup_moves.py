"""Slow set-up moves (calibration, bring-up) through ``move_to_joints``, paced by the controller's queue.

``move_to_joints`` sends one checked ServoJ per servo period. A controller that consumes them
late (the mock on a loaded CPU) would see the queue grow until the driver's lag limit stops the
move; a set-up move has no reason to run ahead, so each command waits until at most
SETUP_QUEUE_AHEAD are queued. A controller that keeps time (the real one) never waits.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from app.config import Config
from app.control.motion import SETUP_SPEED_FRACTION, move_to_joints

SETUP_QUEUE_AHEAD = 4
PACING_TIMEOUT_S = 1.0  # longer than this behind: let the driver's lag check report it


def move_paced(cfg: Config, arm, kinematics, goal: np.ndarray, speed_fraction: float = SETUP_SPEED_FRACTION,
               before_send: Callable[[np.ndarray], None] | None = None):  # fmt: skip
    """Move the arm from its measured joints to ``goal`` at ``speed_fraction`` of the limits; ``before_send(q)`` is
    called as each ServoJ is about to go out (bring-up measures the tracking lag with it)."""
    r = cfg.robot

    def send(q):
        deadline = time.monotonic() + PACING_TIMEOUT_S
        while arm.queue_lag() > SETUP_QUEUE_AHEAD and time.monotonic() < deadline:
            time.sleep(r.servo_period_s / 2)
        if before_send is not None:
            before_send(q)
        arm.servo_j(q, r.servo_period_s, r.servoj_aheadtime, r.servoj_gain)

    return move_to_joints(cfg, arm.state().q_rad, goal, send, kinematics, speed_fraction=speed_fraction)
