"""The IMU board mounted turned (AHRS_ORIENTATION, ArduPilot's Rotation enum): the rotations are ArduPilot's, the
companion's IMU path (``companion.io.imu.ImuPort``: driver, orientation, AHRS) reads a turned simulated MPU-9255
right when told how it is mounted and wrong by about the mounting when not, the change takes effect at once but
waits for the disarm, and QGC's accelerometer and compass calibrations (a pymavlink ground station sending what
QGC sends) work on a turned chip."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.clock import ManualClock
from companion.io.imu import ImuPort
from companion.io.mpu9255 import AccelCalibration, MagCalibration
from companion.nav.board_orientation import Rotation, rotate
from companion.params import find_def
from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
from sitl.lockstep import IMU_URL, run_sim
from sitl.memline import MemoryLine
from sitl.mpu9255_sim import FieldModel, SimMpu9255
from tests.test_accel_cal import STEP_S, Rig, _mul, _rx, _ry, _six_positions

MOUNTS = (Rotation.YAW_90, Rotation.ROLL_180, Rotation.PITCH_180)


def _wrap(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


# ----- the rotations ---------------------------------------------------------------------------------------------
def test_the_numbers_and_vectors_are_ardupilots() -> None:
    # AP_Math/rotations.h's numbers, and (1, 1, 1) rotated as AP_Math/tests/test_rotations.cpp's TEST_ROTATION has it
    assert (Rotation.YAW_90, Rotation.ROLL_180, Rotation.PITCH_180, Rotation.ROLL_90_YAW_270) == (2, 8, 12, 37)
    assert (Rotation.PITCH_7, Rotation.ROLL_45, Rotation.ROLL_315) == (41, 42, 43)
    expected = {Rotation.YAW_90: (-1, 1, 1), Rotation.ROLL_180: (1, -1, -1), Rotation.PITCH_180: (-1, 1, -1),
                Rotation.ROLL_90_YAW_270: (-1, -1, 1), Rotation.PITCH_315: (0, 1, math.sqrt(2)),
                Rotation.ROLL_90_PITCH_315: (0, -1, math.sqrt(2)), Rotation.ROLL_45: (1, 0, math.sqrt(2)),
                Rotation.ROLL_315: (1, math.sqrt(2), 0),
                Rotation.ROLL_90_PITCH_68_YAW_293: (-0.40663092252764576, -1.5839677018260314, -0.5706992311334198),
                Rotation.PITCH_7: (1.1144154950464695, 1, 0.8706768082361745)}
    for r, v in expected.items():
        assert rotate(r, (1.0, 1.0, 1.0)) == pytest.approx(v, abs=1e-5), r.name
    for r in Rotation:
        m = r.matrix
        assert np.allclose(m @ m.T, np.eye(3)) and np.linalg.det(m) == pytest.approx(1.0), r.name
        assert Rotation.from_label(r.label) is r and Rotation.from_label(str(int(r))) is r
    # YAW_90: the board's arrow (its X) points along the rover's right (its Y)
    assert rotate(Rotation.YAW_90, (1.0, 0.0, 0.0)) == pytest.approx((0.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="unknown board orientation"):
        Rotation.from_label("sideways")
    defn = find_def("AHRS_ORIENTATION")
    assert defn is not None and defn.max_value == 43 and "2:Yaw90" in defn.values and "8:Roll180" in defn.values


# ----- the heading at rest on a turned chip ----------------------------------------------------------------------
def _at_rest(seed: int, mount: Rotation, told: Rotation, heading: float) -> tuple[float, float, float]:
    """(heading error, roll, pitch) of the companion's IMU path, the rover level and still, mean of the last 2 s of
    10 s, with the calibration that undoes the chip's errors in the axes the companion is told."""
    field = FieldModel()
    chip = SimMpu9255(seed, start_heading_deg=heading, mount=mount, field=field)
    p = {**chip.calibration_params(told), **chip.accel_calibration_params(told)}
    port = ImuPort(IMU_URL, field.declination_deg, MagCalibration.from_params(p), bus=chip, sleep=lambda _s: None,
                   accel_calibration=AccelCalibration.from_params(p), orientation=told)
    seen = []
    for k in range(1, 201):
        t = k * 0.05
        chip.advance(t, heading, 0.0, (0.0, 0.0))
        out = port.poll(t)
        if out is not None and port.ready and t > 8.0:
            seen.append((_wrap(out.heading_deg - heading), out.roll_deg, out.pitch_deg))
    assert seen, "no heading"
    return (float(np.mean([s[0] for s in seen])), float(np.mean([s[1] for s in seen])),
            float(np.mean([s[2] for s in seen])))


@pytest.mark.parametrize("mount", MOUNTS, ids=lambda r: r.label)
def test_a_turned_chip_heads_right_when_told_and_wrong_by_the_mounting_when_not(mount: Rotation) -> None:
    told = [_at_rest(3, mount, mount, h) for h in range(0, 360, 45)]
    assert max(abs(e[0]) for e in told) < 1.0  # the bound of a calibrated chip mounted flat (test_imu_calibration)
    assert max(max(abs(e[1]), abs(e[2])) for e in told) < 1.0
    untold = [_at_rest(3, mount, Rotation.NONE, h) for h in range(0, 360, 45)]
    if mount is Rotation.YAW_90:  # the arrow points right: the heading read is the rover's right's
        assert all(abs(e[0] - 90.0) < 2.0 for e in untold), untold
    elif mount is Rotation.ROLL_180:  # upside down, the arrow still forward: level is read as on its back
        assert all(abs(abs(e[1]) - 180.0) < 2.0 for e in untold), untold
    else:  # PITCH_180: upside down and the arrow backward: on its back, and the heading far off
        assert all(abs(abs(e[1]) - 180.0) < 2.0 for e in untold), untold
        assert max(abs(e[0]) for e in untold) > 45.0, untold


# ----- the parameter through the rover's program -----------------------------------------------------------------
class MountedRig(Rig):
    """tests.test_accel_cal's QGC rig, the chip mounted turned and the rover told so (AHRS_ORIENTATION)."""

    def __init__(self, tmp_path, seed: int, mount: Rotation, told: Rotation | None = None) -> None:  # noqa: ANN001
        self.sim = SimMpu9255(seed, mount=mount)
        self.gcs_line = MemoryLine("gcs")
        self.clock = ManualClock()
        told = mount if told is None else told
        config = RuntimeConfig(gcs_urls=[], state_dir=tmp_path, tlog=False, imu_url=IMU_URL,
                               param_defaults={"AHRS_ORIENTATION": int(told)})
        self.runtime = Runtime(config, clock=self.clock,
                               links=RuntimeLinks(gcs=[self.gcs_line], gps=MemoryLine("gps"), base=MemoryLine("base"),
                                                  imu=self.sim))
        self.qgc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.t = 0.0
        self.heard: list = []
        self.hold = lambda _t: None

    def set_param(self, name: str, value: float) -> None:
        self.send(mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_INT8))


def test_orientation_applies_at_once_but_not_while_armed(tmp_path) -> None:  # noqa: ANN001
    rig = MountedRig(tmp_path, 3, Rotation.YAW_90, told=Rotation.NONE)
    try:
        rig.run(4.0)
        imu = rig.runtime.imu
        assert imu is not None and imu.orientation is Rotation.NONE
        rig.set_param("AHRS_ORIENTATION", 2)
        rig.run(STEP_S)
        assert imu.orientation is Rotation.YAW_90  # the next poll turns the samples
        rig.runtime.vehicle.armed = True  # armed (the arming path needs a GPS and a base this rig has not)
        rig.set_param("AHRS_ORIENTATION", 8)
        rig.run(0.5)
        assert imu.orientation is Rotation.YAW_90  # as ArduPilot's update_orientation: never while armed
        assert "AHRS_ORIENTATION Roll180: after disarm" in rig.texts()
        rig.runtime.vehicle.armed = False
        rig.run(STEP_S)
        assert imu.orientation is Rotation.ROLL_180
    finally:
        rig.close()


@pytest.mark.parametrize("mount", (Rotation.YAW_90, Rotation.ROLL_180), ids=lambda r: r.label)
def test_qgcs_accelerometer_calibration_on_a_turned_chip(tmp_path, mount: Rotation) -> None:  # noqa: ANN001
    rig = MountedRig(tmp_path, 2, mount)
    try:
        rig.run(6.0)
        assert rig.runtime.imu is not None and rig.runtime.imu.ready
        truth = rig.sim.accel_calibration_params(mount)  # the chip's errors in the rover's axes
        rig.calibrate(1)
        rig.run(STEP_S)
        assert rig.acks(mavlink.MAV_CMD_PREFLIGHT_CALIBRATION) == [mavlink.MAV_RESULT_ACCEPTED]
        board_tilt = _mul(_rx(2.0), _ry(-1.5))
        _six_positions(rig, random.Random(2), board_tilt)
        assert "Calibration successful" in rig.texts(), rig.texts()[-6:]
        params = rig.runtime.params
        for a in "XYZ":
            assert params[f"INS_ACCOFFS_{a}"] == pytest.approx(truth[f"INS_ACCOFFS_{a}"], abs=0.02), a
            assert params[f"INS_ACCSCAL_{a}"] == pytest.approx(truth[f"INS_ACCSCAL_{a}"], abs=0.002), a
        assert math.degrees(params["AHRS_TRIM_X"]) == pytest.approx(2.0, abs=0.15)
        assert math.degrees(params["AHRS_TRIM_Y"]) == pytest.approx(-1.5, abs=0.15)
    finally:
        rig.close()


@pytest.mark.parametrize("mount", (Rotation.YAW_90, Rotation.ROLL_180), ids=lambda r: r.label)
def test_qgcs_compass_calibration_on_a_turned_chip(tmp_path, mount: Rotation) -> None:  # noqa: ANN001
    rig = MountedRig(tmp_path, 4, mount)
    rng = random.Random(4)
    try:
        rig.run(1.0)
        rig.hold = lambda _t: _random_attitude(rng)
        rig.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_DO_START_MAG_CAL, 0, 0, 0, 1, 0, 0, 0, 0))
        reports: list = []
        for _ in range(2400):  # 120 s at most
            reports += [m for m in rig.run(STEP_S) if m.get_type() == "MAG_CAL_REPORT"]
            if reports:
                break
        assert reports and reports[-1].cal_status == mavlink.MAG_CAL_SUCCESS and reports[-1].fitness < 16.0
        rig.run(STEP_S)
        truth = rig.sim.calibration_params(mount)  # the hard iron in the rover's axes
        for a in "XYZ":
            assert rig.runtime.params[f"COMPASS_OFS_{a}"] == pytest.approx(truth[f"COMPASS_OFS_{a}"], abs=20.0), a
    finally:
        rig.close()


def _random_attitude(rng: random.Random) -> tuple[tuple[float, float, float], ...]:
    q = np.array([rng.gauss(0, 1) for _ in range(4)])
    w, x, y, z = q / np.linalg.norm(q)
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def test_a_lockstep_mission_on_a_chip_mounted_upside_down_calibrated_as_a_user_does() -> None:
    """The whole path: the simulated user sets AHRS_ORIENTATION 8, runs QGC's six-position and compass calibrations
    on the upside-down chip (sitl.imu_calibration, the companion's services), then the mission on it."""
    from tests.test_imu_vehicle import _l_mission

    report = run_sim(_l_mission(), seed=4, heading="mpu9255", imu_mount="roll180", record_track=False,
                     param_values={"AHRS_ORIENTATION": int(Rotation.ROLL_180)}, max_time_s=240.0).report
    assert report["imu_mount"] == "roll180" and report["imu_cal"] == "fit"
    assert report["imu_cal_fit"]["mag_fitness_mgauss"] < 16.0
    truth = SimMpu9255(4, mount=Rotation.ROLL_180).accel_calibration_params(Rotation.ROLL_180)
    for a in "XYZ":  # the fit found the upside-down chip's errors in the rover's axes
        assert report["params"][f"INS_ACCOFFS_{a}"] == pytest.approx(truth[f"INS_ACCOFFS_{a}"], abs=0.02), a
    assert report["end_reason"] == "completed", report["gcs_texts"][-5:]
    assert report["control_stop_error_m"] < 1.0
    assert len(report["pivot_times_s"]) == 1 and report["pivot_heading_rms_deg"] < 8.0  # as flat (test_imu_vehicle)
