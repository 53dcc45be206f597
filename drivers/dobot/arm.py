"""NovaArm: the Nova 2 over its dashboard and feedback clients, in SI units.

State comes from the feedback stream (joint positions and velocities in rad, tool pose, mode,
error, collision and E-stop flags, queue lag); commands go through the dashboard client
(V4: port 29999 for everything; V3: motion on 30003 with ``lookahead_time``).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from drivers.dobot import protocol as p
from drivers.dobot.config import MIN_SERVO_PERIOD_S, RobotConfig
from drivers.dobot.dashboard import DashboardClient
from drivers.dobot.feedback import FeedbackClient

STOP_DELIVERY_S = 3.0  # how long a Stop() is worth waiting and reconnecting for
_RAD_PER_DEG = np.pi / 180.0


class QueueLagError(RuntimeError):
    """The controller's motion queue fell too far behind the ServoJ commands sent."""


class StaleFeedbackError(RuntimeError):
    """No valid feedback packet within the staleness limit."""


@dataclass(frozen=True)
class ArmState:
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    q_target_rad: np.ndarray
    tool_position_m: np.ndarray
    tool_rpy_rad: np.ndarray
    mode: int
    error: bool
    collision: bool
    estop: bool
    enabled: bool
    protective_stop: bool
    current_command_id: int
    timestamp_ms: int
    received_ns: int

    @property
    def mode_name(self) -> str:
        return p.MODE_NAMES.get(self.mode, f"UNKNOWN({self.mode})")


def state_from_packet(record, received_ns: int) -> ArmState:
    # One multiplication per field (the packet's float64 degrees become fresh radian arrays): this runs every tick.
    tool = record["ToolVectorActual"]
    safety = int(record["SafetyState"])
    mode = int(record["RobotMode"])
    return ArmState(
        q_rad=record["QActual"] * _RAD_PER_DEG,
        qd_rad_s=record["QDActual"] * _RAD_PER_DEG,
        q_target_rad=record["QTarget"] * _RAD_PER_DEG,
        tool_position_m=tool[:3] * 1e-3,
        tool_rpy_rad=tool[3:] * _RAD_PER_DEG,
        mode=mode,
        error=bool(record["ErrorStatus"]) or mode in (p.MODE_ERROR, p.MODE_COLLISION),
        collision=bool(record["CollisionState"]) or mode == p.MODE_COLLISION,
        estop=not (safety >> p.SAFETY_ESTOP_BIT) & 1,  # active-low
        enabled=bool(record["EnableStatus"]),
        protective_stop=not (safety >> p.SAFETY_PROTECTIVE_STOP_BIT) & 1,
        current_command_id=int(record["CurrentCommandId"]),
        timestamp_ms=int(record["TimeStamp"]),
        received_ns=received_ns,
    )


class NovaArm:
    def __init__(self, robot: RobotConfig, stale_after_s: float = 0.024, max_queue_lag: int = 8):
        self.robot = robot
        self.max_queue_lag = max_queue_lag
        self.dashboard = DashboardClient(robot.address, robot.dashboard_port, robot.connect_timeout_s,
                                         robot.reply_timeout_s)  # fmt: skip
        self.motion = (
            DashboardClient(robot.address, robot.motion_port, robot.connect_timeout_s, robot.reply_timeout_s, "motion")
            if robot.firmware == "v3"
            else self.dashboard
        )
        self.feedback = FeedbackClient(robot.address, robot.feedback_port, stale_after_s, robot.connect_timeout_s)
        self.last_queue_id = 0
        self._sent: deque[tuple[int, int]] = deque(maxlen=256)  # (sent ns, queue id) of recent ServoJ

    # ------------------------------------------------------------ connection
    def connect(self, first_packet_timeout_s: float = 2.0) -> None:
        """Connect both clients and wait for the first valid feedback packet; motion is never resumed."""
        self.dashboard.connect()
        if self.motion is not self.dashboard:
            self.motion.connect()
        self.feedback.start()
        record = self.feedback.wait_for_packet(first_packet_timeout_s)
        if int(record["CRRobotType"]) != p.NOVA2_ROBOT_TYPE:
            raise RuntimeError(f"controller reports robot type {int(record['CRRobotType'])}, expected Nova 2 (101)")
        self.last_queue_id = int(record["CurrentCommandId"])

    def close(self) -> None:
        self.feedback.stop()
        self.dashboard.close()
        if self.motion is not self.dashboard:
            self.motion.close()

    # ------------------------------------------------------------ state
    def state(self) -> ArmState:
        stale = self.feedback.stale  # first: judging it may take in packets waiting in the socket
        record, received = self.feedback.latest()
        if self.feedback.lost_reason:
            raise ConnectionError(self.feedback.lost_reason)
        if record is None or stale:
            raise StaleFeedbackError(
                f"no valid feedback for {self.feedback.age_s():.3f} s (limit {self.feedback.stale_after_s} s)"
            )
        return state_from_packet(record, received)

    def queue_lag(self) -> int:
        """Queued commands not yet executed as of the newest packet: ids sent before that packet arrived
        minus its CurrentCommandId. Judged at the packet's time, a stalled feedback stream shows no phantom
        lag (the staleness watchdog reports it instead)."""
        record, received_ns = self.feedback.latest()
        if record is None:
            return 0
        sent = next((queue_id for sent_ns, queue_id in reversed(self._sent) if sent_ns <= received_ns), None)
        return max(0, (self.last_queue_id if sent is None else sent) - int(record["CurrentCommandId"]))

    # ------------------------------------------------------------ commands
    def enable(self, load_kg: float | None = None, center_m=None) -> None:
        self.dashboard.request(p.enable_robot(load_kg, center_m))

    def disable(self) -> None:
        self.dashboard.request("DisableRobot()")

    def clear_error(self) -> None:
        self.dashboard.request("ClearError()")

    def power_on(self) -> None:
        self.dashboard.request("PowerOn()", timeout_s=max(self.dashboard.reply_timeout_s, 15.0))

    def robot_mode(self) -> int:
        return int(self.dashboard.request("RobotMode()").values[0])

    def get_error_id(self) -> list:
        return self.dashboard.request("GetErrorID()").values[0]

    def get_angle(self) -> np.ndarray:
        return np.radians(np.asarray(self.dashboard.request("GetAngle()").values, dtype=float))

    def get_pose(self) -> tuple[np.ndarray, np.ndarray]:
        v = np.asarray(self.dashboard.request("GetPose()").values, dtype=float)
        return v[:3] / 1000.0, np.radians(v[3:])

    def servo_j(self, q_rad, t_s: float, aheadtime: float, gain: float) -> int:
        """Queue one ServoJ; returns its queue id. Raises QueueLagError when the queue falls behind."""
        minimum = MIN_SERVO_PERIOD_S[self.robot.firmware]
        if t_s < minimum:
            raise ValueError(f"ServoJ t={t_s} s is below firmware {self.robot.firmware}'s minimum {minimum} s")
        lag = self.queue_lag()
        if lag > self.max_queue_lag:
            raise QueueLagError(f"motion queue {lag} commands behind (limit {self.max_queue_lag})")
        sent_ns = time.monotonic_ns()
        reply = self.motion.request(p.servo_j(q_rad, t_s, aheadtime, gain, self.robot.firmware),
                                    self.robot.servoj_reply_timeout_s, queued=True)  # fmt: skip
        self.last_queue_id = int(reply.values[0]) if reply.values else self.last_queue_id
        self._sent.append((sent_ns, self.last_queue_id))
        return self.last_queue_id

    def mov_j(self, q_rad, acceleration_pct: int = 20, velocity_pct: int = 20) -> int:
        reply = self.motion.request(p.mov_j(q_rad, acceleration_pct, velocity_pct), queued=True)
        self.last_queue_id = int(reply.values[0]) if reply.values else self.last_queue_id
        return self.last_queue_id

    def start_drag(self) -> None:
        self.dashboard.request("StartDrag()")

    def stop_drag(self) -> None:
        self.dashboard.request("StopDrag()")

    def stop(self) -> None:
        # Stopping anyway: a slow controller's answer is worth waiting for longer than other replies.
        self.dashboard.request("Stop()", max(self.robot.reply_timeout_s, STOP_DELIVERY_S))

    def stop_reconnecting(self, within_s: float = STOP_DELIVERY_S) -> None:
        """Stop(); if the dashboard link is gone (lost, or two replies late), reconnect to deliver it, for up
        to ``within_s``. Nothing else is ever sent on the new connection: motion does not resume by itself."""
        try:
            self.stop()
            return
        except (ConnectionError, TimeoutError):
            pass
        deadline = time.monotonic() + within_s
        while True:  # the controller frees its one dashboard slot only when it notices the old socket closed
            try:
                self.dashboard.connect()
                self.stop()
                return
            except ConnectionError:  # refused, or accepted and closed at once while the slot is still held
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.02)

    def emergency_stop(self, engage: bool = True) -> None:
        self.dashboard.request(p.simple("EmergencyStop", int(engage)))

    def speed_factor(self, percent: int) -> None:
        if not 1 <= percent <= 100:
            raise ValueError(f"speed factor {percent} outside 1..100")
        self.dashboard.request(p.simple("SpeedFactor", int(percent)))

    def tool_do(self, index: int, on: bool) -> None:
        self.dashboard.request(p.simple("ToolDO", int(index), int(on)))
