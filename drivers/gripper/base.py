"""What every gripper driver reports, and the errors the gripper worker catches."""

from __future__ import annotations

from dataclasses import dataclass


class GripperTimeout(TimeoutError):
    """The gripper did not answer (SDO, set-point acknowledge, status PDO or heartbeat) in time."""


class GripperFault(RuntimeError):
    """The gripper reported a fault (statusword fault bit, EMCY) or left its operating state."""


class GripperSetupError(ConnectionError):
    """The gripper could not be brought up as its EDS and the config describe."""


@dataclass(frozen=True)
class GripperStatus:
    position: float  # 0 closed .. 1 fully open, a fraction of the stroke
    force: float  # 0..1 of the rated force
    moving: bool
    holding: bool  # stopped on an object at the force limit
    fault: bool
    state: str  # the device's state, e.g. CiA 402 "OPERATION ENABLED"
    received_ns: int  # time.monotonic_ns() when the status arrived
