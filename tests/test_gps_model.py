"""Tests of the simulated GPS receivers (sitl.gps) and compass (sitl.compass).

Statistics: the CEP tests use many independent seeds (each receiver starts its Gauss-Markov bias
from the stationary distribution), so the sample is large although each run is short; the spread
of the estimate over seed sets was measured at about 2.3 % for 800 seeds x 3 s, so the 10 % bound
is more than 4 sigma away. The direct error-model tests space samples 5 correlation times apart
(correlation exp(-5)), which the exact discretisation allows.
"""

from __future__ import annotations

import dataclasses
import math
import random
import re
import statistics
from collections.abc import Callable
from datetime import UTC, datetime

import numpy as np
import pytest

from companion.io.nmea import KNOT_MPS, GpsFix, NmeaReader
from companion.nav.geo import LocalFrame
from sitl.compass import Compass
from sitl.gps import (
    GPS_MODELS,
    FixRecord,
    GpsErrorModel,
    GpsModelSpec,
    GpsReceiver,
    gps_error_stats,
    nmea_sentence,
)

LAT_DEG, LON_DEG = 38.406, -110.792  # MDRS, Utah
FRAME = LocalFrame(LAT_DEG, LON_DEG)
START = datetime(2024, 6, 1, 12, 0, 0, tzinfo=UTC)
START_SOD_S = 12 * 3600.0
NOMINAL_CEP_M = {"neo6m": 2.5, "neo6m-sbas": 2.0, "rtk": 0.02}
QUIET = {"multipath_rate_hz": 0.0, "dropout_rate_hz": 0.0}

Truth = Callable[[float], tuple[float, float, float, float, float]]


def _still(_t_s: float) -> tuple[float, float, float, float, float]:
    return LAT_DEG, LON_DEG, 1400.0, 0.0, 0.0


def _circle(t_s: float) -> tuple[float, float, float, float, float]:
    """2 m/s on a 40 m circle about the origin, clockwise seen from above (heading increases)."""
    w = 2.0 / 40.0
    e, n = 40.0 * math.sin(w * t_s), 40.0 * math.cos(w * t_s)
    lat, lon = FRAME.to_ll(e, n)
    return lat, lon, 1400.0 + 0.1 * t_s, 2.0 * math.cos(w * t_s), -2.0 * math.sin(w * t_s)


def _run(rx: GpsReceiver, duration_s: float, truth: Truth = _still, dt_s: float = 0.05) -> list[tuple[float, bytes]]:
    """Step the receiver from 0 to duration_s inclusive; return (t_s, bytes) of non-empty steps."""
    out = []
    for i in range(round(duration_s / dt_s) + 1):
        t_s = i * dt_s
        data = rx.step(t_s, *truth(t_s))
        if data:
            out.append((t_s, data))
    return out


def _receiver(model: str | GpsModelSpec, seed: int = 1, rate_hz: float = 5.0) -> GpsReceiver:
    return GpsReceiver(model, seed, rate_hz, START, origin_lat_deg=LAT_DEG, origin_lon_deg=LON_DEG)


def _parse(chunks: list[tuple[float, bytes]]) -> tuple[list[GpsFix], NmeaReader]:
    reader = NmeaReader()
    fixes = [fix for _, data in chunks for fix in reader.feed(data)]
    assert reader.bad_sentences == 0
    return fixes, reader


def _sim_t_s(fix: GpsFix) -> float:
    assert fix.utc_time_s is not None
    return fix.utc_time_s - START_SOD_S


# --- the model table -------------------------------------------------------------------------


def test_model_table() -> None:
    assert set(GPS_MODELS) == {"neo6m", "neo6m-sbas", "rtk", "perfect"}
    for name, nominal in NOMINAL_CEP_M.items():
        assert GPS_MODELS[name].nominal_cep_m == pytest.approx(nominal, rel=0.01)
    assert GPS_MODELS["perfect"].nominal_cep_m == 0.0
    assert [GPS_MODELS[m].fix_quality for m in ("neo6m", "neo6m-sbas", "rtk", "perfect")] == [1, 2, 4, 4]
    neo = GPS_MODELS["neo6m"]
    assert (neo.white_sigma_m, neo.bias_sigma_m, neo.bias_tau_s, neo.latency_s) == (0.7, 2.0, 120.0, 0.1)
    assert neo.multipath_rate_hz == pytest.approx(1 / 300) and neo.dropout_rate_hz == pytest.approx(1 / 600)
    assert GPS_MODELS["rtk"].multipath_rate_hz == 0.0 and GPS_MODELS["perfect"].dropout_rate_hz == 0.0


def test_spec_validation() -> None:
    with pytest.raises(ValueError):
        dataclasses.replace(GPS_MODELS["neo6m"], white_sigma_m=-1.0)
    with pytest.raises(ValueError):
        dataclasses.replace(GPS_MODELS["neo6m"], bias_tau_s=0.0)
    with pytest.raises(ValueError):
        _receiver("neo7m")


# --- accuracy ------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", sorted(NOMINAL_CEP_M))
def test_long_run_cep_of_error_model(model: str) -> None:
    spec = GPS_MODELS[model]
    errors_m = []
    em = GpsErrorModel(spec, random.Random(f"cep-{model}"))
    for _ in range(20_000):
        e_m, n_m = em.advance(5.0 * spec.bias_tau_s)
        errors_m.append(math.hypot(e_m, n_m))
    cep_m = statistics.median(errors_m)
    assert cep_m == pytest.approx(NOMINAL_CEP_M[model], rel=0.10)
    assert cep_m == pytest.approx(spec.nominal_cep_m, rel=0.04)  # 0.5 % spread: a much tighter check


@pytest.mark.parametrize("model", sorted(NOMINAL_CEP_M))
def test_cep_through_nmea_matches_nominal(model: str) -> None:
    """800 receivers x 3 s at 5 Hz, default event rates, through NMEA text and NmeaReader."""
    errors_m: list[float] = []
    records: list[FixRecord] = []
    for seed in range(800):
        rx = _receiver(model, seed)
        fixes, _ = _parse(_run(rx, 3.0))
        for fix in fixes:
            if fix.valid:
                assert fix.lat_deg is not None and fix.lon_deg is not None
                errors_m.append(math.hypot(*FRAME.to_en(fix.lat_deg, fix.lon_deg)))
        records.extend(rx.fixes[: len(fixes)])
    cep_m = statistics.median(errors_m)
    assert cep_m == pytest.approx(NOMINAL_CEP_M[model], rel=0.10)
    rms_m, record_cep_m = gps_error_stats(records)
    assert record_cep_m == pytest.approx(cep_m, abs=1e-6)  # the records are what the NMEA says
    assert rms_m > cep_m


def test_perfect_model_has_zero_error_to_quantisation() -> None:
    rx = _receiver("perfect")
    fixes, _ = _parse(_run(rx, 60.0, _circle))
    assert len(fixes) == 300
    for fix in fixes:
        lat, lon, alt_m, ve, vn = _circle(_sim_t_s(fix))
        assert fix.valid and fix.fix_quality == 4
        assert fix.lat_deg is not None and fix.lon_deg is not None and fix.speed_mps is not None
        e_m, n_m = FRAME.to_en(fix.lat_deg, fix.lon_deg)
        te_m, tn_m = FRAME.to_en(lat, lon)
        assert math.hypot(e_m - te_m, n_m - tn_m) < 2e-4  # 7 decimals of minutes: 0.1 mm steps
        assert fix.speed_mps == pytest.approx(2.0, abs=0.0006 * KNOT_MPS)
        assert fix.course_deg == pytest.approx(math.degrees(math.atan2(ve, vn)) % 360.0, abs=0.006)
        assert fix.alt_m == pytest.approx(alt_m, abs=0.051)
    assert max(r.horizontal_error_m for r in rx.fixes) < 2e-4


def test_neo6m_quantisation_is_five_decimals_of_minutes() -> None:
    chunks = _run(_receiver("perfect"), 1.0, _circle)
    assert re.search(rb"GGA,\d{6}\.\d\d,\d{4}\.\d{7},N,\d{5}\.\d{7},W,", chunks[0][1])
    chunks = _run(_receiver(dataclasses.replace(GPS_MODELS["neo6m"], **QUIET)), 1.0, _circle)
    assert re.search(rb"GGA,\d{6}\.\d\d,\d{4}\.\d{5},N,\d{5}\.\d{5},W,", chunks[0][1])


@pytest.mark.parametrize("model", ["neo6m", "rtk"])
def test_bias_is_gauss_markov_with_correlation_exp_minus_one_at_tau(model: str) -> None:
    """200 000 steps of 1 s (over 1600 tau): the lag-tau autocorrelation is near exp(-1).

    Bartlett's formula for AR(1) gives a standard error of 0.019 per axis at this length.
    """
    spec = GPS_MODELS[model]
    em = GpsErrorModel(spec, random.Random(f"acf-{model}"))
    n = 200_000
    bias = np.empty((n, 2))
    for i in range(n):
        em.advance(1.0)
        bias[i] = em.bias_e_m, em.bias_n_m
    lag = round(spec.bias_tau_s)
    for axis in range(2):
        x = bias[:, axis] - bias[:, axis].mean()
        r_tau = float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))
        assert r_tau == pytest.approx(math.exp(-1.0), abs=0.08)
        assert float(x.std()) == pytest.approx(spec.bias_sigma_m, rel=0.10)
        r_1 = float(np.dot(x[:-1], x[1:]) / np.dot(x, x))
        assert r_1 == pytest.approx(math.exp(-1.0 / spec.bias_tau_s), abs=0.002)


def test_error_through_nmea_is_time_correlated() -> None:
    """Over 20 s the NEO-6M error wanders little (the bias), unlike independent 2.12 m-per-axis draws.

    Expected spread of one 20 s run per axis: sqrt(white^2 + bias drift), about 0.9 m; averaged over
    50 receivers.
    """
    spreads_m = []
    for seed in range(50):
        fixes, _ = _parse(_run(_receiver(dataclasses.replace(GPS_MODELS["neo6m"], **QUIET), seed), 20.0))
        east_m = [
            FRAME.to_en(f.lat_deg, f.lon_deg)[0] for f in fixes if f.lat_deg is not None and f.lon_deg is not None
        ]
        spreads_m.append(statistics.pstdev(east_m))
    assert 0.6 < statistics.fmean(spreads_m) < 1.2


# --- timing -------------------------------------------------------------------------------------


@pytest.mark.parametrize("dt_s", [0.05, 0.01])
def test_latency_is_100_ms(dt_s: float) -> None:
    chunks = _run(_receiver("neo6m", seed=5), 20.0, dt_s=dt_s)
    reader = NmeaReader()
    for t_s, data in chunks:
        (fix,) = reader.feed(data)
        assert t_s - _sim_t_s(fix) == pytest.approx(0.1, abs=1e-6)


def test_latency_on_an_unaligned_step_grid() -> None:
    chunks = _run(_receiver("neo6m", seed=5), 20.0, dt_s=0.03)
    reader = NmeaReader()
    for t_s, data in chunks:
        for fix in reader.feed(data):
            assert 0.1 - 1e-6 <= t_s - _sim_t_s(fix) < 0.13


@pytest.mark.parametrize("rate_hz", [1.0, 2.0, 5.0])
def test_rate_gives_the_right_number_of_epochs(rate_hz: float) -> None:
    rx = _receiver("neo6m", seed=2, rate_hz=rate_hz)
    chunks = _run(rx, 100.0)
    text = b"".join(data for _, data in chunks)
    delivered = round(100 * rate_hz)  # epochs 0 .. 100 s sampled; the one at 100 s is still in flight
    assert len(rx.fixes) == delivered + 1
    assert text.count(b"$GPRMC,") == delivered and text.count(b"$GPGGA,") == delivered
    fixes, _ = _parse(chunks)
    assert len(fixes) == delivered
    times = [_sim_t_s(f) for f in fixes]
    assert times == pytest.approx([k / rate_hz for k in range(delivered)], abs=1e-6)


def test_default_rate_is_5_hz_and_bad_rates_are_rejected() -> None:
    assert _receiver("neo6m").rate_hz == 5.0
    for bad in (0.0, 0.5, 5.5, 10.0, math.nan, math.inf):
        with pytest.raises(ValueError):
            _receiver("neo6m", rate_hz=bad)


def test_big_steps_sample_every_epoch() -> None:
    rx = _receiver("neo6m", seed=2)
    chunks = _run(rx, 10.0, dt_s=0.5)
    assert len(rx.fixes) == 51
    fixes, _ = _parse(chunks)
    assert len(fixes) == 50  # the last epoch is delivered at 10.1 s


def test_first_epoch_is_the_first_multiple_at_or_after_the_first_step() -> None:
    rx = _receiver("neo6m")
    for i in range(10):
        rx.step(7.03 + 0.05 * i, *_still(0.0))
    assert [r.epoch_t_s for r in rx.fixes] == pytest.approx([7.2, 7.4])


# --- events ---------------------------------------------------------------------------------------


def test_dropouts_emit_no_fix_sentences() -> None:
    spec = dataclasses.replace(GPS_MODELS["neo6m"], multipath_rate_hz=0.0, dropout_rate_hz=1 / 30)
    rx = _receiver(spec, seed=11)
    duration_s = 1800.0
    chunks = _run(rx, duration_s)
    fixes, _ = _parse(chunks)
    events = rx.dropout_events
    expected = duration_s * spec.dropout_rate_hz  # 60, Poisson sd 7.7
    assert abs(len(events) - expected) < 5 * math.sqrt(expected)

    def dropped(t_s: float) -> bool:
        return any(start <= t_s < end for start, end in events)

    n_invalid = 0
    for fix in fixes:
        t_s = _sim_t_s(fix)
        if dropped(t_s):
            n_invalid += 1
            assert not fix.valid
            assert fix.lat_deg is None and fix.lon_deg is None and fix.fix_quality == 0
            assert fix.speed_mps is None and fix.alt_m is None
        else:
            assert fix.valid and fix.fix_quality == 1
    assert n_invalid > 0
    assert [f.valid for f in fixes] == [r.valid for r in rx.fixes[: len(fixes)]]
    text = b"".join(data for _, data in chunks)
    assert text.count(b"GPRMC,") - text.count(b",A,") == n_invalid  # each has a status V RMC
    for start, end in events:
        assert spec.dropout_min_s <= end - start <= spec.dropout_max_s


def test_a_scheduled_dropout_is_exactly_where_asked_and_leaves_the_random_events_alone() -> None:
    plain = _receiver("neo6m", seed=5)
    spec = dataclasses.replace(GPS_MODELS["neo6m"], scheduled_dropouts_s=((30.0, 38.0),))
    scheduled = _receiver(spec, seed=5)
    _run(plain, 1200.0)
    _run(scheduled, 1200.0)
    invalid = [r.epoch_t_s for r in scheduled.fixes if not r.valid and r.epoch_t_s < 100.0]
    assert invalid == pytest.approx([30.0 + 0.2 * k for k in range(40)])  # 30.0 .. 37.8 s, at 5 Hz
    assert scheduled.dropout_events == plain.dropout_events  # the random dropouts of the seed, unchanged
    assert scheduled.multipath_events == plain.multipath_events
    with pytest.raises(ValueError, match="scheduled dropouts"):
        dataclasses.replace(GPS_MODELS["neo6m"], scheduled_dropouts_s=((5.0, 5.0),))


def test_multipath_jumps_appear_at_the_configured_rate() -> None:
    spec = dataclasses.replace(
        GPS_MODELS["neo6m"], white_sigma_m=0.05, bias_sigma_m=0.05, multipath_rate_hz=1 / 20, dropout_rate_hz=0.0
    )
    rx = _receiver(spec, seed=21)
    duration_s = 2000.0
    fixes, _ = _parse(_run(rx, duration_s))
    events = rx.multipath_events
    expected = duration_s * spec.multipath_rate_hz  # 100, Poisson sd 10
    assert abs(len(events) - expected) < 5 * math.sqrt(expected)
    for ev in events:
        assert 10.0 <= math.hypot(ev.east_m, ev.north_m) <= 30.0
        assert 0.4 <= ev.duration_s <= 2.0
    runs = 0
    previous_jumped = False
    for fix, record in zip(fixes, rx.fixes, strict=False):
        assert fix.lat_deg is not None and fix.lon_deg is not None
        error_m = math.hypot(*FRAME.to_en(fix.lat_deg, fix.lon_deg))
        jumped = error_m > 5.0
        assert jumped == record.multipath
        if jumped:
            assert 9.5 < error_m < 30.5
        else:
            assert error_m < 0.5
        runs += jumped and not previous_jumped
        previous_jumped = jumped
    # Seen in the NMEA: one run of jumped epochs per event, less the few that overlap a previous one.
    assert 0.85 * len(events) <= runs <= len(events)


def test_events_off_leaves_noise_sequence_unchanged() -> None:
    quiet = _receiver(dataclasses.replace(GPS_MODELS["neo6m"], **QUIET), seed=4)
    noisy = _receiver(dataclasses.replace(GPS_MODELS["neo6m"], multipath_rate_hz=0.1, dropout_rate_hz=0.05), seed=4)
    _run(quiet, 120.0)
    _run(noisy, 120.0)
    same = [a for a, b in zip(quiet.fixes, noisy.fixes, strict=True) if b.valid and not b.multipath]
    assert 100 < len(same) < len(quiet.fixes)
    for a, b in zip(quiet.fixes, noisy.fixes, strict=True):
        if b.valid and not b.multipath:
            assert (a.meas_lat_deg, a.meas_lon_deg) == (b.meas_lat_deg, b.meas_lon_deg)


# --- output format and determinism ---------------------------------------------------------


def test_nmea_format_like_a_neo6m() -> None:
    chunks = _run(_receiver(dataclasses.replace(GPS_MODELS["neo6m"], **QUIET), seed=8, rate_hz=1.0), 30.0, _circle)
    for _, data in chunks:
        lines = data.split(b"\r\n")
        assert lines[-1] == b"" and len(lines) == 3
        rmc, gga = lines[0], lines[1]
        assert re.fullmatch(
            rb"\$GPRMC,\d{6}\.\d\d,A,\d{4}\.\d{5},[NS],\d{5}\.\d{5},[EW],\d+\.\d{3},\d+\.\d\d,010624,,,A\*[0-9A-F]{2}",
            rmc,
        )
        assert re.fullmatch(
            rb"\$GPGGA,\d{6}\.\d\d,\d{4}\.\d{5},N,\d{5}\.\d{5},W,1,(0[6-9]|10),\d\.\d\d,\d+\.\d,M,0\.0,M,,\*[0-9A-F]{2}",
            gga,
        )
        assert rmc[7:16] == gga[7:16]  # the same epoch time
    fixes, _ = _parse(chunks)
    assert [f.utc_time_s for f in fixes[:3]] == [43200.0, 43201.0, 43202.0]
    assert all(1.0 <= (f.hdop or 0.0) <= 1.5 for f in fixes)


def test_nmea_sentence_checksum() -> None:
    body = "GPGGA,092725.00,4717.11399,N,00833.91590,E,1,08,1.01,499.6,M,48.0,M,,"
    assert nmea_sentence(body) == b"$" + body.encode() + b"*5B\r\n"  # the u-blox manual's example


def test_utc_and_date_roll_over_midnight() -> None:
    start = datetime(2024, 12, 31, 23, 59, 58, 500000)  # naive: taken as UTC
    rx = GpsReceiver("rtk", 1, 1.0, start, origin_lat_deg=LAT_DEG, origin_lon_deg=LON_DEG)
    text = b"".join(data for _, data in _run(rx, 3.0))
    assert b"GPRMC,235958.50," in text and b",311224," in text
    assert b"GPRMC,000000.50," in text and b",010125," in text


@pytest.mark.parametrize("model", sorted(GPS_MODELS))
def test_same_seed_same_bytes_different_seed_different(model: str) -> None:
    def stream(seed: int) -> bytes:
        return b"".join(data for _, data in _run(_receiver(model, seed), 60.0, _circle))

    assert stream(1) == stream(1)
    if model != "perfect":
        assert stream(1) != stream(2)
    else:
        assert stream(1) == stream(2)  # nothing random reaches the perfect receiver's output


@pytest.mark.parametrize(
    ("model", "quality", "sats"), [("neo6m", 1, (6, 10)), ("neo6m-sbas", 2, (7, 11)), ("rtk", 4, (14, 20))]
)
def test_quality_and_satellites(model: str, quality: int, sats: tuple[int, int]) -> None:
    fixes, _ = _parse(_run(_receiver(dataclasses.replace(GPS_MODELS[model], **QUIET), seed=9), 60.0))
    assert {f.fix_quality for f in fixes} == {quality}
    assert all(sats[0] <= (f.num_sats or 0) <= sats[1] for f in fixes)


def test_gps_error_stats() -> None:
    def rec(error_m: float, valid: bool = True) -> FixRecord:
        return FixRecord(0.0, valid, 0.0, 0.0, 0.0, 0.0, error_m if valid else math.nan, False)

    rms_m, cep_m = gps_error_stats([rec(1.0), rec(2.0), rec(3.0), rec(4.0), rec(0.0, valid=False)])
    assert rms_m == pytest.approx(math.sqrt(7.5)) and cep_m == pytest.approx(2.5)
    assert gps_error_stats([rec(3.0), rec(1.0), rec(2.0)])[1] == 2.0
    assert all(math.isnan(x) for x in gps_error_stats([]))


# --- compass ------------------------------------------------------------------------------------


def test_compass_rate_and_wrapping() -> None:
    compass = Compass(seed=1, noise_deg=0.0, bias_deg=2.0)
    readings = [compass.sample(i * 0.01, 359.0) for i in range(100)]
    got = [r for r in readings if r is not None]
    assert len(got) == 20 and readings[0] is not None and readings[1] is None
    assert got[0] == pytest.approx(1.0)
    lockstep = Compass(seed=1)
    assert all(lockstep.sample(i * 0.05, 90.0) is not None for i in range(100))


def test_compass_bias_and_noise() -> None:
    biases = [Compass(seed=s).bias_deg for s in range(200)]
    assert all(3.0 <= abs(b) <= 5.0 for b in biases)
    assert any(b < 0 for b in biases) and any(b > 0 for b in biases)
    compass = Compass(seed=3)
    errors = []
    for i in range(4000):
        reading = compass.sample(i * 0.05, 180.0)
        assert reading is not None and 0.0 <= reading < 360.0
        errors.append(reading - 180.0)
    assert statistics.fmean(errors) == pytest.approx(compass.bias_deg, abs=0.15)
    assert statistics.stdev(errors) == pytest.approx(2.0, rel=0.08)
    assert [Compass(seed=7).sample(0.0, 10.0) for _ in range(2)] == [Compass(seed=7).sample(0.0, 10.0)] * 2
