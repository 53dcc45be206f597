"""A CiA 402 gripper node on python-can's virtual bus, served by ``canopen.LocalNode`` from an EDS.

The node side of CiA 402 (drives and motion control) as a device implements it, written from the
profile, not from the app's driver:

- NMT: boots (boot-up message), sits in PRE-OPERATIONAL with its heartbeat (0x1017) running;
  PDOs run only in OPERATIONAL; PDO parameters (0x1400-0x1BFF) can be changed only outside it.
- The device state machine on the controlword 0x6040 (command bits 0-3 and 7), reported in the
  statusword 0x6041: NOT READY TO SWITCH ON -> SWITCH ON DISABLED -(shutdown)-> READY TO SWITCH
  ON -(switch on)-> SWITCHED ON -(enable operation)-> OPERATION ENABLED; disable voltage, quick
  stop, and FAULT REACTION ACTIVE -> FAULT, left by a 0 -> 1 edge on the fault-reset bit 7.
- Profile position mode (0x6060 = 1): a 0 -> 1 edge on controlword bit 4 (new set-point) takes
  the target 0x607A (absolute; bit 5, change set immediately, replaces a running move) and is
  acknowledged by statusword bit 12 while bit 4 stays set. Statusword bit 10: target reached;
  bit 11 (internal limit active): the fingers stopped on an object at the torque limit.
- Motion: the jaw moves at the profile velocity 0x6081 (position units per second) within the
  software limits 0x607D; an object placed at some opening stops a closing move there, where the
  torque actual value 0x6077 rises to the limit 0x6072 (per mille of rated torque) and stays.
- Faults: error code 0x603F and error register 0x1001 set, an EMCY message sent, and the state
  machine goes through FAULT REACTION ACTIVE to FAULT.

The TPDOs are sent on change and when their event timer (0x1800+n sub 5) runs out, from the
mapping the node holds when it enters OPERATIONAL. Fault injection: :meth:`inject_fault`,
:meth:`lose_heartbeat`, :attr:`silent` (nothing at all on the bus), :attr:`stays_pre_operational`
and :meth:`fix_pdo_mapping` (a device whose mapping cannot be written and differs from the EDS).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import canopen
from canopen.sdo import SdoAbortedError

# Statusword 0x6041 bits (CiA 402-2, 8.4.1)
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # set when quick stop is NOT active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_SETPOINT_ACK = 1 << 12

# Controlword 0x6040 bits
CW_NEW_SETPOINT = 1 << 4
CW_CHANGE_SET_IMMEDIATELY = 1 << 5
CW_RELATIVE = 1 << 6
CW_FAULT_RESET = 1 << 7

# The state bits of the statusword per state (CiA 402-2, table 30)
STATE_BITS = {
    "NOT READY TO SWITCH ON": 0,
    "SWITCH ON DISABLED": SW_SWITCH_ON_DISABLED,
    "READY TO SWITCH ON": SW_QUICK_STOP | SW_READY_TO_SWITCH_ON,
    "SWITCHED ON": SW_QUICK_STOP | SW_SWITCHED_ON | SW_READY_TO_SWITCH_ON,
    "OPERATION ENABLED": SW_QUICK_STOP | SW_OPERATION_ENABLED | SW_SWITCHED_ON | SW_READY_TO_SWITCH_ON,
    "QUICK STOP ACTIVE": SW_OPERATION_ENABLED | SW_SWITCHED_ON | SW_READY_TO_SWITCH_ON,
    "FAULT REACTION ACTIVE": SW_FAULT | SW_OPERATION_ENABLED | SW_SWITCHED_ON | SW_READY_TO_SWITCH_ON,
    "FAULT": SW_FAULT,
}
POWERED = ("READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE")

PROFILE_POSITION = 1
NMT_START = 1
PDO_PARAMETERS = range(0x1400, 0x1C00)
ABORT_READ_ONLY = 0x06010002
ABORT_VALUE_RANGE = 0x06090030
ABORT_DEVICE_STATE = 0x08000022  # data cannot be transferred because of the present device state
ERROR_REGISTER_GENERIC = 0x01
AT_POSITION_RAW = 0.5  # closer than half a position unit is there


class MockCia402Gripper:
    """One CiA 402 gripper node on the virtual CAN channel ``channel``."""

    def __init__(
        self,
        channel: str,
        node_id: int,
        eds_path: str | Path,
        *,
        initial_position_raw: int | None = None,
        tick_s: float = 0.01,
    ):
        self.channel, self.tick_s = channel, tick_s
        self.node = canopen.LocalNode(node_id, str(eds_path))
        limits = self.node.object_dictionary[0x607D]
        self.min_raw, self.max_raw = int(limits[1].default), int(limits[2].default)
        self.position_raw = float(self.max_raw if initial_position_raw is None else initial_position_raw)
        self.state = "NOT READY TO SWITCH ON"
        self.target_raw = self.position_raw
        self.object_at_raw: float | None = None  # a closing move stops here, holding an object
        self.error_code = 0
        self.error_register = 0
        self.setpoint_ack = False
        self.stays_pre_operational = False  # fault injection: NMT start is ignored
        self._silent = False
        self._fixed_mapping: dict[int, list[int]] = {}
        self._last_controlword = 0
        self._tpdo_sent: dict[int, tuple[bytes, float]] = {}
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"mock-cia402-{node_id}")
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.05  # so that stop() does not wait a whole second

    # -- lifecycle --------------------------------------------------------------------------
    def start(self) -> MockCia402Gripper:
        self.network.connect(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.network.add_node(self.node)
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        # NMT commands pass through here first, so that a stuck node can ignore them
        self.network.unsubscribe(0, self.node.nmt.on_command)
        self.network.subscribe(0, self._on_nmt_command)
        for rpdo in self.node.rpdo.map.values():
            rpdo.add_callback(self._on_rpdo)
        self.node.nmt.state = "INITIALISING"  # sends the boot-up message
        self.node.nmt.state = "PRE-OPERATIONAL"  # starts the heartbeat at 0x1017
        with self._lock:
            self.state = "SWITCH ON DISABLED"
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        self.node.nmt.stop_heartbeat()
        self.network.disconnect()

    def __enter__(self) -> MockCia402Gripper:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- fault injection --------------------------------------------------------------------
    def inject_fault(self, error_code: int = 0x8611) -> None:
        """A device fault: 0x603F and 0x1001 set, EMCY sent, FAULT REACTION ACTIVE -> FAULT."""
        with self._lock:
            self.error_code, self.error_register = error_code, ERROR_REGISTER_GENERIC
            self.state = "FAULT REACTION ACTIVE"
            self.target_raw = self.position_raw  # the fault reaction stops the jaw
        if not self._silent:
            self.node.emcy.send(error_code, ERROR_REGISTER_GENERIC)
        with self._lock:
            self.state = "FAULT"

    def lose_heartbeat(self) -> None:
        self.node.nmt.stop_heartbeat()

    @property
    def silent(self) -> bool:
        """Bus silence: no heartbeat, no PDO, no SDO answer (a node that lost power or its bus)."""
        return self._silent

    @silent.setter
    def silent(self, value: bool) -> None:
        if value == self._silent:
            return
        self._silent = value
        if value:
            self.node.nmt.stop_heartbeat()
            self.network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        else:
            self.network.subscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
            self.node.nmt.start_heartbeat(self.node.sdo[0x1017].raw)

    def fix_pdo_mapping(self, mapping_index: int, entries: list[int]) -> None:
        """A device whose PDO mapping at ``mapping_index`` is fixed to ``entries`` (refuses writes)."""
        self._fixed_mapping[mapping_index] = list(entries)

    def place_object(self, opening_raw: float | None) -> None:
        """An object between the fingers at this opening (None: nothing to grip)."""
        with self._lock:
            self.object_at_raw = opening_raw

    # -- object dictionary ------------------------------------------------------------------
    @property
    def nmt_state(self) -> str:
        return self.node.nmt.state

    @property
    def holding(self) -> bool:
        return (
            self.object_at_raw is not None
            and abs(self.position_raw - self.object_at_raw) < AT_POSITION_RAW
            and self.target_raw < self.object_at_raw
        )

    def statusword(self) -> int:
        with self._lock:
            word = STATE_BITS[self.state] | SW_REMOTE
            if self.state in POWERED or self.state == "FAULT REACTION ACTIVE":
                word |= SW_VOLTAGE_ENABLED
            if self.state == "OPERATION ENABLED":
                if self.holding:
                    word |= SW_INTERNAL_LIMIT
                elif abs(self.target_raw - self.position_raw) < AT_POSITION_RAW:
                    word |= SW_TARGET_REACHED
                if self.setpoint_ack:
                    word |= SW_SETPOINT_ACK
            return word

    def _value(self, index: int, subindex: int = 0) -> int:
        return self.node.sdo[index].raw if subindex == 0 else self.node.sdo[index][subindex].raw

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        """The values the model owns; everything else comes from the data store or the EDS."""
        with self._lock:
            if index in self._fixed_mapping:
                entries = self._fixed_mapping[index]
                return len(entries) if subindex == 0 else (entries[subindex - 1] if subindex <= len(entries) else 0)
            if index == 0x6041:
                return self.statusword()
            if index == 0x6064:
                return int(round(self.position_raw))
            if index == 0x6077:
                return self._value(0x6072) if self.holding else 0
            if index == 0x603F:
                return self.error_code
            if index == 0x1001:
                return self.error_register
            if index == 0x6061:
                return self._value(0x6060)
            return None

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        if index in PDO_PARAMETERS:
            if index in self._fixed_mapping:
                raise SdoAbortedError(ABORT_READ_ONLY)
            if self.node.nmt.state == "OPERATIONAL":
                raise SdoAbortedError(ABORT_DEVICE_STATE)
        elif index == 0x6060 and od.decode_raw(data) != PROFILE_POSITION:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # only profile position is supported
        elif index == 0x6040:
            self._on_controlword(od.decode_raw(data))

    def _on_controlword(self, word: int) -> None:
        with self._lock:
            rising = word & ~self._last_controlword
            self._last_controlword = word
            command = word & 0x8F
            if self.state == "FAULT":
                if rising & CW_FAULT_RESET:
                    self.state = "SWITCH ON DISABLED"
                    self.error_code = self.error_register = 0
                    if not self._silent:
                        self.node.emcy.reset()
                return
            if self.state == "FAULT REACTION ACTIVE":
                return
            if word & 0x02 == 0:  # disable voltage
                self.state = "SWITCH ON DISABLED"
            elif word & 0x06 == 0x02:  # quick stop
                self.state = "QUICK STOP ACTIVE" if self.state == "OPERATION ENABLED" else "SWITCH ON DISABLED"
                self.target_raw = self.position_raw
            elif command & 0x87 == 0x06:  # shutdown
                if self.state in ("SWITCH ON DISABLED", "SWITCHED ON", "OPERATION ENABLED"):
                    self.state = "READY TO SWITCH ON"
            elif command == 0x07:  # switch on (from OPERATION ENABLED: disable operation)
                if self.state in ("READY TO SWITCH ON", "OPERATION ENABLED"):
                    self.state = "SWITCHED ON"
            elif command == 0x0F:  # enable operation
                if self.state in ("SWITCHED ON", "QUICK STOP ACTIVE"):
                    self.state = "OPERATION ENABLED"
            if self.state != "OPERATION ENABLED":
                self.target_raw = self.position_raw
                self.setpoint_ack = False
                return
            if rising & CW_NEW_SETPOINT and self._value(0x6060) == PROFILE_POSITION:
                target = self._value(0x607A) + (self.target_raw if word & CW_RELATIVE else 0)
                # without bit 5 a set-point during a move is dropped: this node has no set-point buffer
                if word & CW_CHANGE_SET_IMMEDIATELY or abs(self.target_raw - self.position_raw) < AT_POSITION_RAW:
                    self.target_raw = float(min(max(target, self.min_raw), self.max_raw))
                self.setpoint_ack = True
            elif not word & CW_NEW_SETPOINT:
                self.setpoint_ack = False

    def _on_rpdo(self, pdo_map) -> None:
        if self.node.nmt.state != "OPERATIONAL" or self._silent:
            return
        # the controlword acts on the values that came with it, so it is applied last
        for var in sorted(pdo_map, key=lambda v: v.index == 0x6040):
            self.node.set_data(var.index, var.subindex, var.get_data())

    def _on_nmt_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self._silent or (self.stays_pre_operational and data[0] == NMT_START):
            return
        was = self.node.nmt.state
        self.node.nmt.on_command(can_id, data, timestamp)
        if self.node.nmt.state == "OPERATIONAL" and was != "OPERATIONAL":
            # the mapping the node runs with is the one it holds now
            self.node.tpdo.read()
            self.node.rpdo.read()
            self._tpdo_sent.clear()

    # -- model ------------------------------------------------------------------------------
    def _advance(self, dt: float) -> None:
        with self._lock:
            if self.state != "OPERATION ENABLED":
                return
            step = self._value(0x6081) * dt
            start = self.position_raw
            self.position_raw += max(-step, min(step, self.target_raw - self.position_raw))
            if self.object_at_raw is not None and self.position_raw < self.object_at_raw <= start:
                self.position_raw = self.object_at_raw

    def _send_tpdos(self, now: float) -> None:
        for number, tpdo in self.node.tpdo.map.items():
            if not tpdo.enabled or not tpdo.map:
                continue
            for var in tpdo:
                var.set_data(self.node.get_data(var.index, var.subindex))
            data = bytes(tpdo.data)
            last = self._tpdo_sent.get(number)
            timer_s = (tpdo.event_timer or 0) / 1000.0
            if last is None or last[0] != data or (timer_s and now - last[1] >= timer_s):
                tpdo.transmit()
                self._tpdo_sent[number] = (data, now)

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.wait(self.tick_s):
            now = time.monotonic()
            self._advance(now - last)
            last = now
            if self.node.nmt.state == "OPERATIONAL" and not self._silent:
                with self._lock:
                    self._send_tpdos(now)
