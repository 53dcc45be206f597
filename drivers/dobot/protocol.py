"""The Dobot TCP/IP protocol (V3 / V4 firmware): feedback packet, command text, replies, errors.

Degrees and millimetres exist only here: command builders take radians and metres and the
driver converts what it reads back. Facts: ../shared/reference/dobot-nova2.md.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

PACKET_SIZE = 1440
TEST_VALUE = 0x0123456789ABCDEF
NOVA2_ROBOT_TYPE = 101
NOT_TCP_MODE_TEXT = "Control Mode Is Not Tcp"

# Robot modes (RobotMode; feedback offset 24).
MODE_INIT, MODE_BRAKE_OPEN, MODE_POWEROFF, MODE_DISABLED, MODE_ENABLE = 1, 2, 3, 4, 5
MODE_BACKDRIVE, MODE_RUNNING, MODE_SINGLE_MOVE, MODE_ERROR, MODE_PAUSE, MODE_COLLISION = 6, 7, 8, 9, 10, 11
MODE_NAMES = {
    1: "INIT", 2: "BRAKE_OPEN", 3: "POWEROFF", 4: "DISABLED", 5: "ENABLE", 6: "BACKDRIVE",
    7: "RUNNING", 8: "SINGLE_MOVE", 9: "ERROR", 10: "PAUSE", 11: "COLLISION",
}  # fmt: skip

_F6 = ("<f8", (6,))
# (name, offset, format): the reference's table, field by field.
FEEDBACK_FIELDS = [
    ("MessageSize", 0, "<u2"),
    ("DigitalInputs", 8, "<u8"),
    ("DigitalOutputs", 16, "<u8"),
    ("RobotMode", 24, "<u8"),
    ("TimeStamp", 32, "<u8"),
    ("RunTime", 40, "<u8"),
    ("TestValue", 48, "<u8"),
    ("SpeedScaling", 64, "<f8"),
    ("VRobot", 88, "<f8"),
    ("IRobot", 96, "<f8"),
    ("ProgramState", 104, "<f8"),
    ("SafetyIOIn", 112, "<u2"),
    ("SafetyIOOut", 114, "<u2"),
    ("QTarget", 192, _F6),
    ("QDTarget", 240, _F6),
    ("QDDTarget", 288, _F6),
    ("ITarget", 336, _F6),
    ("MTarget", 384, _F6),
    ("QActual", 432, _F6),
    ("QDActual", 480, _F6),
    ("IActual", 528, _F6),
    ("ActualTCPForce", 576, _F6),
    ("ToolVectorActual", 624, _F6),
    ("TCPSpeedActual", 672, _F6),
    ("TCPForce", 720, _F6),
    ("ToolVectorTarget", 768, _F6),
    ("TCPSpeedTarget", 816, _F6),
    ("MotorTemperatures", 864, _F6),
    ("JointModes", 912, _F6),
    ("VActual", 960, _F6),
    ("HandType", 1008, ("i1", (4,))),
    ("User", 1012, "i1"),
    ("Tool", 1013, "i1"),
    ("RunQueuedCmd", 1014, "i1"),
    ("PauseCmdFlag", 1015, "i1"),
    ("VelocityRatio", 1016, "i1"),
    ("AccelerationRatio", 1017, "i1"),
    ("XYZVelocityRatio", 1019, "i1"),
    ("RVelocityRatio", 1020, "i1"),
    ("XYZAccelerationRatio", 1021, "i1"),
    ("RAccelerationRatio", 1022, "i1"),
    ("BrakeStatus", 1025, "i1"),
    ("EnableStatus", 1026, "i1"),
    ("DragStatus", 1027, "i1"),
    ("RunningStatus", 1028, "i1"),
    ("ErrorStatus", 1029, "i1"),
    ("JogStatusCR", 1030, "i1"),
    ("CRRobotType", 1031, "i1"),
    ("DragButtonSignal", 1032, "i1"),
    ("EnableButtonSignal", 1033, "i1"),
    ("RecordButtonSignal", 1034, "i1"),
    ("ReappearButtonSignal", 1035, "i1"),
    ("JawButtonSignal", 1036, "i1"),
    ("SixForceOnline", 1037, "i1"),
    ("CollisionState", 1038, "i1"),
    ("ArmApproachState", 1039, "i1"),
    ("J4ApproachState", 1040, "i1"),
    ("J5ApproachState", 1041, "i1"),
    ("J6ApproachState", 1042, "i1"),
    ("VibrationDisZ", 1104, "<f8"),
    ("CurrentCommandId", 1112, "<u8"),
    ("MActual", 1120, _F6),
    ("Load", 1168, "<f8"),
    ("CenterX", 1176, "<f8"),
    ("CenterY", 1184, "<f8"),
    ("CenterZ", 1192, "<f8"),
    ("UserValue", 1200, _F6),
    ("ToolValue", 1248, _F6),
    ("SixForceValue", 1304, _F6),
    ("TargetQuaternion", 1352, ("<f8", (4,))),
    ("ActualQuaternion", 1384, ("<f8", (4,))),
    ("AutoManualMode", 1416, "<u2"),
    ("ExportStatus", 1418, "<u2"),
    ("SafetyState", 1420, "u1"),
]

FEEDBACK_DTYPE = np.dtype(
    {
        "names": [f[0] for f in FEEDBACK_FIELDS],
        "formats": [f[2] for f in FEEDBACK_FIELDS],
        "offsets": [f[1] for f in FEEDBACK_FIELDS],
        "itemsize": PACKET_SIZE,
    }
)

# SafetyState bits (active-low in the reference: a cleared bit means the condition is present).
SAFETY_ESTOP_BIT = 0
SAFETY_PROTECTIVE_STOP_BIT = 1


class ProtocolError(ValueError):
    """Bytes that are not a valid feedback packet or reply."""


class DobotError(RuntimeError):
    """A reply with a non-zero ErrorID: what failed and the controller's code."""

    def __init__(self, message: str, code: int, command: str = ""):
        super().__init__(f"{message} (ErrorID {code}{', ' + command if command else ''})")
        self.code = code
        self.command = command


class CommandFailedError(DobotError):
    pass


class QueueFullError(DobotError):
    pass


class RobotAlarmError(DobotError):
    pass


class EmergencyStopError(DobotError):
    pass


class PoweredOffError(DobotError):
    pass


class ScriptStateError(DobotError):
    pass


class UnknownCommandError(DobotError):
    pass


class ParameterCountError(DobotError):
    pass


class ParameterError(DobotError):
    """Parameter ``index`` (1-based) of wrong type or out of range; ``optional`` for key=value ones."""

    def __init__(self, message: str, code: int, command: str, index: int, optional: bool, kind: str):
        super().__init__(message, code, command)
        self.index, self.optional, self.kind = index, optional, kind


class NotTcpModeError(DobotError):
    def __init__(self, command: str = ""):
        super().__init__("controller is not in TCP/IP control mode: switch it to TCP in DobotStudio", 0, command)


QUEUED_COMMANDS = ("servoj", "movj", "movl", "joint", "movjio", "movlio")


def error_for(code: int, command: str) -> DobotError:
    name = command.split("(", 1)[0].strip().lower()
    if code == -1:
        if name in QUEUED_COMMANDS:
            return QueueFullError("motion queue full (64 commands) or command failed", code, command)
        return CommandFailedError("command failed", code, command)
    fixed = {
        -2: (RobotAlarmError, "robot in alarm: clear the error first"),
        -3: (EmergencyStopError, "emergency stop active"),
        -4: (PoweredOffError, "robot powered off"),
        -5: (ScriptStateError, "a script is running"),
        -7: (ScriptStateError, "a script is paused"),
        -10000: (UnknownCommandError, "unknown command"),
        -20000: (ParameterCountError, "wrong parameter count"),
    }
    if code in fixed:
        cls, text = fixed[code]
        return cls(text, code, command)
    for base, optional, kind in ((-30000, False, "type"), (-40000, False, "range"), (-50000, True, "type"),
                                 (-60000, True, "range")):  # fmt: skip
        index = base - code
        if 0 < index < 10000:
            which = "optional" if optional else "required"
            problem = "wrong type" if kind == "type" else "out of range"
            return ParameterError(f"{which} parameter {index} {problem}", code, command, index, optional, kind)
    return CommandFailedError("command failed", code, command)


# --------------------------------------------------------------------------------------------
# Feedback packets


def parse_packet(data: bytes) -> np.void:
    """One validated 1440-byte feedback packet as a record of FEEDBACK_DTYPE."""
    if len(data) != PACKET_SIZE:
        raise ProtocolError(f"feedback packet is {len(data)} bytes, expected {PACKET_SIZE}")
    record = np.frombuffer(data, dtype=FEEDBACK_DTYPE, count=1)[0]
    if int(record["MessageSize"]) != PACKET_SIZE:
        raise ProtocolError(f"feedback MessageSize is {int(record['MessageSize'])}, expected {PACKET_SIZE}")
    if int(record["TestValue"]) != TEST_VALUE:
        raise ProtocolError(f"feedback TestValue is {int(record['TestValue']):#x}, expected {TEST_VALUE:#x}")
    return record


def empty_packet() -> np.ndarray:
    """A zeroed packet (array of one record) with MessageSize, TestValue and the Nova 2 type set."""
    packet = np.zeros(1, dtype=FEEDBACK_DTYPE)
    packet["MessageSize"] = PACKET_SIZE
    packet["TestValue"] = TEST_VALUE
    packet["CRRobotType"] = NOVA2_ROBOT_TYPE
    packet["SafetyState"] = 0xFF  # active-low: every bit set means no stop condition
    return packet


# --------------------------------------------------------------------------------------------
# Commands (radians and metres in, degrees and millimetres on the wire)


def _num(x: float) -> str:
    if not math.isfinite(x):
        raise ValueError(f"non-finite value {x} in a command")
    text = f"{x:.4f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def _degrees(q_rad: Sequence[float]) -> list[str]:
    if len(q_rad) != 6:
        raise ValueError(f"expected 6 joint values, got {len(q_rad)}")
    return [_num(math.degrees(v)) for v in q_rad]


def servo_j(q_rad: Sequence[float], t_s: float, aheadtime: float, gain: float, firmware: str = "v4") -> str:
    ahead_key = "lookahead_time" if firmware == "v3" else "aheadtime"
    joints = ",".join(_degrees(q_rad))
    return f"ServoJ({joints},t={_num(t_s)},{ahead_key}={_num(aheadtime)},gain={_num(gain)})"


def mov_j(q_rad: Sequence[float], acceleration_pct: int = 20, velocity_pct: int = 20) -> str:
    return f"MovJ(joint={{{','.join(_degrees(q_rad))}}},a={int(acceleration_pct)},v={int(velocity_pct)})"


def enable_robot(load_kg: float | None = None, center_m: Sequence[float] | None = None) -> str:
    if load_kg is None:
        return "EnableRobot()"
    cx, cy, cz = (_num(c * 1000.0) for c in (center_m or (0.0, 0.0, 0.0)))
    return f"EnableRobot({_num(load_kg)},{cx},{cy},{cz})"


def simple(name: str, *args: float | int | str) -> str:
    return f"{name}({','.join(_num(a) if isinstance(a, float) else str(a) for a in args)})"


# --------------------------------------------------------------------------------------------
# Replies


@dataclass(frozen=True)
class Reply:
    code: int
    values: list  # parsed from the braces (numbers, nested lists), [] when empty
    raw_values: str
    command: str  # the echo after the braces, without the trailing ';'
    not_tcp: bool = False

    def raise_for_error(self, sent: str = "") -> Reply:
        if self.not_tcp:
            raise NotTcpModeError(sent or self.command)
        if self.code != 0:
            raise error_for(self.code, sent or self.command)
        return self


_REPLY = re.compile(r"^\s*(-?\d+)\s*,\s*\{(.*?)\}\s*,\s*(.*)$", re.DOTALL)


def _parse_values(text: str) -> list:
    text = text.strip()
    if not text:
        return []
    try:
        return json.loads(f"[{text.replace('{', '[').replace('}', ']')}]")
    except json.JSONDecodeError:
        return [text]


def parse_reply(text: str) -> Reply:
    """One reply, e.g. ``0,{5},RobotMode();`` (the trailing ';' optional)."""
    body = text.strip()
    if body.startswith(NOT_TCP_MODE_TEXT):
        return Reply(0, [], "", body, not_tcp=True)
    if body.endswith(";"):
        body = body[:-1]
    m = _REPLY.match(body)
    if not m:
        raise ProtocolError(f"malformed reply {text[:80]!r}")
    return Reply(int(m.group(1)), _parse_values(m.group(2)), m.group(2), m.group(3).strip())


class ReplyReader:
    """Frames replies from a byte stream: several in one read, one split across reads."""

    MAX_REPLY_BYTES = 64 * 1024

    def __init__(self):
        self._buffer = ""

    def feed(self, data: bytes) -> list[Reply]:
        try:
            self._buffer += data.decode("ascii")
        except UnicodeDecodeError as exc:
            self._buffer = ""
            raise ProtocolError(f"non-ASCII bytes in a reply: {exc.reason}") from None
        replies = []
        while True:
            stripped = self._buffer.lstrip()
            if stripped.startswith(NOT_TCP_MODE_TEXT):
                rest = stripped[len(NOT_TCP_MODE_TEXT) :]
                rest = rest[1:] if rest[:1] == ";" else rest
                self._buffer = rest
                replies.append(Reply(0, [], "", NOT_TCP_MODE_TEXT, not_tcp=True))
                continue
            # The reply ends at the ';' after the echoed command's closing parenthesis.
            end = _reply_end(stripped)
            if end < 0:
                if len(stripped) > self.MAX_REPLY_BYTES:
                    self._buffer = ""
                    raise ProtocolError("reply longer than 64 KiB without a terminating ';'")
                self._buffer = stripped
                return replies
            self._buffer = stripped[end + 1 :]
            replies.append(parse_reply(stripped[: end + 1]))


def _reply_end(text: str) -> int:
    depth = 0
    for i, ch in enumerate(text):
        if ch in "({[":
            depth += 1
        elif ch in ")}]":
            depth -= 1
        elif ch == ";" and depth <= 0:
            return i
    return -1


def parse_command(text: str) -> tuple[str, list[str], dict[str, str]]:
    """``Name(a,b,key=value)`` -> (name, positional, keyword); braces kept together (the mock's parser)."""
    text = text.strip().rstrip(";")
    m = re.match(r"^([A-Za-z][A-Za-z0-9]*)\s*\((.*)\)$", text, re.DOTALL)
    if not m:
        raise ProtocolError(f"malformed command {text[:80]!r}")
    args, depth, current = [], 0, ""
    for ch in m.group(2):
        if ch in "{[(":
            depth += 1
        elif ch in "}])":
            depth -= 1
        if ch == "," and depth == 0:
            args.append(current.strip())
            current = ""
        else:
            current += ch
    if current.strip():
        args.append(current.strip())
    positional, keyword = [], {}
    for a in args:
        key, sep, value = a.partition("=")
        if sep and re.fullmatch(r"[A-Za-z_]\w*", key.strip()):
            keyword[key.strip().lower()] = value.strip()
        else:
            positional.append(a)
    return m.group(1), positional, keyword
