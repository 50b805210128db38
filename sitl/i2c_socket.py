"""I2C over a Unix socket, the server: the world's process serves its simulated MPU-9255 to the companion.

``rover-companion sitl --heading mpu9255`` starts an ``I2CSocketServer`` beside the world's thread; the
companion's ``companion.io.i2c_socket.SocketI2CBus`` (its config's ``imu`` names the socket) sends it the
driver's transactions, which it carries out on the ``SimMpu9255`` under the chip's lock (the world's thread
steps the same chip). The wire format is the client module's.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
from pathlib import Path

from companion.io.i2c_socket import BAD, MAX_READ, NACK, OK
from companion.io.mpu9255 import I2CBus

__all__ = ["I2CSocketServer"]


class I2CSocketServer:
    """Serves ``device`` (anything with the bus calls, e.g. ``SimMpu9255``) on a Unix socket at ``path``, one
    client at a time, from a daemon thread; ``lock`` is held around each transaction (the world's thread
    steps the same device)."""

    def __init__(self, device: I2CBus, path: str | os.PathLike[str], lock: threading.Lock | None = None) -> None:
        self.device = device
        self.path = Path(path)
        self.lock = lock if lock is not None else threading.Lock()
        self.transactions = 0
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._server.bind(str(self.path))
        self._server.listen(8)
        self._server.settimeout(0.2)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="i2c-socket", daemon=True)

    def start(self) -> I2CSocketServer:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._server.close()
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            with conn:
                conn.settimeout(0.2)
                self._session(conn)

    def _session(self, conn: socket.socket) -> None:
        buf = b""
        while not self._stop.is_set():
            try:
                chunk = conn.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            buf += chunk
            out = bytearray()
            while len(buf) >= 4:
                op, addr, register, n = buf[:4]
                buf = buf[4:]
                out += self._answer(op, addr, register, n)
            try:
                conn.sendall(out)
            except OSError:
                return

    def _answer(self, op: int, addr: int, register: int, n: int) -> bytes:
        self.transactions += 1
        try:
            with self.lock:
                if op == ord("r") and 1 <= n <= MAX_READ:
                    data = self.device.read_i2c_block_data(addr, register, n)
                    return bytes((OK,)) + bytes(data)
                if op == ord("w"):
                    self.device.write_byte_data(addr, register, n)
                    return bytes((OK,))
        except OSError:
            return bytes((NACK,))
        return bytes((BAD,))
