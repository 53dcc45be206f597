"""``--teleop.type=nova2_drag``: which nova-uad config gives the feature names, tool offset and feedback port."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.teleoperators.config import TeleoperatorConfig

from app.config import CONFIG_DIR


@TeleoperatorConfig.register_subclass("nova2_drag")
@dataclass
class Nova2DragConfig(TeleoperatorConfig):
    # The nova-uad config file: the action layout (the robot's action names), the tool offset, the controller.
    # Use the same file as --robot.config.
    config: str = str(CONFIG_DIR / "sim.yaml")
    # The controller's address and real-time feedback port (unset: the config's robot.address, robot.feedback_port).
    address: str | None = None
    feedback_port: int | None = None
    # Further KEY=VALUE overrides of the nova-uad config, as `nova-uad --set` takes them.
    overrides: list[str] = field(default_factory=list)
    # The gripper's command before the first jaw-button press (fraction open; each press toggles 1 <-> 0).
    initial_gripper: float = 1.0
    # No valid feedback packet for this long: get_action raises.
    stale_s: float = 0.2
