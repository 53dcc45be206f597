"""The runtime: connecting the hardware, observing it, and conducting an episode over the servo core.

What is outside the runtime (``plugins/``, ``calibration/``) uses it through the names below; the
layering test (tests/test_layers.py) holds that.
"""

from app.runtime.action_stream import ActionStream
from app.runtime.episode import EpisodeRunner, Hardware, arm_state_at, connect_hardware, state_vector
from app.runtime.session import SimWorld
from app.servo.loop import BRAKE_TIMEOUT_S

__all__ = [
    "BRAKE_TIMEOUT_S",
    "ActionStream",
    "EpisodeRunner",
    "Hardware",
    "SimWorld",
    "arm_state_at",
    "connect_hardware",
    "state_vector",
]
