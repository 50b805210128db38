"""I2C over a Unix socket, the client: how the SITL's companion process reaches the simulated MPU-9255.

On the rover the driver talks to ``/dev/i2c-1`` through smbus2; in ``rover-companion sitl`` the config says
``imu = "i2c:STATE_DIR/sitl-imu.sock:0x68"`` and ``companion.io.imu`` opens that path, a Unix stream socket,
with ``SocketI2CBus`` (the same three calls). The world's process serves it (``sitl.i2c_socket``).

Wire format (ours): a request is 4 bytes, ``op addr register n``: op ``r`` reads n bytes from ``register``
on, ``w`` writes the byte n to it. A reply is a status byte (0 done, 1 no acknowledge: the chip is absent
or silent, raised as OSError EREMOTEIO as the kernel's i2c-dev does) and, for a done read, the n bytes.
A request with another op, or a read of more than 32 bytes (SMBus's limit), is answered 2.
"""

from __future__ import annotations

import contextlib
import errno
import os
import socket

__all__ = ["BAD", "MAX_READ", "NACK", "OK", "SocketI2CBus"]

OK, NACK, BAD = 0, 1, 2
MAX_READ = 32
TIMEOUT_S = 2.0


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        if not chunk:
            raise OSError(errno.ECONNRESET, "the I2C socket closed")
        data += chunk
    return data


class SocketI2CBus:
    """The client: smbus2's three calls over the socket. A lost connection is an OSError, and is opened
    again at the next call (the world restarted)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = str(path)
        self._sock: socket.socket | None = None

    def _call(self, request: bytes, n_reply: int) -> bytes:
        if self._sock is None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(TIMEOUT_S)
            try:
                sock.connect(self.path)
            except OSError:
                sock.close()
                raise
            self._sock = sock
        try:
            self._sock.sendall(request)
            status = _recv_exact(self._sock, 1)[0]
            if status == NACK:
                raise OSError(errno.EREMOTEIO, "Remote I/O error")
            if status != OK:
                raise OSError(errno.EINVAL, f"the I2C socket refused the request ({status})")
            return _recv_exact(self._sock, n_reply) if n_reply else b""
        except (OSError, TimeoutError) as exc:
            if not (isinstance(exc, OSError) and exc.errno in (errno.EREMOTEIO, errno.EINVAL)):
                self.close()
            raise

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        return self._call(bytes((ord("r"), i2c_addr & 0x7F, register & 0xFF, 1)), 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._call(bytes((ord("w"), i2c_addr & 0x7F, register & 0xFF, value & 0xFF)), 0)

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        if not 1 <= length <= MAX_READ:
            raise ValueError(f"SMBus block reads are 1-{MAX_READ} bytes: {length}")
        return list(self._call(bytes((ord("r"), i2c_addr & 0x7F, register & 0xFF, length)), length))

    def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None
