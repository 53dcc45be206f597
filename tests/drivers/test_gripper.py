"""The CiA 402 gripper driver against the mock's CiA 402 node, on python-can virtual buses only."""

import dataclasses
import time
import uuid

import can
import pytest

from app.cli import main
from app.commands.doctor import check_canopen_gripper, state_of
from app.config import CONFIG_DIR, ConfigError, load_config
from app.runtime.gripper_factory import open_gripper
from app.runtime.gripper_worker import GripperWorker
from drivers.gripper.base import GripperFault, GripperSetupError, GripperTimeout
from drivers.gripper.cia402 import Cia402Gripper, describe_error, scan
from drivers.mock.gripper import MockCia402Gripper

HEARTBEAT_TIMEOUT_S = 0.3


@pytest.fixture
def cfg():
    base = load_config(CONFIG_DIR / "sim.yaml").gripper
    canopen = dataclasses.replace(base.canopen, heartbeat_period_s=0.05, heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S)
    return dataclasses.replace(base, can_channel=f"test-{uuid.uuid4().hex[:8]}", reply_timeout_s=0.3, canopen=canopen)


@pytest.fixture
def sim(cfg):
    with MockCia402Gripper(cfg.can_channel, cfg.node_id, cfg.eds_path()) as node:
        yield node


@pytest.fixture
def gripper(cfg, sim):
    g = Cia402Gripper(cfg)
    yield g
    g.close()


def wait_until_at_rest(gripper, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while (status := gripper.status()).moving:
        assert time.monotonic() < deadline, f"still moving: {status}"
        time.sleep(0.01)
    return status


def test_bring_up_enables_from_switch_on_disabled(gripper, sim):
    assert sim.nmt_state == "OPERATIONAL" and sim.node.sdo[0x6060].raw == 1  # profile position
    assert sim.node.sdo[0x1017].raw == 50  # heartbeat_period_s written by SDO
    assert gripper.node.state == "SWITCH ON DISABLED" and sim.state == "SWITCH ON DISABLED"
    gripper.enable()
    assert gripper.node.state == "OPERATION ENABLED" and sim.state == "OPERATION ENABLED"
    assert (gripper.closed_raw, gripper.open_raw) == (0, 85000)  # 0x607D of the shipped EDS
    status = gripper.status()
    assert status.position == pytest.approx(1.0) and not status.moving and not status.fault


def test_mock_state_machine_follows_canopens_402_master(gripper, sim):
    # canopen's BaseNode402 picks each controlword; the mock must end in the state it asked for
    for target in ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "SWITCHED ON", "READY TO SWITCH ON",
                   "SWITCH ON DISABLED", "OPERATION ENABLED", "QUICK STOP ACTIVE", "OPERATION ENABLED"):  # fmt: skip
        gripper.node.state = target
        assert sim.state == target and gripper.node.state == target


def test_close_and_open_at_finite_speed(gripper, sim):
    gripper.enable()
    started = time.monotonic()
    acknowledged = gripper.move(0.0, speed=0.5)
    assert acknowledged.moving
    assert sim.node.sdo[0x6081].raw == 100000  # half of 0x607F, carried by RPDO2
    closed = wait_until_at_rest(gripper)
    took = time.monotonic() - started
    assert closed.position == pytest.approx(0.0, abs=1e-3) and not closed.holding
    assert took >= 0.8 * 85000 / 100000  # the stroke at the profile velocity, not a jump
    gripper.move(1.0)
    assert wait_until_at_rest(gripper).position == pytest.approx(1.0, abs=1e-3)


def test_close_on_an_object_holds_it_at_the_force_limit(gripper, sim):
    gripper.enable()
    sim.place_object(40000)
    gripper.move(0.0, force=0.3)
    held = wait_until_at_rest(gripper)
    assert held.holding and not held.moving
    assert held.position == pytest.approx(40000 / 85000, abs=1e-3)
    assert held.force == pytest.approx(0.3) and sim.node.sdo[0x6072].raw == 300
    gripper.move(1.0)  # opening lets go
    assert not wait_until_at_rest(gripper).holding


def test_back_to_back_set_points_are_each_acknowledged(gripper, sim):
    gripper.enable()
    for target in (0.2, 0.8, 0.4, 0.6, 0.5):  # the worker's pattern: a new target before the last is reached
        assert gripper.move(target).state == "OPERATION ENABLED"
    assert wait_until_at_rest(gripper).position == pytest.approx(0.5, abs=1e-3)


def test_open_gripper_runs_the_configured_gripper_in_its_worker(cfg):
    worker, simulated = open_gripper(cfg, arm=None)
    try:
        assert simulated is not None and simulated.state == "OPERATION ENABLED"
        worker.set_target(0.0)
        deadline = time.monotonic() + 3.0
        while worker.position > 1e-3 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert worker.position == pytest.approx(0.0, abs=1e-3) and worker.error is None
    finally:
        worker.stop()
        worker.gripper.close()
        simulated.stop()
    assert open_gripper(dataclasses.replace(cfg, kind="none"), arm=None) == (None, None)


def test_commands_use_pdos_only(cfg, gripper, sim):
    gripper.enable()
    listener = can.Bus(interface="virtual", channel=cfg.can_channel)
    try:
        gripper.move(0.5)
        wait_until_at_rest(gripper)
        gripper.move(0.6)
        frames = []
        until = time.monotonic() + 0.1
        while time.monotonic() < until:
            if (msg := listener.recv(timeout=0.01)) is not None:
                frames.append(msg.arbitration_id)
    finally:
        listener.shutdown()
    assert 0x201 in frames and 0x181 in frames  # RPDO1 and TPDO1
    assert not [f for f in frames if f in (0x601, 0x581)], "an SDO during commands"


def test_fault_and_fault_reset(gripper, sim):
    gripper.enable()
    sim.inject_fault(0x7121)
    time.sleep(0.05)
    with pytest.raises(GripperFault, match="0x7121 motor blocked"):
        gripper.status()
    assert gripper.node.state == "FAULT"
    gripper.reset_fault()
    assert gripper.node.state == "OPERATION ENABLED" and sim.error_code == 0
    assert not gripper.status().fault


def test_second_bring_up_of_a_node_left_operational_and_enabled(cfg, gripper, sim):
    gripper.enable()
    gripper.move(0.3)
    wait_until_at_rest(gripper)
    gripper.close()
    assert sim.nmt_state == "OPERATIONAL" and sim.state == "OPERATION ENABLED"
    again = Cia402Gripper(cfg)  # PDO parameters go through PRE-OPERATIONAL again
    try:
        again.enable()
        assert again.status().position == pytest.approx(0.3, abs=1e-3)
        again.move(0.6)
        assert wait_until_at_rest(again).position == pytest.approx(0.6, abs=1e-3)
    finally:
        again.close()


def test_node_in_fault_at_start_names_the_code_and_is_reset(cfg, sim):
    sim.inject_fault(0x5530)
    gripper = Cia402Gripper(cfg)
    try:
        with pytest.raises(GripperSetupError, match="in FAULT, 0x5530 EEPROM.*nova-uad gripper reset"):
            gripper.enable()
        gripper.reset_fault()
        assert gripper.status().state == "OPERATION ENABLED"
    finally:
        gripper.close()


def test_fault_bit_alone_reports_the_error_code(gripper, sim):
    gripper.enable()
    sim.node.emcy.send = lambda *a, **k: None  # a node that sets the fault bit and 0x603F but sends no EMCY
    sim.inject_fault(0x2310)
    time.sleep(0.05)
    with pytest.raises(GripperFault, match=r"FAULT, 0x2310 continuous over-current"):
        gripper.status()


def test_emcy_is_decoded(gripper, sim):
    gripper.enable()
    sim.node.emcy.send(0x4310, 0x09)
    time.sleep(0.05)
    with pytest.raises(GripperFault, match=r"EMCY 0x4310 excess temperature drive \(error register 0x09\)"):
        gripper.status()
    assert describe_error(0x2345) == "0x2345 current"  # unknown codes: canopen's class of the code


def test_a_fault_reaches_the_gripper_worker_with_its_code(gripper, sim):
    gripper.enable()
    worker = GripperWorker(gripper).start()
    try:
        sim.inject_fault(0x8611)
        deadline = time.monotonic() + 2.0
        while worker.error is None and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        worker.stop()
    assert worker.error is not None and "0x8611 following error" in worker.error


def test_heartbeat_loss_is_detected_within_the_timeout(gripper, sim):
    gripper.enable()
    gripper.status()
    sim.lose_heartbeat()
    lost = time.monotonic()
    with pytest.raises(GripperTimeout, match="no heartbeat for") as err:
        while time.monotonic() - lost < 3 * HEARTBEAT_TIMEOUT_S:
            gripper.status()
            time.sleep(0.01)
    detected = time.monotonic() - lost
    # the last heartbeat came at most one period before the loss
    assert HEARTBEAT_TIMEOUT_S - 0.06 <= detected <= HEARTBEAT_TIMEOUT_S + 0.05, (detected, str(err.value))


def test_bus_silence_is_reported(gripper, sim):
    gripper.enable()
    sim.silent = True
    with pytest.raises(GripperTimeout, match="no (heartbeat|status PDO) for"):
        deadline = time.monotonic() + 3 * HEARTBEAT_TIMEOUT_S
        while time.monotonic() < deadline:
            gripper.status()
            time.sleep(0.01)


def test_node_that_stays_pre_operational_is_refused(cfg, sim):
    sim.stays_pre_operational = True
    with pytest.raises(GripperSetupError, match="heartbeat reports PRE-OPERATIONAL"):
        Cia402Gripper(cfg)


def test_pdo_mapping_that_differs_from_the_eds_is_refused_in_one_line(cfg, sim):
    sim.fix_pdo_mapping(0x1A00, [0x60410010, 0x60640020])  # no torque actual value
    with pytest.raises(GripperSetupError) as err:
        Cia402Gripper(cfg)
    message = str(err.value)
    assert "\n" not in message
    assert "TxPDO1_node1 maps" in message and "0x6077:00/16] in generic_cia402_gripper.eds" in message
    assert "refused the EDS mapping" in message


def test_no_node_on_the_bus_is_one_line(cfg):
    with pytest.raises(GripperTimeout, match="no SDO answer writing 0x1017:00.*node id and bitrate"):
        Cia402Gripper(cfg)


def test_scan_lists_the_answering_node_ids(cfg):
    with MockCia402Gripper(cfg.can_channel, 5, cfg.eds_path()), MockCia402Gripper(cfg.can_channel, 9, cfg.eds_path()):
        assert scan(cfg, 0.2) == [5, 9]


def test_doctor_checks_the_node(cfg):
    checks = check_canopen_gripper(cfg, timeout_s=0.3)  # the virtual interface: the mock's node
    assert [c.name for c in checks] == [
        "gripper node 1",
        "gripper node 1 heartbeat",
        "gripper node 1 statusword",
        "gripper node 1 error register",
    ]
    assert all(c.ok for c in checks), checks
    assert "PRE-OPERATIONAL" in checks[1].detail and "SWITCH ON DISABLED" in checks[2].detail
    assert state_of(0x0218) == "FAULT"


@pytest.mark.parametrize(
    "action, expected", [("close", "open 0.000"), ("open", "open 1.000"), ("status", "open 1.000")]
)
def test_cli_drives_the_mock(capsys, cfg, action, expected):
    rc = main(["gripper", "--mock", action, "--set", f"gripper.can_channel={cfg.can_channel}"])
    out = capsys.readouterr().out
    assert rc == 0 and expected in out and "(the mock's node)" in out


def test_cli_scan(capsys, cfg):
    assert main(["gripper", "--mock", "scan", "--set", f"gripper.can_channel={cfg.can_channel}"]) == 0
    assert "node ids answering on virtual:" in capsys.readouterr().out


@pytest.mark.parametrize(
    "override, message",
    [
        ("gripper.kind=can", "gripper.kind: bad value 'can'; expected one of"),
        ("gripper.canopen.heartbeat_timeout_s=0.01", "heartbeat_timeout_s: 0.01 s must exceed heartbeat_period_s"),
        ("gripper.canopen.eds_file=missing.eds", "eds_file: .*missing.eds is not a file"),
        ("gripper.canopen.stroke_raw=[10, 10]", "stroke_raw: closed and open positions are both 10"),
        ("gripper.node_id=0", "gripper.node_id: value 0 out of range"),
    ],
)
def test_bad_gripper_config_is_one_line(override, message):
    with pytest.raises(ConfigError, match=message) as err:
        load_config(CONFIG_DIR / "sim.yaml", [override])
    assert "\n" not in str(err.value)


class _FailingGripper:
    """A gripper driver whose every call raises ``exc``."""

    def __init__(self, exc: BaseException):
        self.exc = exc

    def move(self, position):
        raise self.exc

    def status(self):
        raise self.exc


def _error_of(worker: GripperWorker, timeout_s: float = 2.0) -> str | None:
    deadline = time.monotonic() + timeout_s
    while worker.error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    return worker.error


@pytest.mark.parametrize(
    ("exc", "reason"),
    [
        (can.CanOperationError("bus-off"), "gripper: CanOperationError: bus-off"),
        (ValueError("short frame: 3 of 8 bytes\nraw 01 02 03"), "gripper: ValueError: short frame: 3 of 8 bytes"),
        (KeyError(0x6064), "gripper: KeyError: 24676"),
    ],
)
def test_any_exception_in_the_gripper_thread_reaches_the_watchdogs(exc, reason):
    worker = GripperWorker(_FailingGripper(exc)).start()
    try:
        assert _error_of(worker) == reason  # one line
    finally:
        worker.stop()


def test_bus_off_on_the_cia402_node_reaches_the_watchdogs(gripper, sim, monkeypatch):
    gripper.enable()
    worker = GripperWorker(gripper).start()

    def bus_off(*_args, **_kwargs):
        raise can.CanOperationError("Transmit failed: bus-off")

    try:
        monkeypatch.setattr(gripper.network.bus, "send", bus_off)
        worker.set_target(0.0)
        error = _error_of(worker)
    finally:
        worker.stop()
    assert error is not None and "bus-off" in error and "\n" not in error


# python-can's receive thread ends by raising the bus's error (threading prints it); the test checks the report
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_bus_that_stops_receiving_is_reported_without_a_send(gripper, sim):
    """The app's CAN interface goes away (bus-off, unplugged): python-can's receive thread ends on the error,
    and the worker reports that, not the heartbeat or status silence that follows it a timeout later."""
    gripper.enable()
    worker = GripperWorker(gripper).start()
    try:
        gripper.network.bus.shutdown()
        error = _error_of(worker)
    finally:
        worker.stop()
    assert error is not None and "CAN receive stopped: CanOperationError" in error and "\n" not in error
