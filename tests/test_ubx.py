"""The UBX side of the GPS reader: u-blox frames (NEO-6M's NAV set and NAV-PVT), mixed with NMEA."""

from __future__ import annotations

import pytest
from pyubx2 import GET, UBXMessage

from companion.io.nmea import NmeaReader
from companion.io.ubx import GnssReader
from sitl.gps import GpsReceiver, format_rmc, format_ubx_epoch

ORIGIN = (38.4064, -110.7919)


def receiver_stream(protocol: str, seconds: float, seed: int = 4) -> list[tuple[float, bytes]]:
    """A simulated NEO-6M driving east at 0.8 m/s: (time, bytes) every 50 ms."""
    gps = GpsReceiver("neo6m", seed=seed, origin_lat_deg=ORIGIN[0], origin_lon_deg=ORIGIN[1], protocol=protocol)
    out = []
    for k in range(1, int(seconds / 0.05)):
        t = k * 0.05
        lat, lon = gps.frame.to_ll(0.8 * t, 0.0)
        out.append((t, gps.step(t, lat, lon, 1400.0, 0.8, 0.0)))
    return out


def pvt(**kw: float) -> bytes:
    fields = dict(iTOW=345_600_000, year=2026, month=12, day=15, hour=10, min=0, second=0, validDate=1,
                  validTime=1, fixType=3, gnssFixOk=1, numSV=11, lon=ORIGIN[1], lat=ORIGIN[0], hMSL=1_380_000,
                  hAcc=900, velN=0, velE=800, gSpeed=800, headMot=90.0)
    fields.update(kw)
    return UBXMessage("NAV", "NAV-PVT", GET, **fields).serialize()


def test_ubx_stream_gives_the_same_fixes_as_the_nmea_stream_of_the_same_receiver() -> None:
    """Same seed, same errors, same dropouts: only the encoding differs (UBX has finer resolution)."""
    seconds = 1200.0  # long enough for the NEO-6M model's dropouts (a few per hour)
    ubx, nmea = GnssReader(), NmeaReader()
    ubx_fixes = [f for _, data in receiver_stream("ubx", seconds) for f in ubx.feed(data)] + ubx.flush()
    nmea_fixes = [f for _, data in receiver_stream("nmea", seconds) for f in nmea.feed(data)] + nmea.flush()
    assert len(ubx_fixes) == len(nmea_fixes) > 5000
    assert [f.valid for f in ubx_fixes] == [f.valid for f in nmea_fixes]
    assert not all(f.valid for f in ubx_fixes), "the run should include a dropout"
    for u, n in zip(ubx_fixes, nmea_fixes, strict=True):
        assert u.utc_time_s == pytest.approx(n.utc_time_s, abs=1e-6)
        if n.valid:
            # NMEA here carries 5 decimals of a minute (1.7e-7 degree); UBX 1e-7 degree.
            assert u.lat_deg == pytest.approx(n.lat_deg, abs=3e-7)
            assert u.lon_deg == pytest.approx(n.lon_deg, abs=3e-7)
            assert u.speed_mps == pytest.approx(n.speed_mps, abs=0.006)  # VELNED is in cm/s
            assert u.num_sats == n.num_sats and u.fix_quality == n.fix_quality == 1
            assert u.hdop == pytest.approx(n.hdop, abs=0.015)  # both round to 0.01
    assert ubx.bad_frames == 0 and ubx.ubx_frames == 4 * len(ubx_fixes)


def test_bytes_split_anywhere_give_the_same_fixes() -> None:
    data = b"".join(d for _, d in receiver_stream("ubx", 6.0))
    whole = GnssReader().feed(data)
    one_by_one = GnssReader()
    split = [f for i in range(len(data)) for f in one_by_one.feed(data[i : i + 1])]
    assert split == whole and len(whole) >= 25


def test_a_corrupt_frame_is_counted_and_the_stream_recovers() -> None:
    good = format_ubx_epoch(1000, ORIGIN, 1400.0, 0.0, 0.8, 8, 1.2)
    bad = bytearray(format_ubx_epoch(1200, ORIGIN, 1400.0, 0.0, 0.8, 8, 1.2))
    bad[20] ^= 0xFF  # inside the first frame's payload: its checksum no longer matches
    after = format_ubx_epoch(1400, ORIGIN, 1400.0, 0.0, 0.8, 8, 1.2) + format_ubx_epoch(1600, ORIGIN, 1400.0,
                                                                                         0.0, 0.8, 8, 1.2)
    reader = GnssReader()
    fixes = reader.feed(good + b"\x00\xff garbage \xb5" + bytes(bad) + after) + reader.flush()
    assert reader.bad_frames >= 1
    assert [round(f.utc_time_s, 1) for f in fixes if f.valid][-2:] == [round((1.4 - 18) % 86400, 1),
                                                                       round((1.6 - 18) % 86400, 1)]
    assert all(f.lat_deg == pytest.approx(ORIGIN[0]) for f in fixes if f.lat_deg is not None)


def test_nmea_alone_still_works_and_is_ignored_once_ubx_positions_arrive() -> None:
    reader = GnssReader()
    rmc = format_rmc("100000.00", "151226", ("3824.38400,N", "11047.51400,W"), 0.5, 90.0)
    assert len(reader.feed(rmc + format_rmc("100000.20", "151226", ("3824.38400,N", "11047.51400,W"), 0.5, 90.0))) == 1
    fixes = reader.feed(pvt() + rmc.replace(b"100000.00", b"100000.40"))
    assert len(fixes) == 1 and fixes[0].lat_deg == pytest.approx(ORIGIN[0])
    later = reader.feed(format_rmc("100000.60", "151226", ("3824.38400,N", "11047.51400,W"), 0.5, 90.0) + pvt(
        iTOW=345_600_200, second=0, nano=200_000_000))
    assert len(later) == 1 and later[0].utc_time_s == pytest.approx(36000.2)
    assert reader.nmea_fixes_dropped >= 1


def test_nav_pvt_fix_kinds() -> None:
    reader = GnssReader()
    (fix,) = reader.feed(pvt())
    assert fix.valid and fix.fix_quality == 1 and fix.num_sats == 11
    assert fix.speed_mps == pytest.approx(0.8) and fix.course_deg == pytest.approx(90.0)
    assert fix.alt_m == pytest.approx(1380.0) and fix.utc_time_s == pytest.approx(36000.0)
    (rtk,) = reader.feed(pvt(carrSoln=2, diffSoln=1))
    assert rtk.valid and rtk.fix_quality == 4
    (flt,) = reader.feed(pvt(carrSoln=1, diffSoln=1))
    assert flt.fix_quality == 5
    (none,) = reader.feed(pvt(fixType=0, gnssFixOk=0))
    assert not none.valid and none.fix_quality == 0
    (no_ok,) = reader.feed(pvt(fixType=3, gnssFixOk=0))  # a 3D solution the receiver itself does not trust
    assert not no_ok.valid


def test_posllh_without_nav_sol_is_judged_by_its_accuracy_and_the_epoch_set_is_learnt() -> None:
    def posllh(itow: int, hacc_mm: int) -> bytes:
        return UBXMessage("NAV", "NAV-POSLLH", GET, iTOW=itow, lat=ORIGIN[0], lon=ORIGIN[1], hMSL=1_380_000,
                          hAcc=hacc_mm).serialize()

    reader = GnssReader()
    assert reader.feed(posllh(1000, 2500)) == []  # the first epoch: its message set is not known yet
    first, second = reader.feed(posllh(1200, 2500))  # a new iTOW closes it; POSLLH alone is an epoch now
    assert first.valid and first.fix_quality is None and first.speed_mps is None
    assert second.valid and second.utc_time_s == pytest.approx((1.2 - 18) % 86400)
    (lost,) = reader.feed(posllh(1400, 4_000_000))  # emitted at once, and a 4 km hAcc is no fix
    assert not lost.valid


@pytest.mark.sitl
def test_the_companion_drives_on_ubx_from_the_receiver_pty(tmp_path) -> None:
    """rover-companion sitl --gps-protocol ubx: the real runtime reads the NEO-6M's UBX from its pty."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from companion.nav.geo import LocalFrame, haversine_m
    from tests.sitl_gcs import Gcs, free_udp_port, sitl_process, waypoint

    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, speedup=5.0, extra=["--gps-protocol", "ubx"]):
        gcs = Gcs(port)
        try:
            raw = gcs.wait_type("GPS_RAW_INT", 30, lambda m: m.fix_type >= 3)
            assert raw.satellites_visible >= 4 and raw.eph < 500
            pos = gcs.wait_type("GLOBAL_POSITION_INT", 5)
            target = LocalFrame(pos.lat / 1e7, pos.lon / 1e7).to_ll(0.0, 12.0)
            gcs.arm_when_ready()
            item = waypoint(0, *target)
            item.current = 2  # QGC's "go to location"
            gcs.mav.send(item)
            assert gcs.wait_type("MISSION_ACK", 5).type == mavlink.MAV_MISSION_ACCEPTED
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and "go-to point" in m.text, 60, "arrival")
            end = gcs.wait_type("GLOBAL_POSITION_INT", 5)
        finally:
            gcs.close()
    assert haversine_m(end.lat / 1e7, end.lon / 1e7, *target) < 1.0
