"""A delaying TCP proxy on 127.0.0.1: injects link latency for `bench remote` and the tests."""

from __future__ import annotations

import queue
import socket
import threading
import time


class DelayProxy:
    """A TCP proxy on 127.0.0.1 that holds every byte for ``delay_s`` in each direction; ``cut()`` drops the link."""

    def __init__(self, upstream: str, delay_s: float):
        host, port = upstream.rsplit(":", 1)
        self.upstream = (host, int(port))
        self.delay_s = delay_s
        self._server = socket.create_server(("127.0.0.1", 0))
        self._server.settimeout(0.1)
        self.address = f"127.0.0.1:{self._server.getsockname()[1]}"
        self._conns: list[socket.socket] = []
        self._stop = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while not self._stop.is_set():
            try:
                client, _ = self._server.accept()
            except OSError:
                continue
            upstream = socket.create_connection(self.upstream)
            self._conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                q = queue.Queue()
                threading.Thread(target=self._pump, args=(a, q), daemon=True).start()
                threading.Thread(target=self._send, args=(b, q), daemon=True).start()

    def _pump(self, src, q):
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                data = b""
            q.put((time.monotonic() + self.delay_s, data))
            if not data:
                return

    def _send(self, dst, q):
        while True:
            due, data = q.get()
            time.sleep(max(0.0, due - time.monotonic()))
            if not data:
                try:
                    dst.shutdown(socket.SHUT_WR)
                except OSError:
                    pass
                return
            try:
                dst.sendall(data)
            except OSError:
                return

    def cut(self):
        """The cable is pulled: nothing more passes, connections hang (no reset), new ones are refused."""
        self._stop.set()
        self._server.close()
        self.delay_s = 3600.0

    def close(self):
        self.cut()
        for c in self._conns:
            try:
                c.close()
            except OSError:
                pass
