"""A gripper that is a CANopen CiA 402 node (drives and motion control), through ``canopen``.

Bring-up (:class:`Cia402Gripper`), SDO only here:
  1. NMT PRE-OPERATIONAL; the producer heartbeat time 0x1017 is written (an SDO that does not
     come back means no node: wrong node id, bitrate or power).
  2. The PDO mapping of the EDS/DCF is written by SDO and read back; a node that holds another
     mapping (a fixed-mapping device, a wrong EDS) is refused in one line.
  3. The stroke (0x607D software position limits, unless ``stroke_raw`` is set) and the max
     profile velocity 0x607F are read; objects the PDOs do not carry (0x6081 profile velocity,
     the force object) are written once.
  4. NMT OPERATIONAL, confirmed by the heartbeat; modes of operation 0x6060 = profile position.
  5. :meth:`enable`: ``canopen``'s ``BaseNode402`` walks the state machine to OPERATION ENABLED.

Per command, PDOs only: target position 0x607A (and speed, force) with controlword 0x6040 bit 4
(new set-point) and bit 5 (change set immediately), acknowledged by statusword bit 12; then bit 4
is cleared. Status comes from the TPDOs: statusword 0x6041, position actual value 0x6064, torque
actual value 0x6077, error code 0x603F, error register 0x1001.

Position is a fraction of the stroke: ``(raw - closed) / (open - closed)``. Faults reach the caller
as :class:`GripperFault` with the code and its meaning: the statusword fault bit (with 0x603F), an
EMCY message, and an NMT state other than OPERATIONAL; a heartbeat older than
``heartbeat_timeout_s`` or a status PDO older than ``reply_timeout_s`` is a :class:`GripperTimeout`.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import can
import canopen
from canopen.emcy import EmcyError
from canopen.nmt import NMT_STATES
from canopen.pdo import PdoMap
from canopen.profiles.p402 import BaseNode402, State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers.gripper.base import GripperFault, GripperSetupError, GripperStatus, GripperTimeout
from drivers.gripper.config import GripperConfig

CONTROLWORD, STATUSWORD = 0x6040, 0x6041
ERROR_CODE, ERROR_REGISTER = 0x603F, 0x1001
TARGET_POSITION, POSITION_ACTUAL, TORQUE_ACTUAL = 0x607A, 0x6064, 0x6077
SOFTWARE_POSITION_LIMIT, MAX_PROFILE_VELOCITY, PROFILE_VELOCITY = 0x607D, 0x607F, 0x6081
PRODUCER_HEARTBEAT_TIME = 0x1017
RATED_PER_MILLE = 1000  # torque and force objects are in per mille of the rated value

SW_FAULT = 1 << 3
SW_TARGET_REACHED = 1 << 10
SW_SETPOINT_ACK = 1 << 12
CW_NEW_SETPOINT = 1 << 4
CW_CHANGE_SET_IMMEDIATELY = 1 << 5

# Error codes of CiA 301 (table 21) and CiA 402-2 (annex) a gripper is likely to send; other codes
# are described by their class through canopen's EmcyError.
ERROR_MEANINGS = {
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x2320: "short circuit / earth leakage",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x4210: "excess temperature device",
    0x4310: "excess temperature drive",
    0x5530: "EEPROM / data storage error",
    0x6320: "parameter error",
    0x7121: "motor blocked",
    0x7300: "sensor error",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard or heartbeat error",
    0x8140: "recovered from bus off",
    0x8611: "following error",
    0x8612: "reference limit",
}


def error_meaning(code: int) -> str:
    return ERROR_MEANINGS.get(code) or EmcyError(code, 0, b"", 0.0).get_desc().lower() or "unknown"


def describe_error(code: int, register: int | None = None) -> str:
    text = f"0x{code:04X} {error_meaning(code)}"
    return text if register is None else f"{text} (error register 0x{register:02X})"


def pdo_layout(node: canopen.RemoteNode) -> dict[str, tuple]:
    """Every PDO as {name: (enabled, COB-ID, ((index, subindex, bits), ...))}."""
    return {
        pdo.name: (pdo.enabled, pdo.cob_id, tuple((v.index, v.subindex, v.length) for v in pdo.map))
        for pdo in (*node.rpdo.map.values(), *node.tpdo.map.values())
    }


def _format_layout(layout: tuple | None) -> str:
    if layout is None:
        return "nothing"
    enabled, cob_id, entries = layout
    mapped = ", ".join(f"0x{i:04X}:{s:02X}/{b}" for i, s, b in entries)
    return f"{'' if enabled else 'disabled '}COB-ID 0x{cob_id:X} [{mapped}]"


def open_network(cfg: GripperConfig) -> canopen.Network:
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05  # so that disconnect() does not wait a whole second
    try:
        network.connect(interface=cfg.can_interface, channel=cfg.can_channel, bitrate=cfg.can_bitrate)
    except (can.CanError, OSError, ValueError) as exc:
        raise GripperSetupError(f"gripper: cannot open CAN {cfg.can_interface}:{cfg.can_channel}: {exc}") from None
    return network


def load_object_dictionary(cfg: GripperConfig) -> canopen.ObjectDictionary:
    path: Path = cfg.eds_path()
    try:
        return canopen.import_od(str(path), cfg.node_id)
    except Exception as exc:  # the EDS parser raises whatever configparser or int() raise
        raise GripperSetupError(f"gripper: {path}: not a readable EDS/DCF: {exc}") from None


def scan(cfg: GripperConfig, listen_s: float) -> list[int]:
    """Node ids that answer canopen's SDO probe of every id (or send heartbeat, PDO, EMCY) within listen_s."""
    network = open_network(cfg)
    try:
        network.scanner.search()
        time.sleep(listen_s)
        return sorted(network.scanner.nodes)
    finally:
        network.disconnect()


class _ReceiveThreadWatch(can.Listener):
    """Told by python-can's receive thread of the error that ends it (the bus went off, the interface closed)."""

    def __init__(self, callbacks: list):
        self.callbacks = callbacks

    def on_message_received(self, msg: can.Message) -> None:
        pass

    def on_error(self, exc: Exception) -> None:
        for callback in list(self.callbacks):
            callback()
        raise NotImplementedError  # reported, not handled: the thread ends, as it does without this listener


class Cia402Gripper:
    """One CiA 402 gripper node; the constructor brings it up to NMT OPERATIONAL, profile position."""

    def __init__(self, cfg: GripperConfig):
        self.cfg = cfg
        self.label = f"gripper node {cfg.node_id} on {cfg.can_interface}:{cfg.can_channel}"
        self.network = open_network(cfg)
        self.node = BaseNode402(cfg.node_id, load_object_dictionary(cfg))
        self.node.sdo.RESPONSE_TIMEOUT = cfg.reply_timeout_s
        # Reading the PDO-mapped mode of operation waits for its next PDO (TPDO2, 100 ms in the EDS) for canopen's
        # 0.2 s; a config that allows its node longer replies (the sim's, for a loaded machine) allows this too.
        self.node.TIMEOUT_CHECK_TPDO = max(self.node.TIMEOUT_CHECK_TPDO, cfg.reply_timeout_s)
        self.network.add_node(self.node)
        self._bus_error_callbacks: list = []
        self.network.notifier.add_listener(_ReceiveThreadWatch(self._bus_error_callbacks))
        self._lock = threading.Lock()
        self._heartbeat_at: float | None = None  # time.monotonic() of the last heartbeat
        self._heartbeat_state: str | None = None  # the NMT state it reported
        self._status_at_ns: int | None = None  # time.monotonic_ns() of the last statusword PDO
        self._status_count = 0
        self._status_received = threading.Condition()
        self.node.nmt.add_heartbeat_callback(self._on_heartbeat)
        try:
            self._bring_up()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        try:
            self.network.disconnect()
        except (can.CanError, OSError):  # re-raised by canopen after its clean-up: the receive thread's error,
            pass  # which status() and move() have reported already

    # -- bring-up -----------------------------------------------------------------------------
    def _bring_up(self) -> None:
        c = self.cfg.canopen
        self.node.nmt.state = "PRE-OPERATIONAL"  # PDO parameters can only be written there
        self._sdo_write(PRODUCER_HEARTBEAT_TIME, 0, round(c.heartbeat_period_s * 1000))
        self._wait_for_heartbeat()
        self._configure_pdos()
        self.closed_raw, self.open_raw = c.stroke_raw or (
            self._sdo_read(SOFTWARE_POSITION_LIMIT, 1),
            self._sdo_read(SOFTWARE_POSITION_LIMIT, 2),
        )
        self.max_velocity_raw = self._sdo_read(MAX_PROFILE_VELOCITY, 0)
        for index, value in self._command_values(c.speed_fraction, c.force_fraction).items():
            if index not in self.node.rpdo_pointers:
                self._sdo_write(index, 0, value)
        self.node.nmt.state = "OPERATIONAL"
        self._wait_for_operational()
        self._wait_for_status()
        self._set_profile_position_mode()

    def _configure_pdos(self) -> None:
        """Write the EDS's PDO mapping, read back what the node holds, refuse a difference."""
        self.node.rpdo.read(from_od=True)
        self.node.tpdo.read(from_od=True)
        wanted = pdo_layout(self.node)
        refused = ""
        try:
            self.node.rpdo.save()
            self.node.tpdo.save()
        except SdoAbortedError as exc:  # a fixed mapping: what the node holds is compared below
            refused = f" (it refused the EDS mapping: {exc})"
        except SdoCommunicationError as exc:
            raise GripperTimeout(f"{self.label}: no SDO answer while writing the PDO mapping: {exc}") from None
        try:
            self.node.setup_pdos(upload=True)  # reads the mapping back and subscribes to the TPDOs
        except SdoCommunicationError as exc:
            raise GripperTimeout(f"{self.label}: no SDO answer while reading the PDO mapping: {exc}") from None
        held = pdo_layout(self.node)
        for name in sorted(set(wanted) | set(held)):
            if wanted.get(name) != held.get(name):
                raise GripperSetupError(
                    f"{self.label}: {name} maps {_format_layout(held.get(name))} on the node but "
                    f"{_format_layout(wanted.get(name))} in {self.cfg.eds_path().name}{refused}; "
                    "use the EDS/DCF that matches the device"
                )
        missing = [f"0x{i:04X} in an RPDO" for i in (CONTROLWORD, TARGET_POSITION) if i not in self.node.rpdo_pointers]
        missing += [f"0x{i:04X} in a TPDO" for i in (STATUSWORD, POSITION_ACTUAL) if i not in self.node.tpdo_pointers]
        if missing:
            raise GripperSetupError(f"{self.label}: the EDS's PDO mapping lacks {', '.join(missing)}")
        self.node.tpdo_pointers[STATUSWORD].pdo_parent.add_callback(self._on_status_pdo)

    def _set_profile_position_mode(self) -> None:
        # BaseNode402's op_mode setter logs and swallows a refusal, so the result is checked here
        self.node.op_mode = "PROFILED POSITION"
        try:
            mode = self.node.op_mode
        except (RuntimeError, SdoCommunicationError, SdoAbortedError, KeyError) as exc:
            raise GripperSetupError(f"{self.label}: modes of operation not readable: {exc}") from None
        if mode != "PROFILED POSITION":
            raise GripperSetupError(f"{self.label}: stays in mode {mode!r} after selecting profile position (0x6060=1)")

    def enable(self) -> None:
        """Walk the CiA 402 state machine to OPERATION ENABLED (canopen's BaseNode402)."""
        self._check_status_fresh()
        if self.node.is_faulted():
            raise GripperSetupError(
                f"{self.label}: in FAULT, {describe_error(self._error_code())}; `nova-uad gripper reset` clears it"
            )
        try:
            self.node.state = "OPERATION ENABLED"
        except (RuntimeError, ValueError, can.CanError) as exc:
            raise GripperSetupError(
                f"{self.label}: did not reach OPERATION ENABLED from {self.node.state} "
                f"(statusword 0x{self.node.statusword:04X}): {exc}"
            ) from None

    def reset_fault(self) -> None:
        """Fault reset (controlword bit 7, by BaseNode402.reset_from_fault), then OPERATION ENABLED.

        The reset takes about BaseNode402.TIMEOUT_RESET_FAULT (0.4 s): canopen 2.4.1 waits for the
        fault bit to clear before it sends the reset edge (a FIXME there).
        """
        if self.node.is_faulted():
            try:
                self.node.reset_from_fault()
            except (RuntimeError, ValueError) as exc:
                raise GripperFault(f"{self.label}: fault reset failed in {self.node.state}: {exc}") from None
            self.node.emcy.reset()  # the node's own EMCY error reset may come later or never
        self.enable()

    def full_stroke_s(self) -> float:
        """How long the whole stroke takes at the configured speed."""
        velocity_raw = self._command_values(self.cfg.canopen.speed_fraction, 0.0)[PROFILE_VELOCITY]
        return abs(self.open_raw - self.closed_raw) / velocity_raw

    # -- commands -----------------------------------------------------------------------------
    def move(self, position: float, speed: float | None = None, force: float | None = None) -> GripperStatus:
        """Go to an opening (0 closed .. 1 open) by PDO; returns the status that acknowledged it."""
        c = self.cfg.canopen
        fraction = min(max(position, 0.0), 1.0)
        with self._lock:
            self._check_alive()
            if self.node.state != "OPERATION ENABLED":
                raise GripperFault(f"{self.label}: not OPERATION ENABLED but {self.node.state}")
            values = {TARGET_POSITION: round(self.closed_raw + fraction * (self.open_raw - self.closed_raw))}
            values |= self._command_values(c.speed_fraction if speed is None else speed,
                                           c.force_fraction if force is None else force)  # fmt: skip
            carried = {i: v for i, v in values.items() if i in self.node.rpdo_pointers}
            for index, value in carried.items():
                self.node.rpdo_pointers[index].raw = value
            control_pdo = self.node.rpdo_pointers[CONTROLWORD].pdo_parent
            try:
                for pdo in {self.node.rpdo_pointers[i].pdo_parent for i in carried} - {control_pdo}:
                    pdo.transmit()
                # the handshake: the previous set-point's acknowledge has to be gone before the next edge
                self._wait_for_status(lambda: not self.node.statusword & SW_SETPOINT_ACK, "set-point acknowledge reset")
                seen = self._status_count
                self.node.controlword = State402.CW_OPERATION_ENABLED | CW_NEW_SETPOINT | CW_CHANGE_SET_IMMEDIATELY
                self._wait_for_status(lambda: self._status_count > seen and self.node.statusword & SW_SETPOINT_ACK,
                                      "set-point acknowledge (statusword bit 12)")  # fmt: skip
                self.node.controlword = State402.CW_OPERATION_ENABLED | CW_CHANGE_SET_IMMEDIATELY
            except can.CanError as exc:
                raise GripperFault(f"{self.label}: CAN send failed: {exc}") from None
            return self._status()

    def status(self) -> GripperStatus:
        with self._lock:
            self._check_alive()
            return self._status()

    def _status(self) -> GripperStatus:
        word = self.node.statusword
        values = self.node.tpdo_values
        holding = bool(word >> self.cfg.canopen.holding_statusword_bit & 1)
        state = self.node.state
        return GripperStatus(
            position=(values[POSITION_ACTUAL] - self.closed_raw) / (self.open_raw - self.closed_raw),
            force=abs(values.get(TORQUE_ACTUAL, 0)) / RATED_PER_MILLE,
            moving=state == "OPERATION ENABLED" and not word & SW_TARGET_REACHED and not holding,
            holding=holding,
            fault=bool(word & SW_FAULT),
            state=state,
            received_ns=self._status_at_ns or 0,
        )

    def _command_values(self, speed: float, force: float) -> dict[int, int]:
        return {
            self.cfg.canopen.force_index: round(min(max(force, 0.0), 1.0) * RATED_PER_MILLE),
            PROFILE_VELOCITY: max(1, round(min(max(speed, 0.0), 1.0) * self.max_velocity_raw)),
        }

    # -- supervision --------------------------------------------------------------------------
    def on_bus_error(self, callback) -> None:
        """Call ``callback()`` (from python-can's receive thread) when receiving stops on an error; the next
        status or move then raises."""
        self._bus_error_callbacks.append(callback)

    def _check_alive(self) -> None:
        """Raise on a failed CAN receive, EMCY, heartbeat loss, NMT state, stale status or the fault bit."""
        c = self.cfg.canopen
        try:
            self.network.check()  # canopen re-raises what ended python-can's receive thread
        except Exception as exc:
            raise GripperFault(f"{self.label}: CAN receive stopped: {type(exc).__name__}: {exc}") from None
        if self.node.emcy.active:
            e = self.node.emcy.active[-1]
            raise GripperFault(f"{self.label}: EMCY {describe_error(e.code, e.register)}")
        age = time.monotonic() - (self._heartbeat_at or 0.0)
        if age > c.heartbeat_timeout_s:
            raise GripperTimeout(
                f"{self.label}: no heartbeat for {age:.2f} s (heartbeat_timeout_s {c.heartbeat_timeout_s})"
            )
        if self._heartbeat_state != "OPERATIONAL":
            raise GripperFault(f"{self.label}: NMT state {self._heartbeat_state}, not OPERATIONAL")
        self._check_status_fresh()
        if self.node.is_faulted():
            raise GripperFault(f"{self.label}: FAULT, {describe_error(self._error_code())}")

    def _check_status_fresh(self) -> None:
        age = (time.monotonic_ns() - (self._status_at_ns or 0)) / 1e9
        if age > self.cfg.reply_timeout_s:
            raise GripperTimeout(
                f"{self.label}: no status PDO for {age:.2f} s (reply_timeout_s {self.cfg.reply_timeout_s})"
            )

    def _error_code(self) -> int:
        if ERROR_CODE in self.node.tpdo_values:
            return self.node.tpdo_values[ERROR_CODE]
        try:  # a diagnostic read, only once a fault is there
            return self._sdo_read(ERROR_CODE, 0)
        except GripperTimeout:
            return 0

    def _on_heartbeat(self, state: int) -> None:
        self._heartbeat_state = NMT_STATES.get(state, f"unknown state {state}")
        self._heartbeat_at = time.monotonic()

    def _on_status_pdo(self, pdo: PdoMap) -> None:
        with self._status_received:
            self._status_at_ns = time.monotonic_ns()
            self._status_count += 1
            self._status_received.notify_all()

    @property
    def last_status_ns(self) -> int:
        """When the newest status PDO arrived (monotonic ns; 0: none yet)."""
        return self._status_at_ns or 0

    def stale_in_s(self) -> float | None:
        """Seconds until the newest status PDO is older than ``reply_timeout_s`` (0: it is), None before the
        first: the worker checks the node then, so that a silent bus is reported at its timeout, not a poll
        later."""
        if self._status_at_ns is None:
            return None
        return max(0.0, self.cfg.reply_timeout_s - (time.monotonic_ns() - self._status_at_ns) / 1e9)

    def _wait_for_status(self, condition=None, what: str = "a status PDO") -> None:
        """Wait for ``condition`` on the status PDOs, for up to ``reply_timeout_s``; once the first status came,
        a bus that falls silent meanwhile ends the wait when the newest status is ``reply_timeout_s`` old
        (the staleness bound of :meth:`_check_status_fresh`), not a whole timeout after the wait began."""
        condition = condition or (lambda: self._status_at_ns is not None)
        deadline = time.monotonic() + self.cfg.reply_timeout_s
        with self._status_received:
            while not condition():
                stale_in = self.stale_in_s()
                if stale_in is not None and stale_in <= 0:
                    self._check_status_fresh()  # raises: the bus went silent while waiting
                remaining = min(deadline - time.monotonic(), stale_in if stale_in is not None else float("inf"))
                if deadline - time.monotonic() <= 0:
                    raise GripperTimeout(f"{self.label}: no {what} within {self.cfg.reply_timeout_s} s")
                self._status_received.wait(max(remaining, 1e-4))

    def _wait_for_heartbeat(self) -> None:
        timeout = self.cfg.canopen.heartbeat_timeout_s
        deadline = time.monotonic() + timeout
        while self._heartbeat_at is None or time.monotonic() - self._heartbeat_at > timeout:
            if time.monotonic() > deadline:
                raise GripperTimeout(f"{self.label}: no heartbeat within {timeout} s after setting 0x1017")
            time.sleep(0.005)

    def _wait_for_operational(self) -> None:
        timeout = max(self.cfg.canopen.heartbeat_timeout_s, 2 * self.cfg.canopen.heartbeat_period_s)
        deadline = time.monotonic() + timeout
        self._heartbeat_state = None
        while time.monotonic() < deadline:
            if self._heartbeat_state == "OPERATIONAL":
                return
            time.sleep(0.005)
        raise GripperSetupError(
            f"{self.label}: heartbeat reports {self._heartbeat_state or 'nothing'} {timeout} s after NMT start "
            "(a node that does not leave PRE-OPERATIONAL: check its NMT start-up settings)"
        )

    def _sdo_read(self, index: int, subindex: int) -> int:
        try:
            obj = self.node.sdo[index] if subindex == 0 else self.node.sdo[index][subindex]
            return obj.raw
        except SdoCommunicationError as exc:
            raise GripperTimeout(f"{self.label}: no SDO answer reading 0x{index:04X}:{subindex:02X} ({exc}); "
                                 "check power, node id and bitrate") from None  # fmt: skip
        except (SdoAbortedError, KeyError) as exc:
            raise GripperSetupError(f"{self.label}: reading 0x{index:04X}:{subindex:02X}: {exc}") from None

    def _sdo_write(self, index: int, subindex: int, value: int) -> None:
        try:
            obj = self.node.sdo[index] if subindex == 0 else self.node.sdo[index][subindex]
            obj.raw = value
        except SdoCommunicationError as exc:
            raise GripperTimeout(f"{self.label}: no SDO answer writing 0x{index:04X}:{subindex:02X} ({exc}); "
                                 "check power, node id and bitrate") from None  # fmt: skip
        except (SdoAbortedError, KeyError) as exc:
            raise GripperSetupError(f"{self.label}: writing 0x{index:04X}:{subindex:02X}={value}: {exc}") from None
