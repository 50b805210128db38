"""Automatic declination (COMPASS_AUTODEC, companion.nav.declination): the product's WMM2025 gives NOAA's published
test values, and within 0.5 degree of IGRF-14 (another model, by another program: the simulator's truth) at the
bundled courses' homes (MDRS, Tromso at 69.65 N, Taveuni on the antimeridian); COMPASS_DEC is set at the first
good fix and again after a move of more than 10 km, said, not saved; COMPASS_AUTODEC 0 leaves the user's value;
and a lockstep run at Tromso on the MPU-9255 gets its declination found and drives."""

from __future__ import annotations

import math
from datetime import datetime

import pytest

from companion.cli import load_mission
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.nav.declination import AutoDeclination, DeclinationReason, decimal_year, field_at
from companion.nav.geo import LocalFrame
from sitl.lockstep import run_sim
from sitl.mpu9255_sim import FieldModel

# NOAA NCEI's WMM2025_TEST_VALUES.txt (the test values of the WMM2025 report): decimal year, height above the
# ellipsoid (km), latitude, longitude; X, Y, Z, H, F (nT), I, D (degrees). Taken from public copies of the file.
NOAA_WMM2025 = [
    (2025.0, 0, 80, 0, 6521.6, 145.9, 54791.5, 6523.2, 55178.5, 83.21, 1.28),
    (2025.0, 0, 0, 120, 39677.8, -109.6, -10580.2, 39677.9, 41064.3, -14.93, -0.16),
    (2025.0, 0, -80, 240, 6117.5, 15751.9, -52022.5, 16898.1, 54698.2, -72.00, 68.78),
    (2025.0, 100, 80, 0, 6216.0, 92.4, 52598.8, 6216.7, 52964.9, 83.26, 0.85),
    (2025.0, 100, 0, 120, 37688.6, -96.2, -10152.1, 37688.7, 39032.1, -15.08, -0.15),
    (2025.0, 100, -80, 240, 5907.6, 14780.3, -49540.7, 15917.1, 52035.0, -72.19, 68.21),
    (2027.5, 0, 80, 0, 6500.8, 294.5, 54869.4, 6507.5, 55253.9, 83.24, 2.59),
    (2027.5, 0, 0, 120, 39701.6, -167.4, -10381.8, 39702.0, 41036.9, -14.65, -0.24),
    (2027.5, 0, -80, 240, 6200.7, 15730.3, -51783.7, 16908.3, 54474.2, -71.92, 68.49),
    (2027.5, 100, 80, 0, 6196.7, 233.8, 52670.5, 6201.1, 53034.3, 83.29, 2.16),
    (2027.5, 100, 0, 120, 37711.5, -148.7, -9969.8, 37711.8, 39007.4, -14.81, -0.23),
    (2027.5, 100, -80, 240, 5984.0, 14760.1, -49317.7, 15927.0, 51825.7, -72.10, 67.93),
]
COURSES = ("mdrs_urc", "tromso_high_lat", "taveuni_antimeridian")


def _home(course: str) -> tuple[float, float]:
    home = load_mission(f"companion/data/courses/{course}.plan").home
    return home.lat_deg, home.lon_deg


@pytest.mark.parametrize("row", NOAA_WMM2025, ids=lambda r: f"{r[0]}-{r[1]}km-{r[2]}-{r[3]}")
def test_the_model_gives_noaas_test_values(row: tuple) -> None:
    year, h_km, lat, lon, _x, _y, _z, _h, f_nt, inc, dec = row
    got = field_at(lat, lon, h_km * 1000.0, year)
    assert got.declination_deg == pytest.approx(dec, abs=0.006)  # the file's 0.01 degree rounding
    assert got.inclination_deg == pytest.approx(inc, abs=0.006)
    assert got.total_ut * 1000.0 == pytest.approx(f_nt, abs=0.06)  # 0.1 nT rounding


@pytest.mark.parametrize("course", COURSES)
def test_the_declination_at_the_courses_is_igrf14s_within_half_a_degree(course: str) -> None:
    lat, lon = _home(course)
    when = datetime(2026, 7, 1)
    ours = field_at(lat, lon, 0.0, decimal_year(when.timestamp())).declination_deg
    reference = FieldModel.at(lat, lon, 0.0, when)  # IGRF-14 by ppigrf: not the product's model nor its code
    assert ours == pytest.approx(reference.declination_deg, abs=0.5)
    # and the simulator's fields differ per course: Tromso dips steeply, Taveuni is south of the magnetic equator
    assert (reference.inclination_deg > 75.0) == (course == "tromso_high_lat")
    assert (reference.inclination_deg < 0.0) == (course == "taveuni_antimeridian")


def test_set_at_the_first_fix_and_again_after_ten_km() -> None:
    auto = AutoDeclination()
    epoch = datetime(2026, 3, 1).timestamp()
    assert auto.on_fix(math.nan, 18.95, 0.0, epoch) is None  # bad input: nothing set
    first = auto.on_fix(69.65, 18.95, 0.0, epoch)
    assert first is not None and first.reason is DeclinationReason.FIRST_FIX and not first.date_clamped
    assert first.declination_deg == pytest.approx(field_at(69.65, 18.95, 0.0, decimal_year(epoch)).declination_deg)
    assert len(first.text()) <= 50 and first.text().startswith("Declination ") and "WMM2025" in first.text()
    near = LocalFrame(69.65, 18.95).to_ll(0.0, 9_000.0)
    assert auto.on_fix(*near, 0.0, epoch) is None  # 9 km: not again
    far = LocalFrame(69.65, 18.95).to_ll(0.0, 11_000.0)
    again = auto.on_fix(*far, 0.0, epoch)
    assert again is not None and again.reason is DeclinationReason.MOVED and again.moved_km == pytest.approx(11.0, 0.01)
    auto.disable()  # COMPASS_AUTODEC 0, then 1 again: the next fix sets it
    assert auto.on_fix(*far, 0.0, epoch) is not None
    # a calendar clock before the model's years (a Pi without network): its first year is used, and said
    old = AutoDeclination().on_fix(69.65, 18.95, 0.0, datetime(2023, 11, 14).timestamp())
    assert old is not None and old.date_clamped


def _short_mission(course: str) -> Mission:
    """Two legs with a corner from a course's home: a pivot on the IMU's heading."""
    lat, lon = _home(course)
    frame = LocalFrame(lat, lon)
    a, b = frame.to_ll(0.0, 12.0), frame.to_ll(10.0, 12.0)
    home = MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)
    return Mission(home=home, items=(MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=a[0], lon_deg=a[1]),
                                     MissionItem(seq=2, command=MAV_CMD_NAV_WAYPOINT, lat_deg=b[0], lon_deg=b[1])))


def test_a_lockstep_run_at_tromso_finds_its_declination_and_drives() -> None:
    report = run_sim(_short_mission("tromso_high_lat"), seed=4, heading="mpu9255", imu_cal="known",
                     record_track=False, max_time_s=240.0).report
    field = report["imu_field"]
    assert field["inclination_deg"] > 75.0  # Tromso's own field, not MDRS's
    assert report["params"].get("COMPASS_DEC") is None  # the simulation gave none: the companion found it
    assert report["compass_dec_deg"] == pytest.approx(field["declination_deg"], abs=0.5)
    assert any(t.startswith("Declination ") and "from GPS (WMM2025)" in t for t in report["gcs_texts"])
    assert report["end_reason"] == "completed", report["gcs_texts"][-5:]
    assert report["control_stop_error_m"] < 1.0


def test_compass_autodec_0_keeps_the_users_declination() -> None:
    report = run_sim(_short_mission("tromso_high_lat"), seed=4, heading="mpu9255", imu_cal="known",
                     param_values={"COMPASS_AUTODEC": 0, "COMPASS_DEC": math.radians(3.0)},
                     record_track=False, max_time_s=240.0).report
    assert report["compass_dec_deg"] == pytest.approx(3.0, abs=1e-4)  # the user's, wrong as it is
    assert not any(t.startswith("Declination ") for t in report["gcs_texts"])


# ----- through the rover's program: a GPS line with NMEA, a pymavlink ground station ------------------------------
def _fix_bytes(lat: float, lon: float, hdop: float, cs: int) -> bytes:
    from sitl.gps import _angle_fields, format_gga, format_rmc, time_field

    fields = (_angle_fields(lat, 2, 5, "N", "S")[0], _angle_fields(lon, 3, 5, "E", "W")[0])
    t = time_field(cs)
    return format_rmc(t, "010726", fields, 0.0, 0.0) + format_gga(t, fields, 1, 8, hdop, 10.0)


def _rover(tmp_path, params: dict[str, float]):  # noqa: ANN001, ANN202
    import json

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion.clock import ManualClock
    from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
    from sitl.memline import MemoryLine

    gps, gcs = MemoryLine("gps"), MemoryLine("gcs")
    clock = ManualClock(epoch_start_s=datetime(2026, 7, 1).timestamp())
    runtime = Runtime(RuntimeConfig(gcs_urls=[], state_dir=tmp_path, tlog=False, param_defaults=params),
                      clock=clock, links=RuntimeLinks(gcs=[gcs], gps=gps, base=MemoryLine("base")))
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    heard: list = []

    def drive(seconds: float, lat: float, lon: float, hdop: float) -> None:
        for _ in range(int(seconds / 0.2)):
            clock.set(clock.t_s + 0.2)
            gps.feed(_fix_bytes(lat, lon, hdop, int(clock.t_s * 100) % 8_640_000))
            runtime.service(clock.t_s)
            heard.extend(m for m in parser.parse_buffer(gcs.take()) or [] if m.get_type() != "BAD_DATA")

    def saved() -> dict:
        path = tmp_path / "params.json"
        return json.loads(path.read_text())["params"] if path.exists() else {}

    return runtime, drive, heard, saved


def test_the_rover_sets_it_at_its_first_good_fix_says_so_and_does_not_save_it(tmp_path) -> None:  # noqa: ANN001
    runtime, drive, heard, saved = _rover(tmp_path, {"GPS_AUTO_CONFIG": 0})
    lat, lon = _home("tromso_high_lat")
    try:
        assert runtime.params["COMPASS_AUTODEC"] == 1 and runtime.params["COMPASS_DEC"] == 0.0
        drive(2.0, lat, lon, hdop=3.5)  # HDOP 3.5 over GPS_HDOP_GOOD's 1.4: not a fix to take it from
        assert runtime.params["COMPASS_DEC"] == 0.0
        drive(1.0, lat, lon, hdop=0.9)
        expected = field_at(lat, lon, 10.0, decimal_year(datetime(2026, 7, 1).timestamp())).declination_deg
        assert math.degrees(runtime.params["COMPASS_DEC"]) == pytest.approx(expected, abs=0.01)
        texts = [m.text for m in heard if m.get_type() == "STATUSTEXT"]
        assert texts.count(f"Declination {expected:.1f}E from GPS (WMM2025)") == 1
        assert any(m.get_type() == "PARAM_VALUE" and m.param_id == "COMPASS_DEC" for m in heard)  # GCSs see it
        runtime.param_service.set_local("WP_RADIUS", 3.0)  # a later save writes the file, without it
        assert saved().get("WP_RADIUS") == 3.0
        assert "COMPASS_DEC" not in saved()  # in RAM, as ArduPilot's set(): found again at the next start
    finally:
        runtime.close()


def test_compass_autodec_0_leaves_compass_dec_alone_on_the_rover(tmp_path) -> None:  # noqa: ANN001
    runtime, drive, heard, _saved = _rover(tmp_path, {"GPS_AUTO_CONFIG": 0, "COMPASS_AUTODEC": 0,
                                                      "COMPASS_DEC": 0.05})
    try:
        drive(2.0, *_home("taveuni_antimeridian"), hdop=0.9)
        assert runtime.params["COMPASS_DEC"] == 0.05
        assert not any(m.get_type() == "STATUSTEXT" and m.text.startswith("Declination") for m in heard)
    finally:
        runtime.close()
