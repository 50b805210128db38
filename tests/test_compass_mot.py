"""Motor interference on the IMU's compass (companion.nav.compass_mot, companion.mavlink.compass_mot): the
compass/motor calibration measures each motor's field on the simulated MPU-9255 (whose motor field follows
the duty, as the world's motors drive it), and with its compensation the heading of a rover standing with its
motors running is within a fraction of a degree; without it, degrees off, and with ArduPilot's throttle type
alone a pivot's duties (one motor forward, one back) are not compensated."""

from __future__ import annotations

import math

import pytest

from companion.io.mpu9255 import AccelCalibration, MagCalibration, Mpu9255
from companion.mavlink.compass_mot import PROFILE, CompassMotRefusal, CompassMotService, is_compassmot
from companion.nav.ahrs import Ahrs, AhrsConfig
from companion.nav.compass_mot import CompassMotFit, MotCompType, MotorCompensation
from sitl.imu_calibration import ImuCal, imu_cal_params
from sitl.mpu9255_sim import SimMpu9255


@pytest.mark.parametrize("seed", [0, 3])
def test_the_fit_finds_each_motors_field(seed: int) -> None:
    chip = SimMpu9255(seed)
    fit, result = imu_cal_params(chip, seed, ImuCal.FIT)
    known = chip.motor_compensation_params()
    assert result is not None and 0.0 < result.motor_interference_pct < 30.0  # ArduPilot's "acceptable"
    assert fit["COMPASS_MOT_TYPE"] == 1.0 and fit["COMPASS_PMOT_EN"] == 1.0
    # The compass fit's soft iron has a scale of its own (the field's strength from the readings): the motor
    # vectors, measured in that corrected field, share it; within 8 % of the truth's size.
    for prefix in ("COMPASS_MOT", "COMPASS_PMOT1", "COMPASS_PMOT2"):
        f = [fit[f"{prefix}_{a}"] for a in "XYZ"]
        k = [known[f"{prefix}_{a}"] for a in "XYZ"]
        err = math.dist(f, k)
        assert err < 0.08 * math.hypot(*k) + 2.0, (prefix, f, k)


def _heading_errors(seed: int, params: dict[str, float], duty: tuple[float, float]) -> list[float]:
    """The AHRS's heading against the truth, the rover standing on 8 headings with its motors at ``duty``
    (wheels off the ground), the last 2 s of 10."""
    errors = []
    for heading in range(0, 360, 45):
        chip = SimMpu9255(seed, start_heading_deg=heading)
        driver = Mpu9255(chip, sleep=lambda _s: None)
        driver.start()
        ahrs = Ahrs(AhrsConfig(rate_hz=driver.rate_hz), math.degrees(params["COMPASS_DEC"]),
                    MagCalibration.from_params(params), AccelCalibration.from_params(params),
                    MotorCompensation.from_params(params))
        seen = []
        for k in range(1, 201):
            t = k * 0.05
            chip.advance(t, heading, 0.0, duty)
            out = ahrs.update(driver.read_fifo(), driver.read_mag(), duty)
            if out is not None and t > 8.0:
                seen.append((out.heading_deg - heading + 180.0) % 360.0 - 180.0)
        errors.append(sum(seen) / len(seen))
    return errors


@pytest.mark.parametrize("seed", [0, 3])
def test_the_heading_with_the_motors_running_needs_the_compensation(seed: int) -> None:
    fit, _ = imu_cal_params(SimMpu9255(seed), seed, ImuCal.FIT)
    off = {**fit, "COMPASS_MOT_TYPE": 0.0, "COMPASS_PMOT_EN": 0.0}
    throttle_only = {**fit, "COMPASS_PMOT_EN": 0.0}
    for duty in ((0.7, 0.7), (0.7, -0.7)):  # driving straight; a pivot
        worst_fit = max(abs(e) for e in _heading_errors(seed, fit, duty))
        worst_off = max(abs(e) for e in _heading_errors(seed, off, duty))
        assert worst_fit < 1.0, duty
        assert worst_off > 2.0 and worst_off > 4.0 * worst_fit, duty
    worst_throttle_pivot = max(abs(e) for e in _heading_errors(seed, throttle_only, (0.7, -0.7)))
    assert worst_throttle_pivot > 2.0  # the throttle (mean duty) of a pivot is 0


def test_compensation_from_parameters() -> None:
    assert not MotorCompensation.from_params({}).active
    assert MotorCompensation.from_params({"COMPASS_MOT_TYPE": 7}).kind is MotCompType.DISABLED  # unknown: off
    thr = MotorCompensation.from_params({"COMPASS_MOT_TYPE": 1, "COMPASS_MOT_X": 100.0, "COMPASS_MOT_Z": -20.0})
    assert thr.offset_ut(0.5, 0.5) == pytest.approx((5.0, 0.0, -1.0))
    assert thr.offset_ut(0.5, -0.5) == pytest.approx((0.0, 0.0, 0.0))
    per = MotorCompensation.from_params({"COMPASS_MOT_TYPE": 1, "COMPASS_MOT_X": 100.0, "COMPASS_PMOT_EN": 1,
                                         "COMPASS_PMOT1_X": 40.0, "COMPASS_PMOT2_Y": -30.0})
    assert per.offset_ut(0.5, -0.5) == pytest.approx((2.0, 1.5, 0.0))  # per motor wins, as ArduPilot's


def test_the_fit_refuses_what_cannot_be_told_apart() -> None:
    field = [(20.0, 5.0, 40.0)] * 40
    assert CompassMotFit.from_samples([(0.5, 0.5)] * 20 + [(0.0, 0.0)] * 20, field) is None  # always together
    assert CompassMotFit.from_samples([(d / 40, 0.0) for d in range(40)], field) is None  # the right never ran
    assert CompassMotFit.from_samples([(0.5, 0.0)] * 5, field[:5]) is None
    nan = [(math.nan, 0.0, 0.0)] * 40
    assert CompassMotFit.from_samples([(d / 40, -d / 80 + (d % 2) * 0.5) for d in range(40)], nan) is None


def test_the_command_is_refused_typed() -> None:
    assert is_compassmot((0, 0, 0, 0, 0, 1, 0)) and not is_compassmot((0, 0, 0, 0, 1, 0, 0))
    assert not is_compassmot((1, 0, 0, 0, 0, 1, 0))
    ok = {"armed": False, "imu_running": True, "moving": False, "other_calibration": False, "base_ready": True,
          "calibration": MagCalibration()}
    for change, refusal in (({"armed": True}, CompassMotRefusal.ARMED),
                            ({"imu_running": False}, CompassMotRefusal.NO_IMU),
                            ({"moving": True}, CompassMotRefusal.MOVING),
                            ({"other_calibration": True}, CompassMotRefusal.CALIBRATING),
                            ({"base_ready": False}, CompassMotRefusal.NO_BASE)):
        service = CompassMotService()
        _result, got, out = service.command(0, 0.0, **{**ok, **change})
        assert got is refusal and not service.running and service.duty(0.1) is None and out.texts
    service = CompassMotService()
    assert service.command(0, 0.0, **ok)[1] is None and service.duty(0.1) == PROFILE[0]
    assert service.command(0, 0.2, **ok)[1] is CompassMotRefusal.CALIBRATING  # twice


class Stand:
    """The rover's program on a manual clock with its wheels off the ground: the base's stand-in applies the
    motor commands, the simulated chip stands level and still and feels the field of the duty the base
    applied; a Mission Planner-like pymavlink client on the ground-station line."""

    def __init__(self, tmp_path, seed: int, base: bool = True) -> None:  # noqa: ANN001
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        from companion.clock import ManualClock
        from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
        from sitl.base_standin import BaseStandin
        from sitl.lockstep import IMU_URL
        from sitl.memline import MemoryLine

        self.mavlink = mavlink
        self.chip = SimMpu9255(seed)
        cal = {**self.chip.calibration_params(), **self.chip.accel_calibration_params()}  # calibrated before
        self.base = BaseStandin() if base else None
        self.gcs_line, self.base_line = MemoryLine("gcs"), MemoryLine("base")
        self.clock = ManualClock()
        self.runtime = Runtime(RuntimeConfig(gcs_urls=[], state_dir=tmp_path, tlog=False, imu_url=IMU_URL,
                                             param_defaults=cal),
                               clock=self.clock, links=RuntimeLinks(gcs=[self.gcs_line], gps=MemoryLine("gps"),
                                                                    base=self.base_line, imu=self.chip))
        self.mp = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.t = 0.0
        self.heard: list = []
        self.outputs: list[tuple[float, float]] = []

    def run(self, seconds: float) -> list:
        new = []
        for _ in range(int(round(seconds / 0.05))):
            self.t += 0.05
            self.clock.set(self.t)
            duty = self.base.outputs if self.base is not None else (0.0, 0.0)
            self.outputs.append(duty)
            self.chip.advance(self.t, 30.0, 0.0, duty)
            if self.base is not None:
                self.base_line.feed(self.base.tick(self.t))
            self.runtime.service(self.t)
            if self.base is not None:
                self.base.receive(self.base_line.take(), self.t)
            new += [m for m in self.parser.parse_buffer(self.gcs_line.take()) or [] if m.get_type() != "BAD_DATA"]
        self.heard += new
        return new

    def send(self, msg) -> None:  # noqa: ANN001
        self.gcs_line.feed(msg.pack(self.mp))

    def compassmot(self) -> None:
        """Mission Planner's "Start" of Compass/Motor Calib: MAV_CMD_PREFLIGHT_CALIBRATION, param6 = 1."""
        m = self.mavlink
        self.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 0, 0, 0, 0, 0, 1, 0))

    def acks(self, heard: list) -> list[int]:
        return [m.result for m in heard if m.get_type() == "COMMAND_ACK"
                and m.command == self.mavlink.MAV_CMD_PREFLIGHT_CALIBRATION]

    def texts(self, heard: list) -> list[str]:
        return [m.text for m in heard if m.get_type() == "STATUSTEXT"]


def test_mission_planners_compassmot_runs_the_motors_and_saves_the_compensation(tmp_path) -> None:  # noqa: ANN001
    from companion.vehicle import PrearmProblem

    stand = Stand(tmp_path, 0)
    try:
        stand.run(6.0)  # the IMU's start-up (gyro offset, Fusion), the base link up
        assert stand.runtime.imu.ready and stand.outputs[-1] == (0.0, 0.0)
        stand.compassmot()
        heard = stand.run(1.0)
        assert stand.acks(heard) == [stand.mavlink.MAV_RESULT_ACCEPTED]
        assert "Starting calibration" in stand.texts(heard)
        assert PrearmProblem.COMPASS_CALIBRATING in stand.runtime.vehicle.prearm_failures(stand.t)
        assert not stand.runtime.vehicle.armed
        heard += stand.run(len(PROFILE) * 1.5 + 1.0)
        ran = {d for d in stand.outputs if d != (0.0, 0.0)}
        assert (0.75, 0.0) in ran and (0.0, -0.75) in ran and (0.75, 0.75) in ran  # the base applied the profile
        status = [m for m in heard if m.get_type() == "COMPASSMOT_STATUS"]
        assert len(status) >= 2 * len(PROFILE) * 1.5 * 0.8 and max(m.throttle for m in status) == 750
        assert "Calibration successful" in stand.texts(heard)
        assert stand.acks(heard) == [stand.mavlink.MAV_RESULT_ACCEPTED] * 2  # at the start, and when done
        assert stand.outputs[-1] == (0.0, 0.0)  # neutral again
        params = stand.runtime.params
        known = stand.chip.motor_compensation_params()  # the compass calibration is the known one: same scale
        for name in ("COMPASS_PMOT1_X", "COMPASS_PMOT1_Y", "COMPASS_PMOT2_Z", "COMPASS_MOT_X"):
            assert params[name] == pytest.approx(known[name], abs=3.0), name
        assert params["COMPASS_PMOT_EN"] == 1 and params["COMPASS_MOT_TYPE"] == 1
        assert any(m.get_type() == "PARAM_VALUE" and m.param_id == "COMPASS_PMOT1_X" for m in heard)
        assert PrearmProblem.COMPASS_CALIBRATING not in stand.runtime.vehicle.prearm_failures(stand.t)
    finally:
        stand.runtime.close()


def test_a_ground_stations_ack_ends_it_saving_only_a_whole_fit(tmp_path) -> None:  # noqa: ANN001
    """QGC's Next / Mission Planner's Finish (a COMMAND_ACK) ends it, as on ArduPilot: before the right motor
    ran there is nothing to fit ("Failed", nothing saved); after both ran, what was measured is saved."""
    for ended_after_s, saved in ((4.0, False), (20.0, True)):
        stand = Stand(tmp_path / str(ended_after_s), 3)
        try:
            stand.run(6.0)
            stand.compassmot()
            stand.run(ended_after_s)
            assert any(d != (0.0, 0.0) for d in stand.outputs[-20:])
            stand.send(stand.mavlink.MAVLink_command_ack_message(0, 1))  # QGC's Next: command 0, result 1
            heard = stand.run(1.0)
            assert "Compassmot ended by the ground station" in stand.texts(heard)
            assert stand.outputs[-1] == (0.0, 0.0) and not stand.runtime.compass_mot.running
            m = stand.mavlink
            assert stand.acks(heard) == [m.MAV_RESULT_ACCEPTED if saved else m.MAV_RESULT_FAILED]
            assert stand.runtime.params["COMPASS_PMOT_EN"] == (1 if saved else 0)
            assert ("Calibration successful" if saved else "Failed") in stand.texts(heard)
        finally:
            stand.runtime.close()


def test_refused_without_a_base_and_while_turning(tmp_path) -> None:  # noqa: ANN001
    stand = Stand(tmp_path / "a", 3, base=False)
    try:
        stand.run(6.0)
        stand.compassmot()
        heard = stand.run(0.5)
        assert stand.acks(heard) == [stand.mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
        assert "Compassmot: base not connected or killed" in stand.texts(heard)
    finally:
        stand.runtime.close()
    stand = Stand(tmp_path / "b", 3)
    try:
        stand.run(6.0)
        heading = [30.0]

        def turning(t: float, _h: float, speed: float, duty: tuple[float, float]) -> None:
            heading[0] += 1.0  # 20 deg/s: carried round, or on the ground
            SimMpu9255.advance(stand.chip, t, heading[0], speed, duty)

        stand.chip.advance = turning  # type: ignore[method-assign]
        stand.run(1.0)
        stand.compassmot()
        heard = stand.run(0.5)
        assert stand.acks(heard) == [stand.mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
        assert any("rover moving" in t for t in stand.texts(heard))
    finally:
        stand.runtime.close()


def test_a_kill_stops_it_at_once(tmp_path) -> None:  # noqa: ANN001
    stand = Stand(tmp_path, 4)
    try:
        stand.run(6.0)
        stand.compassmot()
        stand.run(3.0)
        assert stand.outputs[-1] != (0.0, 0.0)
        m = stand.mavlink  # QGC's Emergency Stop
        stand.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0))
        heard = stand.run(1.0)
        assert "Compassmot stopped: kill" in stand.texts(heard)
        assert stand.outputs[-1] == (0.0, 0.0) and stand.base.logic.killed
        assert not stand.runtime.compass_mot.running and stand.runtime.params["COMPASS_PMOT_EN"] == 0
    finally:
        stand.runtime.close()
