"""Drag teaching on the Dobot Nova 2 as a LeRobot teleoperator (``--teleop.type=nova2_drag``)."""

from lerobot_teleoperator_nova2_drag.config_nova2_drag import Nova2DragConfig
from lerobot_teleoperator_nova2_drag.nova2_drag import Nova2Drag

__all__ = ["Nova2Drag", "Nova2DragConfig"]
