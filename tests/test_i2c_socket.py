"""The SITL's I2C socket (companion.io.i2c_socket client, sitl.i2c_socket server): the driver works through it,
a NACK comes back as EREMOTEIO, and the server survives garbage, answering the next good request."""

from __future__ import annotations

import errno
import random
import socket

import pytest

from companion.io.i2c_socket import SocketI2CBus
from companion.io.mpu9255 import Mpu9255
from sitl.i2c_socket import I2CSocketServer
from sitl.mpu9255_sim import SimMpu9255


def test_the_driver_through_the_socket(tmp_path) -> None:  # noqa: ANN001
    sim = SimMpu9255(2)
    server = I2CSocketServer(sim, tmp_path / "imu.sock", lock=sim.lock).start()
    try:
        imu = Mpu9255(SocketI2CBus(tmp_path / "imu.sock"), sleep=lambda _s: None)
        assert imu.start() == "MPU-9255"
        sim.advance(0.05, 10.0, 0.0, (0.0, 0.0))
        assert len(imu.read_fifo()) == 5 and imu.read_mag() is not None
        sim.silent = True
        with pytest.raises(OSError) as err:
            imu.bus.read_byte_data(0x68, 0x75)
        assert err.value.errno == errno.EREMOTEIO
    finally:
        server.close()


def test_garbage_does_not_stop_the_server(tmp_path) -> None:  # noqa: ANN001
    sim = SimMpu9255(0)
    server = I2CSocketServer(sim, tmp_path / "imu.sock", lock=sim.lock).start()
    rng = random.Random(7)
    try:
        for _ in range(20):
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.settimeout(2.0)
                s.connect(str(tmp_path / "imu.sock"))
                s.sendall(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400))))
                s.shutdown(socket.SHUT_WR)
                while s.recv(4096):  # the answers to whatever parsed as requests, then the server's close
                    pass
        bus = SocketI2CBus(tmp_path / "imu.sock")
        assert bus.read_byte_data(0x68, 0x75) == 0x73
        with pytest.raises(ValueError):
            bus.read_i2c_block_data(0x68, 0x3B, 64)  # more than SMBus carries
    finally:
        server.close()
