"""A TCP relay on loopback that a test can partition: the network between two Zenoh nodes, made faulty.

``freeze()`` stops forwarding bytes in both directions while every socket stays open (a silent partition: a
Wi-Fi link out of range, a switch that died): each side notices only when its Zenoh lease expires.
``sever()`` closes every connection (the peer sees the link drop at once) and ``heal()`` forwards again (new
connections are relayed; Zenoh's connect retries find the way back).
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time


class TcpProxy:
    """Relay ``127.0.0.1:listen_port`` -> ``127.0.0.1:target_port`` with a thread per direction."""

    def __init__(self, listen_port: int, target_port: int):
        self.target_port = target_port
        self._server = socket.create_server(("127.0.0.1", listen_port))
        self._frozen = threading.Event()
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self.connections = 0
        self._accepter = threading.Thread(target=self._accept, name="tcp-proxy", daemon=True)
        self._accepter.start()

    def _accept(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self._server.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=1.0)
                upstream.settimeout(None)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._sockets += [client, upstream]
                self.connections += 1
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                break
            if not data:
                break
            while self._frozen.is_set() and not self._closed.is_set():
                time.sleep(0.005)       # hold the bytes: nothing reaches the other side
            try:
                dst.sendall(data)
            except OSError:
                break
        for s in (src, dst):
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)

    def freeze(self) -> None:
        self._frozen.set()

    def sever(self) -> None:
        with self._lock:
            sockets, self._sockets = self._sockets, []
        for s in sockets:
            with contextlib.suppress(OSError):
                s.shutdown(socket.SHUT_RDWR)
            s.close()

    def heal(self) -> None:
        self.sever()            # what was held back belongs to links Zenoh has given up on
        self._frozen.clear()

    def close(self) -> None:
        self._closed.set()
        self._frozen.clear()
        self._server.close()
        self.sever()
        self._accepter.join(timeout=2.0)
