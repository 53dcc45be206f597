"""The shared memory between the main process and the controller process: one typed block.

Nothing is pickled per tick. The block is one numpy structured record (:func:`exchange_dtype`):

- written by the main process: the chunk slots (actions released so far, release and request
  times, the chunk-start reference), the offer of the next chunk, the stop request;
- written by the controller: the measured arm state, its heartbeat, the executed-action ring
  (one record per action started), the tick ring (every servo tick: its time, the measured and the
  commanded joints), the servo session's progress, and how the session ended. The main process
  commands the gripper from the executed ring, where each started action is.

Each field has one writer. Multi-field values that a reader must see whole (a chunk slot, the
arm state) sit behind a sequence lock: the writer makes the counter odd, writes, makes it even;
a reader copies and retries if the counter was odd or changed. Rings are append-only with a
write count; the reader keeps its own read count. Strings are fixed-size UTF-8 bytes.

The stores are plain numpy writes with no memory barriers. That is correct on x86-64, whose stores
become visible to other cores in program order; on a weaker memory model (aarch64) a reader could
see the even counter before the fields written under it. :func:`check_memory_model` refuses such a
machine, and the README lists x86-64 only.
"""

from __future__ import annotations

import platform
from multiprocessing import shared_memory

import numpy as np

from app.errors import UserError
from app.metrics.timeline import ExecutedAction
from drivers.dobot.arm import ArmState

CHUNK_SLOTS = 4  # at most two chunks are live (executing, next); a slot is reused four offers later
EXECUTED_RING = 4096  # actions; the main process drains it every few milliseconds
TICK_RING = 8192  # servo ticks (65 s at 8 ms)
TEXT = "S400"

KIND_URGENT, KIND_TAIL = 1, 2
KINDS = {"urgent": KIND_URGENT, "tail": KIND_TAIL}

# The one pairing of each message with its record: (the message's field, the record's field, dtype, shape).
STATE_FIELDS = (
    ("q_rad", "q", "<f8", (6,)), ("qd_rad_s", "qd", "<f8", (6,)), ("q_target_rad", "q_target", "<f8", (6,)),
    ("tool_position_m", "tool_position", "<f8", (3,)), ("tool_rpy_rad", "tool_rpy", "<f8", (3,)),
    ("mode", "mode", "<i4", ()), ("error", "error", "u1", ()), ("collision", "collision", "u1", ()),
    ("estop", "estop", "u1", ()), ("protective_stop", "protective_stop", "u1", ()), ("enabled", "enabled", "u1", ()),
    ("current_command_id", "command_id", "<i8", ()), ("timestamp_ms", "timestamp_ms", "<i8", ()),
    ("received_ns", "received_ns", "<i8", ()),
)  # fmt: skip
EXECUTED_FIELDS = (
    ("chunk_id", "chunk_id", "<i8", ()), ("index", "index", "<i4", ()), ("kind", "kind", "u1", ()),
    ("available_ns", "available_ns", "<i8", ()), ("due_ns", "due_ns", "<i8", ()), ("start_ns", "start_ns", "<i8", ()),
    ("request_ns", "request_ns", "<i8", ()), ("target_q", "target_q", "<f8", (6,)),
)  # fmt: skip


def exchange_dtype(horizon: int, action_dim: int) -> np.dtype:
    chunk = np.dtype([
        ("seq", "<u8"), ("chunk_id", "<i8"), ("released", "<i4"), ("num_urgent", "<i4"), ("skip", "<i4"),
        ("request_ns", "<i8"), ("urgent_release_ns", "<i8"), ("tail_release_ns", "<i8"),
        ("q_reference", "<f8", (6,)), ("actions", "<f8", (horizon, action_dim)), ("error", TEXT),
        ("streamed", "u1"),  # actions sent one by one (a LeRobot robot, a replay): no tail is being computed
    ])  # fmt: skip
    state = np.dtype([
        ("seq", "<u8"), *((field, kind, shape) for _, field, kind, shape in STATE_FIELDS),
        ("problem", TEXT),  # why there is no fresh state: "lost: ..." or "stale: ...", else empty
    ])  # fmt: skip
    executed = np.dtype([*((field, kind, shape) for _, field, kind, shape in EXECUTED_FIELDS),
                         ("action", "<f8", (action_dim,))])  # fmt: skip
    tick = np.dtype([("tick_ns", "<i8"), ("q_measured", "<f8", (6,)), ("q_command", "<f8", (6,))])
    return np.dtype([
        ("heartbeat_ns", "<i8"),
        ("state", state),
        ("stop_seq", "<u8"), ("stop_fault", "u1"), ("stop_reason", TEXT),
        ("stop_now_seq", "<u8"),  # a second stop request: skip the braking, Stop() at once
        ("offer_seq", "<u8"), ("offer_slot", "<i4"),
        ("chunks", chunk, (CHUNK_SLOTS,)),
        ("session", "<u8"),  # which servo session the fields below describe
        ("servo_active", "u1"), ("moving", "u1"), ("finished", "u1"), ("faulted", "u1"), ("at_rest", "u1"),
        ("servo_reason", TEXT),
        ("need_chunk", "u1"), ("need_since_ns", "<i8"),
        ("current_chunk_id", "<i8"), ("current_left", "<i4"),
        ("executed_count", "<u8"), ("executed", executed, (EXECUTED_RING,)),
        ("tick_count", "<u8"), ("ticks", tick, (TICK_RING,)),
        ("last_command", "<f8", (6,)), ("has_last_command", "u1"),
        ("overruns", "<i8"), ("longest_overrun_run", "<i4"), ("rebases", "<i8"), ("over_margin_plans", "<i8"),
        ("realtime", TEXT), ("cpu_s", "<f8"), ("wall_s", "<f8"), ("stop_started_ns", "<i8"),
    ])  # fmt: skip


ORDERED_STORE_MACHINES = ("x86_64", "amd64")


def check_memory_model() -> None:
    """Refuse a machine whose stores may reach another core out of order (see the module's docstring)."""
    machine = platform.machine()
    if machine.lower() not in ORDERED_STORE_MACHINES:
        raise UserError(f"this machine is {machine}: the controller process's shared memory is correct only on "
                           "x86-64, whose stores reach other cores in order (see app/servo/exchange.py)")  # fmt: skip


class Exchange:
    """The block and a typed view of it; ``create`` in the main process, ``attach`` in the controller."""

    def __init__(self, memory: shared_memory.SharedMemory, dtype: np.dtype, owner: bool):
        self.memory, self.dtype, self.owner = memory, dtype, owner
        self.view = np.ndarray((), dtype=dtype, buffer=memory.buf)

    @classmethod
    def create(cls, horizon: int, action_dim: int) -> Exchange:
        check_memory_model()
        dtype = exchange_dtype(horizon, action_dim)
        memory = shared_memory.SharedMemory(create=True, size=dtype.itemsize)
        memory.buf[:] = bytes(dtype.itemsize)
        return cls(memory, dtype, owner=True)

    @classmethod
    def attach(cls, name: str, horizon: int, action_dim: int) -> Exchange:
        # The main process owns (and unlinks) the block; a spawned child shares its resource tracker,
        # which then cleans the block up if the main process dies without unlinking it.
        memory = shared_memory.SharedMemory(name=name)
        return cls(memory, exchange_dtype(horizon, action_dim), owner=False)

    @property
    def name(self) -> str:
        return self.memory.name

    def close(self) -> None:
        self.view = None
        self.memory.close()
        if self.owner:
            self.memory.unlink()

    def __getitem__(self, key):
        return self.view[key]

    def __setitem__(self, key, value) -> None:
        self.view[key] = value


def write_locked(record, fields: dict, seq_field: str = "seq") -> None:
    """Write ``fields`` into ``record`` behind its sequence counter (one writer per record). The counter is made
    even again whatever happens: a value that does not fit raises here, after the fields before it were written,
    and a counter left odd would have the reader wait for the record forever."""
    record[seq_field] += 1  # odd: being written
    try:
        for key, value in fields.items():
            record[key] = value
    finally:
        record[seq_field] += 1


def read_locked(record, seq_field: str = "seq", tries: int = 1000):
    """A consistent copy of ``record`` (a numpy void or 0-d array), or None if the writer never let go
    (it died mid-write)."""
    for _ in range(tries):
        before = int(record[seq_field])
        if before % 2:
            continue
        copy = record.copy()
        if int(record[seq_field]) == before:
            return copy
    return None


def text(value) -> str:
    """A fixed-size string field (a 0-d array or a scalar) as text, without its padding."""
    return np.asarray(value).item().decode("utf-8", errors="replace")


def encode(message: str, size: int = 400) -> bytes:
    data = message.encode("utf-8")
    return data[:size]


def _value(raw, kind: str):
    if kind == "u1":
        return bool(raw)
    if kind.startswith("<i"):
        return int(raw)
    return np.array(raw, dtype=float)  # a copy: the record is shared memory or a copy that gets reused


def write_state(record, state: ArmState | None, problem: str = "") -> None:
    """The state record behind its sequence counter: ``state`` (None: the last one stays) and ``problem``, in
    one assignment of the whole record (it runs every servo tick)."""
    seq = int(record["seq"]) + 1
    record["seq"] = seq  # odd: being written
    if state is None:
        record["problem"] = encode(problem)
    else:
        record[()] = (seq, *(getattr(state, attr) for attr, _, _, _ in STATE_FIELDS), encode(problem))
    record["seq"] = seq + 1


def decode_state(record) -> ArmState:
    return ArmState(**{attr: _value(record[field], kind) for attr, field, kind, _ in STATE_FIELDS})


def write_executed(ring, index: int, executed: ExecutedAction, action: np.ndarray) -> None:
    """Entry ``index`` of the executed ring: the action as started and what the servo loop knew of it, in one
    assignment (the fields in EXECUTED_FIELDS order, then the action)."""
    values = []
    for attr, _, _, _ in EXECUTED_FIELDS:
        value = getattr(executed, attr)
        if attr == "kind":
            value = KINDS[value]
        elif attr == "target_q" and value is None:
            value = (np.nan,) * 6
        values.append(value)
    ring[index] = (*values, action)


def read_executed(entry) -> tuple[ExecutedAction, np.ndarray]:
    values = {attr: _value(entry[field], kind) for attr, field, kind, _ in EXECUTED_FIELDS}
    values["kind"] = "urgent" if int(entry["kind"]) == KIND_URGENT else "tail"
    target = values["target_q"]
    values["target_q"] = tuple(float(v) for v in target) if np.all(np.isfinite(target)) else None
    return ExecutedAction(**values), np.array(entry["action"])
