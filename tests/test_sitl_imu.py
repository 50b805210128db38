"""Real-time SITL with the MPU-9255 as the heading source (``rover-companion sitl --heading mpu9255``, 5x): the
companion process reads the world's simulated chip over the Unix socket that carries its I2C transactions,
with its own driver and AHRS, and a pymavlink ground station drives a short mission on it."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from tests.sitl_gcs import Gcs, free_udp_port, sitl_process
from tests.test_sitl_vehicle import write_plan

pytestmark = pytest.mark.sitl


def test_a_mission_on_the_mpu9255_in_the_sitl(tmp_path) -> None:  # noqa: ANN001
    plan = write_plan(tmp_path / "short.plan")
    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, plan=str(plan), extra=["--heading", "mpu9255"]):
        gcs = Gcs(port)
        try:
            gcs.wait_type("HEARTBEAT", 30)
            config = (tmp_path / "state" / "sitl-companion.toml").read_text(encoding="utf-8")
            assert 'imu = "i2c:' in config and "compass =" not in config and "COMPASS_OFS_X" in config
            gcs.wait_ready(60)  # the IMU found, its gyro offset measured, the AHRS's heading in
            assert gcs.set_mode(10) == mavlink.MAV_RESULT_ACCEPTED  # AUTO
            gcs.arm_when_ready()
            gcs.wait_type("STATUSTEXT", 120, lambda m: m.text.startswith("Mission complete"))
            assert not [t for t in gcs.texts if "IMU" in t and "starting" not in t], gcs.texts
            assert not [t for t in gcs.texts if t.startswith("Heading lost")], gcs.texts
        finally:
            gcs.close()
