import dataclasses

import pytest

from app.config import CONFIG_DIR, load_config
from drivers.dobot.arm import NovaArm
from drivers.mock.controller import MockController, MockSettings


@pytest.fixture
def mock():
    with MockController(MockSettings()) as m:
        yield m


def robot_cfg(mock, **overrides):
    base = load_config(CONFIG_DIR / "sim.yaml").robot
    return dataclasses.replace(
        base,
        address="127.0.0.1",
        dashboard_port=mock.dashboard_port,
        feedback_port=mock.feedback_port,
        motion_port=mock.motion_port or base.motion_port,
        reply_timeout_s=0.5,
        connect_timeout_s=0.5,
        **overrides,
    )


@pytest.fixture
def arm(mock):
    a = NovaArm(robot_cfg(mock), stale_after_s=0.3, max_queue_lag=8)
    a.connect()
    yield a
    a.close()
