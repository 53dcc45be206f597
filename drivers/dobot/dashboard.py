"""Dashboard client (port 29999; on V3 firmware motion commands go to port 30003).

One command in flight at a time: each call sends one command and reads its reply, so a
``stop()`` never waits behind queued motion longer than one in-flight reply (ServoJ is
answered at once with its queue id, not when the motion is done). Each reply is matched on the
command name it echoes: a line nobody asked for, or a duplicate of a reply to another command, is
skipped (and counted in ``skipped_replies``) instead of shifting every later reply by one. A queued
command's reply (``queued=True``: ServoJ, MovJ) carries its queue id, new for every command, so a
repeat of the last reply to that command is skipped too. A repeated reply to a status query
(``RobotMode()`` answered twice) cannot be told from the next query's answer: it is taken as that
answer, and the fresh one is skipped at the next command of another name. A reply later than its
timeout raises :class:`ReplyTimeoutError` and is owed: skipped when it comes, so the next command (the
controlled stop's first ServoJ) still goes out on the same link once :meth:`DashboardClient.settle` has
seen it come; a second reply missing while one is owed means the stream is out of step, and the link is
closed as lost. A lost connection raises
:class:`ConnectionLostError` and stays lost until :meth:`connect` is called again; nothing
reconnects, and no motion resumes, by itself.
"""

from __future__ import annotations

import socket
import threading
import time

from drivers.dobot import protocol as p


class ConnectionLostError(ConnectionError):
    """The controller connection dropped or never answered."""


class ReplyTimeoutError(TimeoutError):
    """The controller did not answer a command within the reply timeout."""


class DashboardClient:
    def __init__(self, host: str, port: int, connect_timeout_s: float = 2.0, reply_timeout_s: float = 1.0,
                 name: str = "dashboard"):  # fmt: skip
        self.host, self.port, self.name = host, port, name
        self.connect_timeout_s, self.reply_timeout_s = connect_timeout_s, reply_timeout_s
        self._sock: socket.socket | None = None
        self._reader = p.ReplyReader()
        self._pending: list[p.Reply] = []
        self._lock = threading.Lock()
        self.last_error: str | None = None
        self.skipped_replies = 0
        self._last_queued: dict[str, p.Reply] = {}  # command name -> the last queued reply returned for it
        self._owed: str | None = None  # the command whose reply timed out and has not come yet

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def connect(self) -> None:
        self.close()
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as exc:
            raise ConnectionLostError(f"{self.name} {self.host}:{self.port}: cannot connect: {exc}") from None
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock, self._reader, self._pending, self._last_queued = sock, p.ReplyReader(), [], {}
        self._owed = None

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def _lost(self, why: str) -> ConnectionLostError:
        self.close()
        self.last_error = f"{self.name} {self.host}:{self.port}: connection lost ({why})"
        return ConnectionLostError(self.last_error)

    def request(self, command: str, timeout_s: float | None = None, queued: bool = False) -> p.Reply:
        """Send one command and return its reply; raises the protocol's error for a non-zero ErrorID.
        ``queued``: a motion command whose reply carries a queue id (see the module's docstring)."""
        with self._lock:
            if self._sock is None:
                raise ConnectionLostError(self.last_error or f"{self.name}: not connected (call connect())")
            try:
                self._sock.sendall(command.encode("ascii"))
            except OSError as exc:
                raise self._lost(str(exc)) from None
            reply = self._read_one(timeout_s or self.reply_timeout_s, command, queued)
        return reply.raise_for_error(command)

    def settle(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for an owed reply (see the module's docstring): True when none is owed any
        more, the link in step; False, with the link closed as lost, when it did not come. Nothing is sent: a
        controller that stopped answering gets no more commands queued behind the unanswered one."""
        with self._lock:
            if self._sock is None:
                return False
            deadline = time.monotonic() + timeout_s
            while self._owed is not None:
                for i, reply in enumerate(self._pending):
                    if not reply.not_tcp and _command_name(reply.command) == self._owed:
                        del self._pending[i]
                        self._owed = None
                        self.skipped_replies += 1
                        return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self._lost(f"no late reply to {self._owed} within {timeout_s} s")
                    return False
                try:
                    self._receive(remaining)
                except ConnectionLostError:
                    return False
            return True

    def _receive(self, timeout_s: float) -> None:
        """Whatever the controller sent within ``timeout_s``, framed into ``_pending``."""
        self._sock.settimeout(timeout_s)
        try:
            data = self._sock.recv(65536)
        except TimeoutError:
            return
        except OSError as exc:
            raise self._lost(str(exc)) from None
        if not data:
            raise self._lost("closed by the controller")
        self._pending.extend(self._reader.feed(data))

    def _read_one(self, timeout_s: float, command: str, queued: bool) -> p.Reply:
        """The reply to ``command``: the next one that echoes its name (Not-TCP-mode answers echo none) and, for a
        queued command, is not the last reply returned for it again (same queue id)."""
        wanted = _command_name(command)
        deadline = time.monotonic() + timeout_s
        while True:
            while self._pending:
                reply = self._pending.pop(0)
                if reply.not_tcp:
                    return reply
                name = _command_name(reply.command)
                if name == self._owed:  # the late reply: its command raised already, and replies come in order
                    self._owed = None
                    self.skipped_replies += 1
                    continue
                if name == wanted:
                    if not queued or not reply.values:  # a refusal (-1: queue full) carries no id
                        return reply
                    if reply != self._last_queued.get(wanted):
                        self._last_queued[wanted] = reply
                        return reply
                self.skipped_replies += 1
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if self._owed is not None:  # two replies missing: the stream is no longer in step with our commands
                    self._lost("reply timeout")
                else:
                    self._owed = wanted
                raise ReplyTimeoutError(f"{self.name}: no reply to {command} within {timeout_s} s")
            self._receive(remaining)


def _command_name(text: str) -> str:
    return text.strip().split("(", 1)[0].strip().lower()
