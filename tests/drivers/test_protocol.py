"""The protocol against the reference's literal numbers and strings (not against the mock)."""

import math
import struct

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.dobot import protocol as p

# Offsets copied from the reference table (../shared/reference/dobot-nova2.md), not from the code.
REFERENCE_OFFSETS = {
    "MessageSize": 0, "DigitalInputs": 8, "DigitalOutputs": 16, "RobotMode": 24, "TimeStamp": 32, "RunTime": 40,
    "TestValue": 48, "SpeedScaling": 64, "VRobot": 88, "IRobot": 96, "ProgramState": 104, "SafetyIOIn": 112,
    "SafetyIOOut": 114, "QTarget": 192, "QDTarget": 240, "QDDTarget": 288, "ITarget": 336, "MTarget": 384,
    "QActual": 432, "QDActual": 480, "IActual": 528, "ActualTCPForce": 576, "ToolVectorActual": 624,
    "TCPSpeedActual": 672, "TCPForce": 720, "ToolVectorTarget": 768, "TCPSpeedTarget": 816,
    "MotorTemperatures": 864, "JointModes": 912, "VActual": 960, "HandType": 1008, "User": 1012, "Tool": 1013,
    "RunQueuedCmd": 1014, "PauseCmdFlag": 1015, "VelocityRatio": 1016, "AccelerationRatio": 1017,
    "XYZVelocityRatio": 1019, "RVelocityRatio": 1020, "XYZAccelerationRatio": 1021, "RAccelerationRatio": 1022,
    "BrakeStatus": 1025, "EnableStatus": 1026, "DragStatus": 1027, "RunningStatus": 1028, "ErrorStatus": 1029,
    "JogStatusCR": 1030, "CRRobotType": 1031, "SixForceOnline": 1037, "CollisionState": 1038,
    "ArmApproachState": 1039, "J4ApproachState": 1040, "J5ApproachState": 1041, "J6ApproachState": 1042,
    "VibrationDisZ": 1104, "CurrentCommandId": 1112, "MActual": 1120, "Load": 1168, "CenterX": 1176,
    "CenterY": 1184, "CenterZ": 1192, "UserValue": 1200, "ToolValue": 1248, "SixForceValue": 1304,
    "TargetQuaternion": 1352, "ActualQuaternion": 1384, "AutoManualMode": 1416, "ExportStatus": 1418,
    "SafetyState": 1420,
}  # fmt: skip


def test_dtype_offsets_equal_the_reference_table():
    assert p.FEEDBACK_DTYPE.itemsize == 1440
    for name, offset in REFERENCE_OFFSETS.items():
        assert p.FEEDBACK_DTYPE.fields[name][1] == offset, name
    assert p.FEEDBACK_DTYPE.fields["QActual"][0].shape == (6,)


def golden_packet() -> bytes:
    """Built field by field with struct, independently of the dtype."""
    buf = bytearray(1440)
    struct.pack_into("<H", buf, 0, 1440)
    struct.pack_into("<Q", buf, 24, 5)  # RobotMode ENABLE
    struct.pack_into("<Q", buf, 32, 1_765_000_000_123)  # TimeStamp ms
    struct.pack_into("<Q", buf, 48, 0x0123456789ABCDEF)
    struct.pack_into("<6d", buf, 432, 10.0, -20.0, 30.5, 0.0, 90.0, -180.0)  # QActual deg
    struct.pack_into("<6d", buf, 624, 300.0, -50.0, 400.0, 180.0, 0.0, 90.0)  # ToolVectorActual mm, deg
    struct.pack_into("<b", buf, 1029, 1)  # ErrorStatus
    struct.pack_into("<b", buf, 1031, 101)  # CRRobotType Nova 2
    struct.pack_into("<b", buf, 1038, 1)  # CollisionState
    struct.pack_into("<Q", buf, 1112, 4242)  # CurrentCommandId
    struct.pack_into("<B", buf, 1420, 0b11111110)  # E-stop bit cleared (active-low)
    return bytes(buf)


def test_golden_packet_parses_to_the_right_values():
    r = p.parse_packet(golden_packet())
    assert int(r["RobotMode"]) == 5 and int(r["TimeStamp"]) == 1_765_000_000_123
    assert r["QActual"].tolist() == [10.0, -20.0, 30.5, 0.0, 90.0, -180.0]
    assert r["ToolVectorActual"].tolist() == [300.0, -50.0, 400.0, 180.0, 0.0, 90.0]
    assert int(r["ErrorStatus"]) == 1 and int(r["CRRobotType"]) == 101 and int(r["CollisionState"]) == 1
    assert int(r["CurrentCommandId"]) == 4242 and int(r["SafetyState"]) == 0b11111110


def test_packet_validation():
    good = bytearray(golden_packet())
    with pytest.raises(p.ProtocolError, match="1439 bytes"):
        p.parse_packet(bytes(good[:-1]))
    bad_size = bytearray(good)
    struct.pack_into("<H", bad_size, 0, 1000)
    with pytest.raises(p.ProtocolError, match="MessageSize is 1000"):
        p.parse_packet(bytes(bad_size))
    bad_test = bytearray(good)
    struct.pack_into("<Q", bad_test, 48, 1)
    with pytest.raises(p.ProtocolError, match="TestValue"):
        p.parse_packet(bytes(bad_test))
    built = p.empty_packet()
    assert p.parse_packet(built.tobytes())["CRRobotType"] == 101


def test_command_strings_are_literal():
    q = [math.radians(v) for v in (10, -20, 30.5, 0, 90, -180)]
    assert p.servo_j(q, 0.008, 50, 500) == "ServoJ(10,-20,30.5,0,90,-180,t=0.008,aheadtime=50,gain=500)"
    assert p.servo_j(q, 0.02, 20, 1000, firmware="v3") == (
        "ServoJ(10,-20,30.5,0,90,-180,t=0.02,lookahead_time=20,gain=1000)"
    )
    assert p.mov_j(q) == "MovJ(joint={10,-20,30.5,0,90,-180},a=20,v=20)"
    assert p.enable_robot() == "EnableRobot()"
    assert p.enable_robot(0.5, (0.0, 0.01, 0.06)) == "EnableRobot(0.5,0,10,60)"
    assert p.simple("SpeedFactor", 50) == "SpeedFactor(50)"
    assert p.simple("EmergencyStop", 1) == "EmergencyStop(1)"
    with pytest.raises(ValueError, match="non-finite"):
        p.servo_j([float("nan")] * 6, 0.008, 50, 500)


def test_replies_parse_merged_split_and_not_tcp():
    r = p.parse_reply("0,{5},RobotMode();")
    assert (r.code, r.values, r.command) == (0, [5], "RobotMode()")
    err = p.parse_reply("0,{[[],[],[],[],[],[],[]]},GetErrorID();")
    assert err.values == [[[], [], [], [], [], [], []]]
    reader = p.ReplyReader()
    out = reader.feed(b"0,{1},ServoJ(1,2,3,4,5,6,t=0.008);0,{},ClearError();-1,{},MovJ(jo")
    assert [x.command for x in out] == ["ServoJ(1,2,3,4,5,6,t=0.008)", "ClearError()"]
    assert out[0].values == [1]
    rest = reader.feed(b"int={0,0,0,0,0,0});")
    assert rest[0].code == -1 and rest[0].command == "MovJ(joint={0,0,0,0,0,0})"
    not_tcp = reader.feed(b"Control Mode Is Not Tcp")
    assert not_tcp[0].not_tcp
    with pytest.raises(p.NotTcpModeError, match="TCP"):
        not_tcp[0].raise_for_error("RobotMode()")


@pytest.mark.parametrize(
    "code, command, cls, text",
    [
        (-1, "ServoJ(0,0,0,0,0,0)", p.QueueFullError, "queue full"),
        (-1, "ClearError()", p.CommandFailedError, "failed"),
        (-2, "EnableRobot()", p.RobotAlarmError, "alarm"),
        (-3, "ServoJ()", p.EmergencyStopError, "emergency stop"),
        (-4, "EnableRobot()", p.PoweredOffError, "powered off"),
        (-10000, "Foo()", p.UnknownCommandError, "unknown command"),
        (-20000, "SpeedFactor()", p.ParameterCountError, "parameter count"),
        (-30002, "ServoJ(a)", p.ParameterError, "required parameter 2 wrong type"),
        (-40001, "SpeedFactor(500)", p.ParameterError, "required parameter 1 out of range"),
        (-50001, "ServoJ(t=x)", p.ParameterError, "optional parameter 1 wrong type"),
        (-60001, "ServoJ(t=0.001)", p.ParameterError, "optional parameter 1 out of range"),
    ],
)
def test_error_codes_map_to_exceptions(code, command, cls, text):
    with pytest.raises(cls, match=text):
        p.Reply(code, [], "", command).raise_for_error(command)


def test_parse_command():
    assert p.parse_command("MovJ(joint={1,2,3,4,5,6},a=20,v=50)") == (
        "MovJ",
        [],
        {"joint": "{1,2,3,4,5,6}", "a": "20", "v": "50"},
    )
    name, pos, kw = p.parse_command("ServoJ(1,2,3,4,5,6,t=0.1,aheadtime=50)")
    assert name == "ServoJ" and pos == ["1", "2", "3", "4", "5", "6"] and kw == {"t": "0.1", "aheadtime": "50"}


@given(st.binary(max_size=3000))
def test_random_bytes_only_raise_protocol_errors(data):
    try:
        p.parse_packet(data)
    except p.ProtocolError:
        pass
    reader = p.ReplyReader()
    try:
        reader.feed(data)
    except p.ProtocolError:
        pass


@given(st.text(max_size=300))
def test_random_text_replies_only_raise_protocol_errors(text):
    try:
        p.ReplyReader().feed(text.encode("utf-8"))
    except p.ProtocolError:
        pass
    try:
        p.parse_command(text)
    except p.ProtocolError:
        pass


def test_packet_round_trip_through_dtype():
    packet = p.empty_packet()
    packet["QActual"] = np.arange(6)
    assert p.parse_packet(packet.tobytes())["QActual"].tolist() == [0, 1, 2, 3, 4, 5]
