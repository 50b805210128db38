"""The IMU as the rover's heading source: a lockstep mission driven on the MPU-9255 (the companion's own
driver and AHRS reading the register-level simulated chip), the pre-arm refusal when the configured IMU
is missing, and the heading failsafe when headings stop while driving."""

from __future__ import annotations

from companion.clock import ManualClock
from companion.commander import FailsafeKind, FlightMode
from companion.io.mpu9255 import ImuFault
from companion.mavlink.texts import prearm_text
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
from companion.vehicle import ACCEPTED, DENIED, FailsafeTriggered, PrearmFailed, PrearmProblem
from sitl.imu_calibration import calibrate_imu
from sitl.lockstep import IMU_URL, run_sim
from sitl.memline import MemoryLine
from sitl.mpu9255_sim import FieldModel, SimMpu9255
from tests.vehicle_helpers import FRAME, HOME, feed_sensors, make_vehicle


def _l_mission() -> Mission:
    """Two legs with a 90-degree corner: a pivot turn on the IMU's heading."""
    a, b = FRAME.to_ll(0.0, 12.0), FRAME.to_ll(10.0, 12.0)
    home = MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1])
    return Mission(home=home, items=(MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=a[0], lon_deg=a[1]),
                                     MissionItem(seq=2, command=MAV_CMD_NAV_WAYPOINT, lat_deg=b[0], lon_deg=b[1])))


def test_a_lockstep_mission_on_the_mpu9255() -> None:
    report = run_sim(_l_mission(), seed=4, heading="mpu9255", record_track=False, max_time_s=240.0).report
    assert report["heading"] == "mpu9255"
    # calibrated before the mission by the companion's own fits, not the truth, in the course's field (IGRF-14)
    fitted = calibrate_imu(4, field=FieldModel.at(HOME[0], HOME[1])).params
    assert report["imu_cal"] == "fit" and report["imu_cal_fit"]["mag_fitness_mgauss"] < 16.0
    assert all(report["params"][name] == value for name, value in fitted.items())
    assert report["params"]["INS_ACCOFFS_X"] != SimMpu9255(4).accel_calibration_params()["INS_ACCOFFS_X"]
    assert report["end_reason"] == "completed", report["gcs_texts"]
    assert "PreArm: IMU starting, keep still" in report["gcs_texts"]  # the gyro offset is measured first
    assert report["control_stop_error_m"] < 1.0
    assert report["final_stop_error_m"] < 6.0  # the NEO-6M's own error dominates
    assert len(report["pivot_times_s"]) == 1 and 1.0 < report["pivot_times_s"][0] < 10.0  # the corner's pivot
    assert report["pivot_heading_rms_deg"] < 8.0  # the AHRS's heading against the truth while turning on the spot


def _runtime_with(imu: SimMpu9255, tmp_path) -> tuple[Runtime, ManualClock]:  # noqa: ANN001
    clock = ManualClock()
    config = RuntimeConfig(gcs_urls=[], state_dir=tmp_path, tlog=False, imu_url=IMU_URL)
    links = RuntimeLinks(gcs=[MemoryLine("gcs")], gps=MemoryLine("gps"), base=MemoryLine("base"), imu=imu)
    return Runtime(config, clock=clock, links=links), clock


def test_a_missing_imu_refuses_arming_with_a_clear_text(tmp_path) -> None:  # noqa: ANN001
    imu = SimMpu9255(0)
    imu.present = False
    runtime, clock = _runtime_with(imu, tmp_path)
    try:
        for k in range(1, 61):
            clock.set(k * 0.05)
            runtime.service(k * 0.05)
        vehicle = runtime.vehicle
        assert vehicle.arm(3.0).code == DENIED
        failed = [e for e in vehicle.take_events() if isinstance(e, PrearmFailed)]
        assert failed and PrearmProblem.IMU_FAILED in failed[0].problems
        assert failed[0].imu_fault is ImuFault.NO_DEVICE
        assert "IMU not found on I2C" in prearm_text(failed[0].problems, failed[0].breach, failed[0].imu_fault)
        imu.present = True  # plugged in: found at the next retry, then measuring the gyro offset at rest
        for k in range(61, 121):
            t = k * 0.05
            clock.set(t)
            imu.advance(t, 0.0, 0.0, (0.0, 0.0))
            runtime.service(t)
        assert runtime.imu is not None and runtime.imu.fault is None
        assert PrearmProblem.IMU_STARTING in vehicle.prearm_failures(6.0)
    finally:
        runtime.close()


def test_headings_that_stop_while_driving_hold_the_rover() -> None:
    v = make_vehicle(mission=_l_mission())
    t = feed_sensors(v, 0.0, 3.0)
    v.on_gcs_heartbeat(t)
    assert v.arm(t).code == ACCEPTED and v.set_mode(int(FlightMode.AUTO), t).code == ACCEPTED
    v.step(t)
    lat, lon = HOME
    events = []
    for k in range(1, 60):  # fixes and the base go on; no heading arrives any more
        now = t + k * 0.05
        if k % 4 == 0:
            v.on_gps(lat, lon, 0.0, 0.0, True, now)
        v.on_base(v.base, now)
        events += v.step(now).events
    held = [e for e in events if isinstance(e, FailsafeTriggered) and e.kind is FailsafeKind.HEADING_LOST]
    assert held and held[0].mode is FlightMode.HOLD
    assert v.mode is FlightMode.HOLD and FailsafeKind.HEADING_LOST in v.active_failsafes


def test_a_silent_imu_is_a_failsafe_while_driving() -> None:
    v = make_vehicle(mission=_l_mission())
    v.on_imu_status(True, None)
    t = feed_sensors(v, 0.0, 3.0)
    assert v.arm(t).code == ACCEPTED and v.set_mode(int(FlightMode.AUTO), t).code == ACCEPTED
    v.on_imu_status(False, ImuFault.SILENT)  # headings may still be fresh: the fault alone holds
    events = v.step(t + 0.05).events
    assert any(isinstance(e, FailsafeTriggered) and e.kind is FailsafeKind.HEADING_LOST for e in events)
    assert v.mode is FlightMode.HOLD


def test_the_config_file_names_the_imu(tmp_path) -> None:  # noqa: ANN001
    import pytest

    good = tmp_path / "rover.toml"
    good.write_text('imu = "i2c:/dev/i2c-1:0x68"\n', encoding="utf-8")
    assert RuntimeConfig.from_toml(good).imu_url == "i2c:/dev/i2c-1:0x68"
    for text, words in (('imu = "/dev/i2c-1"\n', "expected i2c:"),
                        ('imu = "i2c:/dev/i2c-1:0x68"\ncompass = "/dev/ttyUSB1:4800"\n', "not both")):
        bad = tmp_path / "bad.toml"
        bad.write_text(text, encoding="utf-8")
        with pytest.raises(ValueError, match=words):
            RuntimeConfig.from_toml(bad)


def test_sys_status_shows_the_imus_gyro_and_accelerometer() -> None:
    from companion.mavlink import telemetry
    from companion.mavlink.telemetry import SENSOR_3D_ACCEL, SENSOR_3D_GYRO, VehicleSnapshot

    both = SENSOR_3D_GYRO | SENSOR_3D_ACCEL
    none = telemetry.sys_status(VehicleSnapshot())
    assert not none.onboard_control_sensors_present & both  # an NMEA compass: no gyro, no accelerometer
    starting = telemetry.sys_status(VehicleSnapshot(imu=True))
    assert starting.onboard_control_sensors_present & both == both
    assert not starting.onboard_control_sensors_health & both
    running = telemetry.sys_status(VehicleSnapshot(imu=True, imu_healthy=True))
    assert running.onboard_control_sensors_health & both == both
