"""Real-time feedback client (port 30004): a thread that keeps the newest valid packet.

Packets are framed by MessageSize and validated (MessageSize and TestValue); after a bad or
truncated packet the stream is resynchronised on the next valid header. The state is stale
when no valid packet arrived for ``stale_after_s``. All robot state the app uses comes from
here, not from polling the dashboard. A lost connection is reported, never silently retried.

Before the state is judged stale, what the socket already holds is taken in on the caller's thread
(:meth:`FeedbackClient.refresh`), so that packets which arrived on time are not judged stale because
the reader thread was kept from running (another thread of the process holding the GIL: seen for
330 ms in `record --mock`, with 41 packets waiting in the socket). Read the state after ``stale``.

Each packet is stamped with the kernel's receive time (SO_TIMESTAMPNS, on the wall clock, brought to the
monotonic one), not with the moment a thread got to read it: a reader kept from running would otherwise make
on-time feedback look old, and put a recorder's frame-time interpolation between packets off by its delay.
A stamp is never later than the read and never more than ``MAX_STAMP_AGE_S`` before it (a wall-clock step
between the two clocks' readings cannot make stale feedback look fresh).
"""

from __future__ import annotations

import select
import socket
import struct
import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.dobot import protocol as p

# Linux's SO_TIMESTAMPNS (its SCM_TIMESTAMPNS; Python does not name it).
SO_TIMESTAMPNS = 35
MAX_STAMP_AGE_S = 1.0
_HEADER = struct.pack("<H", p.PACKET_SIZE)
_TEST = struct.pack("<Q", p.TEST_VALUE)


class FeedbackClient:
    def __init__(self, host: str, port: int, stale_after_s: float = 0.024, connect_timeout_s: float = 2.0):
        self.host, self.port = host, port
        self.stale_after_s = stale_after_s
        self.connect_timeout_s = connect_timeout_s
        self._lock = threading.Lock()
        self._latest: np.void | None = None
        self._received_ns = 0
        self.packets = 0
        self.invalid_packets = 0
        self.lost_reason: str | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._fresh = threading.Condition(self._lock)
        self._read_lock = threading.Lock()  # one reader of the socket at a time: the thread or refresh()
        self._buffer = bytearray()
        self._kernel_stamps = False
        self._listeners: list[Callable[[np.void], None]] = []

    def add_listener(self, listener: Callable[[np.void], None]) -> None:
        """Call ``listener(record)`` with every valid packet, in the order they arrived, from whichever thread reads
        it (the client's own, or a caller of :meth:`refresh`). For what must not be missed between two reads of
        :meth:`latest`: packets wait in the socket while this process is busy, and are all seen when read."""
        self._listeners.append(listener)

    def start(self) -> FeedbackClient:
        self.stop()
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as exc:
            raise ConnectionError(f"feedback {self.host}:{self.port}: cannot connect: {exc}") from None
        self._sock.setblocking(False)  # the thread waits in select(); recv() only takes what is there
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            self._kernel_stamps = True
        except OSError:  # not Linux: stamped when read
            self._kernel_stamps = False
        self._buffer = bytearray()
        self._stop.clear()
        self.lost_reason = None
        self._thread = threading.Thread(target=self._run, name="dobot-feedback", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._sock is not None:
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._sock.close()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self._sock = self._thread = None

    def latest(self) -> tuple[np.void | None, int]:
        """(newest valid packet, its receive time in monotonic ns)."""
        with self._lock:
            return self._latest, self._received_ns

    def age_s(self) -> float:
        with self._lock:
            return float("inf") if self._latest is None else (time.monotonic_ns() - self._received_ns) / 1e9

    @property
    def stale(self) -> bool:
        """No valid packet for ``stale_after_s``, counting those already waiting in the socket."""
        if self.age_s() <= self.stale_after_s:
            return False
        self.refresh()
        return self.age_s() > self.stale_after_s

    @property
    def connected(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def wait_for_packet(self, timeout_s: float) -> np.void:
        """Block until a packet newer than the current one arrives."""
        with self._fresh:
            before = self.packets
            if not self._fresh.wait_for(lambda: self.packets > before or self.lost_reason is not None, timeout_s):
                raise TimeoutError(f"feedback {self.host}:{self.port}: no packet within {timeout_s} s")
            if self.lost_reason and self.packets == before:
                raise ConnectionError(self.lost_reason)
            return self._latest

    def refresh(self) -> None:
        """Take in the packets the socket holds now, without waiting (see the module's note)."""
        sock = self._sock
        if sock is not None and self.lost_reason is None:
            self._read_pending(sock)

    def _run(self) -> None:
        sock = self._sock
        while not self._stop.is_set():
            try:
                readable, _, _ = select.select([sock], [], [], 0.2)
            except (OSError, ValueError) as exc:  # the socket was closed under us (stop())
                self._report_lost(str(exc))
                return
            if readable and not self._read_pending(sock):
                return

    def _read_pending(self, sock: socket.socket) -> bool:
        """Everything the socket holds, parsed; False once the connection is lost."""
        with self._read_lock:
            while True:
                try:
                    data, received_ns = self._receive(sock)
                except BlockingIOError:
                    return True
                except OSError as exc:
                    self._report_lost(str(exc))
                    return False
                if not data:
                    self._report_lost("closed by the controller")
                    return False
                self._buffer += data
                self._consume(self._buffer, received_ns)

    def _receive(self, sock: socket.socket) -> tuple[bytes, int]:
        """What the socket holds, and when the kernel received it (monotonic ns; see the module's docstring)."""
        if not self._kernel_stamps:
            return sock.recv(65536), time.monotonic_ns()
        # a packet's worth at a time: a read that takes in several packets carries one stamp for all of them
        data, ancillary, _, _ = sock.recvmsg(p.PACKET_SIZE, socket.CMSG_SPACE(16))
        now = time.monotonic_ns()
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
                seconds, nanoseconds = struct.unpack("qq", payload[:16])
                stamp = seconds * 1_000_000_000 + nanoseconds - (time.time_ns() - time.monotonic_ns())
                return data, min(now, max(stamp, now - int(MAX_STAMP_AGE_S * 1e9)))
        return data, now

    def _consume(self, buffer: bytearray, received_ns: int) -> None:
        while len(buffer) >= p.PACKET_SIZE:
            chunk = bytes(buffer[: p.PACKET_SIZE])
            try:
                record = p.parse_packet(chunk)
                splice = self._embedded_header(chunk)
                if splice:
                    raise p.ProtocolError(f"truncated packet: the next one starts at byte {splice}")
            except p.ProtocolError:
                with self._lock:
                    self.invalid_packets += 1
                del buffer[: self._resync_offset(buffer)]
                continue
            del buffer[: p.PACKET_SIZE]
            for listener in self._listeners:
                listener(record)
            with self._fresh:
                self._latest, self._received_ns = record.copy(), received_ns
                self.packets += 1
                self._fresh.notify_all()

    @staticmethod
    def _embedded_header(chunk: bytes) -> int:
        """Where another packet's header starts inside this one (a truncated packet), else 0."""
        i = chunk.find(_TEST, 49)
        while i >= 0:
            if chunk[i - 48 : i - 46] == _HEADER:
                return i - 48
            i = chunk.find(_TEST, i + 1)
        return 0

    @staticmethod
    def _resync_offset(buffer: bytearray) -> int:
        """Offset of the next plausible packet start after position 0 (or all but a header's worth)."""
        start = 1
        while True:
            i = buffer.find(_HEADER, start)
            if i < 0:
                return max(1, len(buffer) - 1)
            if len(buffer) < i + 56 or buffer[i + 48 : i + 56] == _TEST:
                return i
            start = i + 1

    def _report_lost(self, why: str) -> None:
        with self._fresh:
            self.lost_reason = f"feedback {self.host}:{self.port}: connection lost ({why})"
            self._fresh.notify_all()
