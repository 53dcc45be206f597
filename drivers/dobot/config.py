"""The Nova 2 connection's typed config (the `robot:` section), beside its driver; `app.config` re-exports it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from drivers.config_fields import in_range as _check

# Smallest ServoJ `t` each firmware generation accepts (reference: dobot-nova2.md, ServoJ).
MIN_SERVO_PERIOD_S = {"v3": 0.02, "v4": 0.02, "v4.6": 0.004}

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]


@dataclass(frozen=True)
class ToolOffset:
    translation_m: Vec3 = (0.0, 0.0, 0.0)
    rotation_axis_angle_rad: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Payload:
    mass_kg: float = field(default=0.0, metadata=_check(0.0, 2.0))
    center_of_mass_m: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class RobotConfig:
    id: str = "nova2"
    address: str = "127.0.0.1"
    firmware: Literal["v3", "v4", "v4.6"] = "v4.6"
    dashboard_port: int = field(default=29999, metadata=_check(0, 65535))
    feedback_port: int = field(default=30004, metadata=_check(0, 65535))
    # V3 firmware only: motion commands (ServoJ, MovJ) go to this port.
    motion_port: int = field(default=30003, metadata=_check(0, 65535))
    connect_timeout_s: float = field(default=2.0, metadata=_check(0.0, 60.0, lo_open=True))
    reply_timeout_s: float = field(default=1.0, metadata=_check(0.0, 60.0, lo_open=True))
    # ServoJ is answered at once with its queue id: a reply later than this (a few servo periods) is a
    # fault, so a slow controller cannot hold the servo loop and its watchdogs for reply_timeout_s.
    servoj_reply_timeout_s: float = field(default=0.032, metadata=_check(0.001, 1.0))
    joint_limits_rad: tuple[tuple[float, float], ...] = (
        (-6.28, 6.28),
        (-3.14, 3.14),
        (-2.79, 2.79),
        (-6.28, 6.28),
        (-6.28, 6.28),
        (-6.28, 6.28),
    )
    max_velocity_rad_s: Vec6 = field(default=(1.57,) * 6, metadata=_check(0.0, 3.5, lo_open=True))
    max_acceleration_rad_s2: Vec6 = field(default=(4.0,) * 6, metadata=_check(0.0, 50.0, lo_open=True))
    max_jerk_rad_s3: Vec6 = field(default=(40.0,) * 6, metadata=_check(0.0, 2000.0, lo_open=True))
    # Also the ServoJ `t` sent with every command.
    servo_period_s: float = field(default=0.008, metadata=_check(0.004, 0.1))
    servoj_aheadtime: float = field(default=50.0, metadata=_check(20.0, 100.0))
    servoj_gain: float = field(default=500.0, metadata=_check(200.0, 1000.0))
    home_joints_rad: Vec6 = (0.0, 0.0, -1.5707963267948966, 0.0, 1.5707963267948966, 0.0)
    tool_offset: ToolOffset = ToolOffset()
    payload: Payload = Payload()
