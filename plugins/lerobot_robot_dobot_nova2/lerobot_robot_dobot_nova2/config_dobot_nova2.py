"""``--robot.type=dobot_nova2``: which nova-uad config to drive the arm with, and LeRobot-style overrides."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.cameras import CameraConfig
from lerobot.robots.config import RobotConfig

from app.config import CONFIG_DIR


@RobotConfig.register_subclass("dobot_nova2")
@dataclass
class DobotNova2Config(RobotConfig):
    # The nova-uad config file: joint and speed limits, workspace box, tool offset, gripper, cameras and the
    # feature mapping (what observation.state and the action hold). configs/real.yaml for the lab arm.
    config: str = str(CONFIG_DIR / "sim.yaml")
    # The controller's address and ports (unset: the config's robot.address, robot.dashboard_port, ...).
    address: str | None = None
    dashboard_port: int | None = None
    feedback_port: int | None = None
    # Further KEY=VALUE overrides of the nova-uad config, as `nova-uad --set` takes them.
    overrides: list[str] = field(default_factory=list)
    # Start the simulated controller in a child process (sim configs; a standalone `nova-uad mock` needs no flag).
    mock: bool = False
    # LeRobot cameras by observation image key (e.g. {front: {type: opencv, index_or_path: 0, width: 640,
    # height: 480, fps: 30}}); empty: the nova-uad config's cameras, as deployment sees them.
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    # Drag teaching (`--teleop.type=nova2_drag`): connect() puts the arm in drag mode (StartDrag(), after enabling
    # with the configured payload) and disconnect() takes it out; while dragging send_action commands only the
    # gripper. start_drag() / stop_drag() switch at run time (nova-uad record does, around each reset move).
    drag: bool = False
    # How long send_action waits for room when the caller runs ahead of the arm's action rate.
    send_timeout_s: float = 5.0
