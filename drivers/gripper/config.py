"""The gripper's typed config (the `gripper:` section), beside its drivers; `app.config` re-exports it."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from drivers.config_fields import in_range as _check

BUNDLED_EDS = Path(__file__).resolve().parent / "generic_cia402_gripper.eds"


@dataclass(frozen=True)
class CanopenGripperConfig:
    """A CiA 402 gripper through ``canopen``: its EDS/DCF and how the app drives it.

    Open and close are fractions of the stroke (0 closed, 1 open) between the raw positions
    ``stroke_raw`` (default: the software position limits 0x607D read from the node); speed is a
    fraction of the max profile velocity 0x607F, force a fraction of the rated torque (the
    ``force_index`` object in per mille, CiA 402's 0x6072 max torque unless the vendor names another).
    """

    eds_file: str = str(BUNDLED_EDS)  # the bundled generic EDS
    heartbeat_period_s: float = field(default=0.05, metadata=_check(0.001, 65.0))  # written to the node's 0x1017
    heartbeat_timeout_s: float = field(default=0.25, metadata=_check(0.0, 65.0, lo_open=True))
    stroke_raw: tuple[int, int] | None = None  # [closed, open] raw positions; null: 0x607D [min, max]
    speed_fraction: float = field(default=1.0, metadata=_check(0.0, 1.0, lo_open=True))
    force_fraction: float = field(default=0.5, metadata=_check(0.0, 1.0, lo_open=True))
    force_index: int = field(default=0x6072, metadata=_check(0x2000, 0x6FFF))
    holding_statusword_bit: int = field(default=11, metadata=_check(0, 15))  # set while an object is held


@dataclass(frozen=True)
class GripperConfig:
    kind: Literal["canopen", "tool_do", "none"] = "none"
    can_interface: str = "virtual"
    can_channel: str = "nova-uad-gripper"
    can_bitrate: int = field(default=1_000_000, metadata=_check(10_000, 1_000_000))
    node_id: int = field(default=1, metadata=_check(1, 127))
    # Longest wait for an SDO answer or a set-point acknowledge, and the oldest status PDO accepted.
    reply_timeout_s: float = field(default=0.1, metadata=_check(0.0, 5.0, lo_open=True))
    tool_do_index: int = field(default=1, metadata=_check(1, 2))  # kind tool_do: which tool output closes it
    canopen: CanopenGripperConfig = CanopenGripperConfig()

    def eds_path(self) -> Path:
        # relative to the cwd, as the config loader anchors a path given on the command line
        return Path(os.path.normpath(Path(self.canopen.eds_file).expanduser().absolute()))
