"""The u-blox configuration at start (companion.io.ublox_config) and the simulated receiver's answers
(sitl.ublox_sim): the state machine fed frames and times, its fuzzed input, and lockstep runs of the real
runtime against the simulated NEO-6M and ZED-F9P starting at their factory defaults."""

from __future__ import annotations

import dataclasses
import math
import random
import tempfile

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pyubx2 import GET, UBXMessage, UBXReader

from companion.clock import ManualClock
from companion.io.ublox_config import (
    ConfigEvent,
    ConfigEventKind,
    ConfigOutput,
    ConfigState,
    Generation,
    UbloxConfigurator,
    UbxPort,
    port_for_device,
)
from companion.io.ubx import GnssReader
from companion.mavlink.texts import ublox_text
from companion.runtime import Runtime, RuntimeConfig, RuntimeLinks
from sitl.memline import MemoryLine
from sitl.ublox_sim import (
    NAV_DOP,
    NAV_POSLLH,
    NAV_PVT,
    NAV_SOL,
    NAV_VELNED,
    NEO_6M,
    NEO_M8N,
    ZED_F9P,
    SimUbloxConfig,
    UbxSplitter,
)
from sitl.world import World

HOME = (38.4063, -110.7918)


def _version_frame(sw: str, hw: str, *exts: str) -> bytes:
    payload = sw.encode().ljust(30, b"\0") + hw.encode().ljust(10, b"\0") + b"".join(e.encode().ljust(30, b"\0")
                                                                                   for e in exts)
    return UBXMessage("MON", "MON-VER", GET, payload=payload).serialize()


def _ack(ok: bool, frame: bytes) -> bytes:
    return UBXMessage("ACK", "ACK-ACK" if ok else "ACK-NAK", GET, clsID=frame[2], msgID=frame[3]).serialize()


NEO6M_VER = _version_frame("7.03 (45969)", "00040007", "PROTVER 14.00")
F9P_VER = _version_frame("EXT CORE 1.00 (0fa0ae)", "00190000", "FWVER=HPG 1.32", "MOD=ZED-F9P")


def _detected(cfg: UbloxConfigurator, version: bytes, t: float = 0.0) -> bytes:
    cfg.heard()
    assert cfg.poll(t).send == UBXMessage("MON", "MON-VER", 2).serialize()  # POLL
    out = cfg.on_frame(version, t + 0.1)
    assert out.events[0].kind is ConfigEventKind.DETECTED
    return out.send


def _kinds(events) -> list[ConfigEventKind]:
    return [e.kind for e in events]


# ----- the state machine ------------------------------------------------------------------------
def test_neo6m_is_configured_with_cfg_msg_sbas_and_rate_each_acknowledged() -> None:
    cfg = UbloxConfigurator()
    sent = _detected(cfg, NEO6M_VER)
    assert cfg.version is not None and cfg.version.generation is Generation.U6
    names = []
    events = []
    while sent:
        msg = UBXReader.parse(sent, msgmode=1)  # SET
        names.append(msg.identity)
        out = cfg.on_frame(_ack(True, sent), 1.0)
        events += out.events
        sent = out.send
    whats = [s.what for s in cfg.steps]
    # UBX solution first (no NAV-PVT on a u-blox 6), then the NMEA off, SBAS, the rate last
    assert whats[:4] == ["NAV-POSLLH output", "NAV-VELNED output", "NAV-SOL output", "NAV-DOP output"]
    assert whats[4:10] == [f"NMEA {n} off" for n in ("GGA", "GLL", "GSA", "GSV", "RMC", "VTG")]
    assert whats[10:] == ["SBAS on", "5 Hz rate"]
    assert names == ["CFG-MSG"] * 10 + ["CFG-SBAS", "CFG-RATE"]
    assert _kinds(events) == [ConfigEventKind.CONFIGURED] and not events[0].failed
    assert cfg.state is ConfigState.DONE and cfg.acked == whats
    assert cfg.poll(100.0).send == b""  # nothing more once done
    assert ublox_text(events[0]) == (mavlink.MAV_SEVERITY_INFO, "GPS: u-blox 6 configured at 5 Hz")


def test_f9p_is_configured_with_valset_including_rtcm3_input_on_its_port() -> None:
    cfg = UbloxConfigurator(port=UbxPort.UART1)
    sent = _detected(cfg, F9P_VER)
    keys = []
    while sent:
        msg = UBXReader.parse(sent, msgmode=1)
        assert msg.identity == "CFG-VALSET" and msg.ram == 1 and msg.flash == 0  # RAM only
        keys += [k for k in vars(msg) if k.startswith("CFG_")]
        sent = cfg.on_frame(_ack(True, sent), 1.0).send
    assert keys == ["CFG_MSGOUT_UBX_NAV_PVT_UART1", "CFG_UART1OUTPROT_NMEA", "CFG_UART1INPROT_RTCM3X",
                    "CFG_RATE_MEAS", "CFG_RATE_NAV"]
    assert cfg.state is ConfigState.DONE and not cfg.failed
    assert port_for_device("/dev/ttyACM0") is UbxPort.USB and port_for_device("/dev/serial0") is UbxPort.UART1
    assert port_for_device("/dev/serial/by-id/usb-u-blox_AG_-_www.u-blox.com_u-blox_GNSS_receiver-if00") \
        is UbxPort.USB
    assert port_for_device("/dev/serial/by-id/usb-Silicon_Labs_CP2102_USB_to_UART-if00-port0") is UbxPort.UART1


def test_a_nak_is_reported_and_the_next_step_follows() -> None:
    cfg = UbloxConfigurator()
    sent = _detected(cfg, F9P_VER)
    events = []
    while sent:
        nak = cfg.current is not None and cfg.current.what == "RTCM3 input"
        out = cfg.on_frame(_ack(not nak, sent), 1.0)
        events += out.events
        sent = out.send
    assert _kinds(events) == [ConfigEventKind.NAK, ConfigEventKind.CONFIGURED]
    assert ublox_text(events[0]) == (mavlink.MAV_SEVERITY_WARNING, "GPS: config not acknowledged: RTCM3 input")
    assert events[1].failed == ("RTCM3 input",) and cfg.acked[-1] == "5 Hz rate"
    assert ublox_text(events[1])[0] == mavlink.MAV_SEVERITY_WARNING


def test_an_ack_for_another_message_does_not_count() -> None:
    cfg = UbloxConfigurator()
    sent = _detected(cfg, NEO6M_VER)
    other = UBXMessage("ACK", "ACK-ACK", GET, clsID=0x06, msgID=0x08).serialize()  # CFG-RATE, not CFG-MSG
    assert cfg.on_frame(other, 0.2).send == b"" and cfg.acked == []
    assert cfg.on_frame(_ack(True, sent), 0.3).send != b"" and cfg.acked == ["NAV-POSLLH output"]


def test_an_unanswered_step_is_sent_again_then_reported_and_skipped() -> None:
    cfg = UbloxConfigurator(ack_timeout_s=1.0, tries=3)
    first = _detected(cfg, NEO6M_VER, t=0.0)
    assert cfg.poll(0.5).send == b""  # still waiting
    assert cfg.poll(1.1).send == first  # sent again after the timeout
    assert cfg.poll(2.2).send == first  # the third and last send
    out = cfg.poll(3.3)  # unanswered: reported, and the next step goes out at once
    assert _kinds(out.events) == [ConfigEventKind.NO_ANSWER] and out.events[0].what == "NAV-POSLLH output"
    assert ublox_text(out.events[0])[1] == "GPS: no answer to config: NAV-POSLLH output"
    assert UBXReader.parse(out.send, msgmode=1).msgID == NAV_VELNED
    # a UBX solution message that did not take keeps the NMEA on: the NMEA-off steps are skipped
    sent = out.send
    while sent:
        sent = cfg.on_frame(_ack(True, sent), 4.0).send
    assert not any("NMEA" in w for w in cfg.acked) and cfg.acked[-2:] == ["SBAS on", "5 Hz rate"]


def test_nothing_is_sent_before_the_receiver_has_sent_something() -> None:
    cfg = UbloxConfigurator()
    assert [cfg.poll(t * 0.5).send for t in range(40)] == [b""] * 40 and cfg.state is ConfigState.WAITING
    cfg.heard()
    assert cfg.poll(20.0).send[:4] == b"\xb5\x62\x0a\x04"


def test_a_receiver_not_answering_is_said_once_and_polled_again_slowly() -> None:
    cfg = UbloxConfigurator(ack_timeout_s=1.0, detect_tries=5, redetect_s=10.0)
    cfg.heard()  # it talks (NMEA), but no UBX answer comes
    polls = [t for t in range(20) if cfg.poll(float(t)).send]
    assert polls[:5] == [0, 1, 2, 3, 4]
    said = [cfg.poll(float(t)) for t in range(20, 60)]
    events = [e for o in said for e in o.events]
    assert polls[5:] == [5, 15] and _kinds(events) == [] and cfg.state is ConfigState.NO_RECEIVER
    assert ublox_text(ConfigEvent(ConfigEventKind.NO_RECEIVER)) == (
        mavlink.MAV_SEVERITY_WARNING, "GPS: no u-blox answer (MON-VER): not configured")
    # a receiver powered later still answers a later poll and is configured
    assert cfg.on_frame(NEO6M_VER, 61.0).send != b"" and cfg.state is ConfigState.CONFIGURING


def test_the_no_receiver_event_comes_once() -> None:
    cfg = UbloxConfigurator(ack_timeout_s=1.0, detect_tries=2, redetect_s=5.0)
    cfg.heard()
    events = [e for t in range(40) for e in cfg.poll(t * 0.5).events]
    assert _kinds(events) == [ConfigEventKind.NO_RECEIVER]


def test_gps_auto_config_0_sends_nothing() -> None:
    cfg = UbloxConfigurator(enabled=False)
    cfg.heard()
    sent = [cfg.poll(t * 0.1).send for t in range(600)]
    sent += [cfg.on_frame(f, 1.0).send for f in (NEO6M_VER, _ack(True, NEO6M_VER))]
    assert sent == [b""] * len(sent) and cfg.state is ConfigState.OFF


def test_an_unknown_receiver_is_not_configured() -> None:
    cfg = UbloxConfigurator()
    cfg.heard()
    cfg.poll(0.0)
    out = cfg.on_frame(_version_frame("ROM CORE 1.0", "00050000"), 0.1)
    assert _kinds(out.events) == [ConfigEventKind.UNKNOWN_RECEIVER] and out.send == b""


# ----- fuzz -------------------------------------------------------------------------------------
def _fuzz_frames(rng: random.Random, n: int) -> list[bytes]:
    templates = [NEO6M_VER, F9P_VER, _ack(True, NEO6M_VER), _ack(False, F9P_VER),
                 UBXMessage("ACK", "ACK-ACK", GET, clsID=6, msgID=1).serialize()]
    out = []
    for _ in range(n):
        kind = rng.randrange(5)
        t = bytearray(rng.choice(templates))
        if kind == 0:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 200))))
            continue
        if kind == 1:
            for _ in range(rng.randrange(1, 8)):
                t[rng.randrange(len(t))] ^= 1 << rng.randrange(8)
        elif kind == 2:
            t = t[: rng.randrange(1, len(t))]
        else:  # well framed: a valid checksum around a random payload of a random length, ACK or MON class
            payload = bytes(rng.randrange(256) for _ in range(rng.choice((0, 1, 2, 3, 10, 39, 40, 41, 70, 300))))
            body = bytes((rng.choice((0x05, 0x0A, 0x06)), rng.randrange(6), len(payload) & 0xFF,
                          len(payload) >> 8)) + payload
            ck_a = ck_b = 0
            for b in body:
                ck_a = (ck_a + b) & 0xFF
                ck_b = (ck_b + ck_a) & 0xFF
            t = bytearray(b"\xb5\x62" + body + bytes((ck_a, ck_b)))
        out.append(bytes(t))
    return out


def test_fuzzed_frames_stop_neither_the_configurator_nor_the_reader() -> None:
    rng = random.Random(9)
    frames = _fuzz_frames(rng, 3000)
    for gen_version in (NEO6M_VER, F9P_VER):
        cfg = UbloxConfigurator(ack_timeout_s=0.5)
        reader = GnssReader()
        cfg.heard()
        cfg.poll(0.0)
        t = 0.0
        for frame in frames:
            t += 0.01
            reader.feed(frame)
            for control in reader.take_control_frames():
                cfg.on_frame(control, t)
            cfg.on_frame(frame, t)  # directly as well: a frame the reader would not pass
            cfg.poll(t)
        assert cfg.bad_frames > 0
        # still working: a receiver answering now is detected (or was) and its ACKs take
        fresh = UbloxConfigurator()
        fresh.heard()
        fresh.poll(0.0)
        sent = fresh.on_frame(gen_version, 0.1).send
        assert fresh.on_frame(_ack(True, sent), 0.2).send != b""


def test_fuzzed_input_stops_neither_the_simulated_receiver_nor_its_splitter() -> None:
    rng = random.Random(10)
    for ident in (NEO_6M, ZED_F9P):
        sim = SimUbloxConfig.factory(ident)
        splitter = UbxSplitter()
        for data in _fuzz_frames(rng, 2000):
            frames, _other = splitter.feed(data)
            for frame in frames:
                sim.handle(frame)
        assert sim.handle(UBXMessage("MON", "MON-VER", 2).serialize())[:4] == b"\xb5\x62\x0a\x04"


# ----- the simulated receiver ---------------------------------------------------------------------
def _configure(ident, port: UbxPort = UbxPort.UART1) -> tuple[UbloxConfigurator, SimUbloxConfig, list]:
    """The configurator against the simulated receiver, frame by frame, through the splitter."""
    cfg, sim, split = UbloxConfigurator(port=port), SimUbloxConfig.factory(ident), UbxSplitter()
    cfg.heard()
    events = []
    out = cfg.poll(0.0)
    for _ in range(100):
        frames, _ = split.feed(out.send)
        answers = b"".join(sim.handle(f) for f in frames)
        reader_frames = GnssReader()
        reader_frames.feed(answers)
        out = None
        for f in reader_frames.take_control_frames():
            o = cfg.on_frame(f, 1.0)
            events += o.events
            out = o if o.send else out
        if out is None:
            break
    return cfg, sim, events


def test_the_simulated_neo6m_answers_as_the_real_one_and_changes_its_output() -> None:
    sim = SimUbloxConfig.factory(NEO_6M)
    assert sim.rate_ms == 1000 and sim.nmea_out == {"GGA", "GLL", "GSA", "GSV", "RMC", "VTG"} and not sim.ubx_out
    valset = UBXMessage.config_set(1, 0, [("CFG_RATE_MEAS", 200)]).serialize()
    assert sim.handle(valset)[:4] == b"\xb5\x62\x05\x00"  # a NEO-6M NAKs CFG-VALSET (u-blox 9 and later only)
    pvt = UBXMessage("CFG", "CFG-MSG", 1, msgClass=0x01, msgID=NAV_PVT, rateUART1=1).serialize()
    assert sim.handle(pvt)[:4] == b"\xb5\x62\x05\x00"  # and has no NAV-PVT
    fast = UBXMessage("CFG", "CFG-RATE", 1, measRate=100, navRate=1, timeRef=1).serialize()
    assert sim.handle(fast)[:4] == b"\xb5\x62\x05\x00"  # 10 Hz is beyond it
    short = UBXMessage(b"\x06", b"\x01", 1, payload=bytes((0x01, NAV_SOL, 1))).serialize()  # the 3-byte form
    assert sim.handle(short)[:4] == b"\xb5\x62\x05\x01" and sim.ubx_out == {NAV_SOL}
    poll = UBXReader.parse(sim.handle(UBXMessage(b"\x06", b"\x01", 2, payload=bytes((0x01, NAV_SOL))).serialize()))
    assert poll.identity == "CFG-MSG" and poll.rateUART1 == 1  # a CFG-MSG poll is answered with the rates
    odd = UBXMessage(b"\x06", b"\x08", 1, payload=bytes((200, 0, 1, 0))).serialize()  # CFG-RATE of 4 bytes
    assert sim.handle(odd)[:4] == b"\xb5\x62\x05\x00" and sim.rate_ms == 1000
    cfg, sim, events = _configure(NEO_6M)
    assert _kinds(events) == [ConfigEventKind.DETECTED, ConfigEventKind.CONFIGURED] and not cfg.failed
    assert sim.rate_ms == 200 and sim.nmea_out == set() and sim.sbas
    assert sim.ubx_out == {NAV_POSLLH, NAV_VELNED, NAV_SOL, NAV_DOP}
    assert ublox_text(events[0])[1] == "GPS: u-blox 6 HW 00040007 SW 7.03 (45969)"


def test_the_simulated_f9p_takes_valset_and_rtcm3_input() -> None:
    cfg, sim, events = _configure(ZED_F9P)
    assert _kinds(events) == [ConfigEventKind.DETECTED, ConfigEventKind.CONFIGURED] and not cfg.failed
    assert sim.rate_ms == 200 and sim.ubx_out == {NAV_PVT} and not sim.nmea_out and sim.rtcm_in
    assert cfg.version is not None and cfg.version.model == "ZED-F9P" and cfg.version.takes_rtcm


def test_the_splitter_passes_rtcm3_whole_and_cuts_ubx_out() -> None:
    rtcm = bytes.fromhex("d300133ed7d30202980edeef34b4bd62ac0941986f33360b98")  # a 1005 frame
    ubx = UBXMessage("MON", "MON-VER", 2).serialize()
    data = rtcm + ubx + b"\xb5" + rtcm
    split = UbxSplitter()
    frames, other = [], b""
    for i in range(0, len(data), 7):  # split anywhere
        f, o = split.feed(data[i:i + 7])
        frames += f
        other += o
    assert frames == [ubx] and other == rtcm + b"\xb5" + rtcm


# ----- lockstep: the real runtime against the simulated receiver ---------------------------------------
def _lockstep(ident, seconds: float, params: dict[str, float] | None = None, companion_start_s: float = 2.0,
              at_s: float | None = None, action=None, baud: int | None = None, silent: bool = False):
    """Step the companion's Runtime and the world (no mission) at 50 ms; return what the receiver sent,
    by 50 ms step, the runtime, and the STATUSTEXTs the ground station line carried. The receiver is
    powered from 0; the companion starts at ``companion_start_s`` (the Pi boots after the GPS);
    ``action(world, gcs_line, t)`` runs once at ``at_s``. ``baud``: the companion's port opens at it (the
    gps URL's) and the line models the baud (each end reads the other's bytes at another baud as a UART
    does: sitl.uart_wire). ``silent``: nothing of the receiver reaches the port (not powered, not wired)."""
    world = World(*HOME, seed=3, gps_model="rtk" if ident is ZED_F9P else "neo6m", gps_ublox=ident,
                  gps_factory_start=True)
    gps, compass, base, gcs = (MemoryLine(n) for n in ("gps", "compass", "base", "gcs"))
    clock = ManualClock()
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    texts: list[tuple[float, int, str]] = []
    sent: list[tuple[float, bytes]] = []
    with tempfile.TemporaryDirectory() as state:
        config = RuntimeConfig(gcs_urls=[], state_dir=state, param_defaults=params or {}, tlog=False)
        if baud is not None:
            config.gps_url = f"/dev/serial0:{baud}"
            gps.baud = baud
        runtime = Runtime(config, clock=clock, links=RuntimeLinks(gcs=[gcs], gps=gps, base=base, compass=compass))
        runtime.start()
        try:
            for step in range(1, round(seconds / 0.05) + 1):
                t = step * 0.05
                clock.set(t)
                if baud is not None:
                    world.gps.line_baud = gps.baud
                world.step(0.05)
                data = world.gps_bytes()
                sent.append((t, data))
                if t < companion_start_s:
                    world.compass_bytes()
                    world.base_bytes()
                    continue
                if at_s is not None and abs(t - at_s) < 0.025:
                    action(world, gcs, t)
                if not silent:
                    gps.feed(data)
                compass.feed(world.compass_bytes())
                base.feed(world.base_bytes())
                runtime.service(t)
                world.base_receive(base.take())
                if baud is not None:  # what the companion wrote, it wrote at its port's baud of now
                    world.gps.line_baud = gps.baud
                world.gps_receive(gps.take())
                for msg in parser.parse_buffer(gcs.take()) or []:
                    if msg.get_type() == "STATUSTEXT":
                        texts.append((t, msg.severity, msg.text))
        finally:
            runtime.close()
    return sent, runtime, texts, world


def _count(sent: list[tuple[float, bytes]], t0: float, t1: float) -> tuple[int, int, int]:
    """(NMEA GGA sentences, UBX NAV-POSLLH, UBX NAV-PVT) the receiver sent in [t0, t1)."""
    data = b"".join(d for t, d in sent if t0 <= t < t1)
    return data.count(b"GGA,"), data.count(b"\xb5\x62\x01\x02"), data.count(b"\xb5\x62\x01\x07")


def test_lockstep_neo6m_from_factory_nmea_at_1_hz_to_ubx_at_5_hz() -> None:
    sent, runtime, texts, world = _lockstep(NEO_6M, 10.0, companion_start_s=3.0)
    gga_s = [round(t, 2) for t, d in sent if b"GGA," in d]
    # the epochs at 1 and 2 s, on the line after the drawn rover's receiver latency, at the next 50 ms step
    due_s = [round(math.ceil((epoch_s + world.gps.latency_s) / 0.05 - 1e-6) * 0.05, 2) for epoch_s in (1.0, 2.0)]
    assert gga_s[:2] == due_s and _count(sent, 0.0, 3.0) == (2, 0, 0)  # factory: NMEA at 1 Hz, no UBX
    done = [t for t, _, text in texts if text == "GPS: u-blox 6 configured at 5 Hz"]
    assert done and done[0] < 4.0, texts
    assert _count(sent, 4.0, 8.0) == (0, 20, 0)  # then UBX at 5 Hz, no NMEA
    assert runtime.gnss.ubx_seen and runtime.ublox.state is ConfigState.DONE and not runtime.ublox.failed
    assert runtime.ublox.measured_rate_hz == pytest.approx(5.0, abs=0.34)  # the rate's check: 5 Hz came
    assert world.gps.ublox is not None and world.gps.ublox.sbas
    assert [text for _, _, text in texts if text.startswith("GPS: u-blox 6 HW")] == [
        "GPS: u-blox 6 HW 00040007 SW 7.03 (45969)"]
    assert runtime.vehicle.estimator is not None  # the fixes of the configured receiver reached the vehicle


def test_lockstep_f9p_from_factory_to_nav_pvt_at_5_hz_with_rtcm3_input() -> None:
    sent, runtime, texts, world = _lockstep(ZED_F9P, 6.0)
    assert _count(sent, 0.0, 2.0) == (1, 0, 0)  # factory: NMEA at 1 Hz
    assert any(text == "GPS: ZED-F9P configured at 5 Hz" for _, _, text in texts), texts
    assert _count(sent, 3.0, 6.0) == (0, 0, 15)
    assert world.gps.ublox is not None and world.gps.ublox.rtcm_in and runtime.ublox.acked[2] == "RTCM3 input"


def test_lockstep_a_nak_reaches_the_ground_station_as_a_statustext() -> None:
    no_sbas = dataclasses.replace(NEO_6M, sbas_msg=False)  # a receiver that refuses CFG-SBAS
    _sent, runtime, texts, _world = _lockstep(no_sbas, 4.0)
    assert (mavlink.MAV_SEVERITY_WARNING, "GPS: config not acknowledged: SBAS on") in [(s, x) for _, s, x in texts]
    assert runtime.ublox.failed == ["SBAS on"] and runtime.ublox.acked[-1] == "5 Hz rate"


def _heartbeat(_world, gcs_line: MemoryLine, _t: float) -> None:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    gcs_line.feed(mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav))


def test_lockstep_a_ground_station_heard_later_is_told_what_was_refused() -> None:
    no_sbas = dataclasses.replace(NEO_6M, sbas_msg=False)
    _sent, _runtime, texts, _world = _lockstep(no_sbas, 6.0, at_s=5.0, action=_heartbeat)
    said = [t for t, _, x in texts if x == "GPS: config not acknowledged: SBAS on"]
    assert len(said) == 2 and said[0] < 3.0 and said[1] >= 5.0, texts


def test_lockstep_a_rate_acknowledged_and_not_applied_is_said() -> None:
    stubborn = dataclasses.replace(NEO_6M, ignores_rate=True)  # ACKs CFG-RATE and stays at 1 Hz
    _sent, runtime, texts, _world = _lockstep(stubborn, 9.0)
    assert runtime.ublox.failed == [] and "5 Hz rate" in runtime.ublox.acked
    assert (mavlink.MAV_SEVERITY_WARNING, "GPS: 1.0 Hz, not the 5 Hz set") in [(s, x) for _, s, x in texts], texts


def test_lockstep_a_receiver_power_cycled_is_configured_again() -> None:
    sent, runtime, texts, world = _lockstep(NEO_6M, 12.0, at_s=5.0, action=lambda w, _g, t: w.gps.power_cycle(t))
    assert _count(sent, 3.0, 5.0) == (0, 10, 0)
    assert _count(sent, 5.0, 6.5)[0] >= 1  # back at its factory NMEA
    reset = [t for t, _, x in texts if x == "GPS: receiver lost its settings: configuring again"]
    assert len(reset) == 1 and 5.0 < reset[0] < 7.5, texts
    assert _count(sent, 8.0, 12.0) == (0, 20, 0) and runtime.ublox.restarts == 1
    assert [x for _, _, x in texts].count("GPS: u-blox 6 configured at 5 Hz") == 2


def _configured_at(t_s: float) -> UbloxConfigurator:
    cfg = UbloxConfigurator()
    sent = _detected(cfg, NEO6M_VER, t=t_s)
    while sent:
        sent = cfg.on_frame(_ack(True, sent), t_s).send
    return cfg


@pytest.mark.parametrize(("rate_hz", "said"), [(5.0, False), (4.0, False), (1.0, True)])
def test_the_rate_is_checked_by_the_fixes_that_come(rate_hz: float, said: bool) -> None:
    cfg = _configured_at(10.0)
    events = []
    for k in range(round(8.0 * rate_hz)):  # fixes from 10 s on, polled as they come
        t = 10.0 + (k + 0.5) / rate_hz
        cfg.on_fix(t)
        events += cfg.poll(t).events
    events += cfg.poll(20.0).events + cfg.poll(30.0).events
    assert cfg.measured_rate_hz == pytest.approx(rate_hz, abs=0.34)
    assert _kinds(events) == ([ConfigEventKind.RATE_LOW] if said else [])
    if said:
        assert ublox_text(events[0]) == (mavlink.MAV_SEVERITY_WARNING, "GPS: 1.0 Hz, not the 5 Hz set")


def test_restart_detects_again() -> None:
    cfg = UbloxConfigurator()
    sent = _detected(cfg, NEO6M_VER)
    while sent:
        sent = cfg.on_frame(_ack(True, sent), 1.0).send
    assert cfg.nmea_off
    out = cfg.restart(2.0)
    assert _kinds(out.events) == [ConfigEventKind.RECEIVER_RESET] and out.send[:4] == b"\xb5\x62\x0a\x04"
    assert cfg.state is ConfigState.DETECTING and not cfg.nmea_off and cfg.acked == []
    assert UbloxConfigurator(enabled=False).restart(1.0).send == b""


def test_lockstep_gps_auto_config_0_writes_nothing_to_the_receiver() -> None:
    sent, runtime, texts, world = _lockstep(NEO_6M, 4.0, {"GPS_AUTO_CONFIG": 0})
    assert world.gps.ublox is not None and world.gps.ublox.changes == 0 and world.gps.ublox.acks == 0
    assert _count(sent, 2.0, 4.0) in ((2, 0, 0), (3, 0, 0)) and not [x for _, _, x in texts if x.startswith("GPS:")]
    assert runtime.ublox.state is ConfigState.OFF


@pytest.mark.parametrize("ident", [NEO_6M, ZED_F9P])
def test_by_hand_receivers_keep_their_output(ident) -> None:
    sim = SimUbloxConfig.by_hand(ident, 5.0, "nmea")
    assert sim.rate_ms == 200 and sim.nmea_out == {"RMC", "GGA"} and not sim.ubx_out


@pytest.mark.sitl
def test_sitl_gps_start_factory_the_companion_process_configures_the_f9p(tmp_path) -> None:
    """rover-companion sitl --gps rtk --gps-start factory: the companion process, on the receiver's pty,
    configures the simulated ZED-F9P, and a pymavlink ground station hears it and then a 3D fix or better."""
    from tests.sitl_gcs import Gcs, free_udp_port, sitl_process

    port = free_udp_port()
    with sitl_process(tmp_path / "state", port, speedup=5.0, extra=["--gps", "rtk", "--gps-start", "factory"]):
        gcs = Gcs(port)
        try:
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "GPS: ZED-F9P configured at 5 Hz", 60,
                     "the receiver configured")
            raw = gcs.wait_type("GPS_RAW_INT", 30, lambda m: m.fix_type >= 3)
        finally:
            gcs.close()
    assert "GPS: ZED-F9P HW 00190000 SW EXT CORE 1.00 (0fa0ae)" in gcs.texts and raw.satellites_visible >= 4
    # it ships at 38400 and the companion's port opens at 9600: found by the search (its pty's termios baud)
    assert "GPS: receiver found at 38400 baud (NMEA)" in gcs.texts, gcs.texts


@pytest.mark.sitl
def test_sitl_a_neo6m_at_38400_is_found_from_9600_and_moved_to_gps_ubx_baud(tmp_path) -> None:
    """rover-companion sitl with a NEO-6M whose UART is at 38400 and the companion's port at the URL's 9600:
    the world reads the baud the companion sets on the pty (termios) and each end reads the other's bytes as
    a UART at the wrong baud would; the companion process goes round the bauds, finds the receiver at 38400,
    moves it to GPS_UBX_BAUD 115200, and a pymavlink ground station then sees a 3D fix."""
    from tests.sitl_gcs import Gcs, free_udp_port, sitl_process

    port = free_udp_port()
    extra = ["--gps-start", "factory", "--gps-baud", "38400", "--param", "GPS_UBX_BAUD=115200"]
    with sitl_process(tmp_path / "state", port, speedup=5.0, extra=extra):
        gcs = Gcs(port)
        try:
            gcs.wait(lambda m: m.get_type() == "STATUSTEXT" and m.text == "GPS: u-blox 6 configured at 5 Hz", 60,
                     "the receiver configured")
            raw = gcs.wait_type("GPS_RAW_INT", 30, lambda m: m.fix_type >= 3)
        finally:
            gcs.close()
    said = list(gcs.texts)
    found = said.index("GPS: receiver found at 38400 baud (NMEA)")
    assert found < said.index("GPS: u-blox 6 moved to 115200 baud") < said.index("GPS: u-blox 6 configured at 5 Hz")
    assert raw.satellites_visible >= 4


# ----- GPS_RATE_MS, GPS_SBAS_MODE, GPS_SAVE_CFG ---------------------------------------------------------
def _all_steps(cfg: UbloxConfigurator, version: bytes) -> list:
    sent = _detected(cfg, version)
    msgs = []
    while sent:
        msgs.append(UBXReader.parse(sent, msgmode=1))
        sent = cfg.on_frame(_ack(True, sent), 1.0).send
    return msgs


def test_the_rate_sbas_mode_and_save_go_into_the_requests() -> None:
    from companion.io.ublox_config import SbasMode

    f9p = _all_steps(UbloxConfigurator(rate_ms=100, save=True), F9P_VER)
    rate = next(m for m in f9p if hasattr(m, "CFG_RATE_MEAS"))
    assert rate.CFG_RATE_MEAS == 100
    assert f9p[-1].identity == "CFG-CFG" and f9p[-1].devFlash == 1 and f9p[-1].devBBR == 1
    assert bytes(f9p[-1].saveMask) == b"\xff\xff\x00\x00"
    neo = UbloxConfigurator(sbas=SbasMode.DISABLED)
    msgs = _all_steps(neo, NEO6M_VER)
    sbas = next(m for m in msgs if m.identity == "CFG-SBAS")
    assert sbas.enabled == 0 and "SBAS off" in neo.acked and msgs[-1].identity == "CFG-RATE"
    untouched = UbloxConfigurator(sbas=SbasMode.NO_CHANGE)
    assert all(m.identity != "CFG-SBAS" for m in _all_steps(untouched, NEO6M_VER))
    assert untouched.acked[-1] == "5 Hz rate"


def test_lockstep_gps_rate_ms_100_gives_the_f9p_10_hz_and_is_refused_by_the_neo6m() -> None:
    sent, runtime, texts, _world = _lockstep(ZED_F9P, 9.0, {"GPS_RATE_MS": 100})
    assert any(text == "GPS: ZED-F9P configured at 10 Hz" for _, _, text in texts), texts
    assert _count(sent, 4.0, 7.0) == (0, 0, 30) and runtime.ublox.measured_rate_hz == pytest.approx(10.0, abs=0.4)
    _sent, runtime, texts, world = _lockstep(NEO_6M, 5.0, {"GPS_RATE_MS": 100})
    assert (mavlink.MAV_SEVERITY_WARNING, "GPS: config not acknowledged: 10 Hz rate") in [(s, x) for _, s, x in texts]
    assert runtime.ublox.failed == ["10 Hz rate"] and world.gps.ublox.rate_ms == 1000  # the NEO-6M kept 1 Hz


def test_lockstep_gps_sbas_mode_0_turns_sbas_off() -> None:
    _sent, runtime, _texts, world = _lockstep(NEO_6M, 5.0, {"GPS_SBAS_MODE": 0})
    assert "SBAS off" in runtime.ublox.acked and world.gps.ublox is not None and not world.gps.ublox.sbas


def test_lockstep_gps_save_cfg_1_keeps_the_configuration_through_a_power_cycle() -> None:
    """Saved to the receiver's flash (CFG-CFG acknowledged), a power cycle brings it back configured: UBX at
    5 Hz at once, nothing to configure again. Without the save, it comes back at its factory NMEA."""
    sent, runtime, texts, world = _lockstep(NEO_6M, 12.0, {"GPS_SAVE_CFG": 1}, at_s=6.0,
                                            action=lambda w, _g, t: w.gps.power_cycle(t))
    assert runtime.ublox.acked[-1] == "save to flash" and world.gps.ublox.saved is not None
    assert _count(sent, 6.0, 12.0) == (0, 30, 0)  # UBX at 5 Hz straight after the power cycle, no NMEA
    assert runtime.ublox.restarts == 0 and not [x for _, _, x in texts if "lost its settings" in x]


# ----- GPS_UBX_BAUD: the receiver moved to another baud, the port following -------------------------------
def test_lockstep_a_neo6m_found_at_9600_is_moved_to_115200_and_the_port_follows() -> None:
    sent, runtime, texts, world = _lockstep(NEO_6M, 10.0, {"GPS_UBX_BAUD": 115200}, baud=9600)
    said = [x for _, _, x in texts]
    assert "GPS: u-blox 6 moved to 115200 baud" in said and "GPS: u-blox 6 configured at 5 Hz" in said, said
    assert runtime.ublox.acked[0] == "115200 baud" and not runtime.ublox.failed
    assert world.gps.ublox.baud == 115200 and runtime.gps_transport.baud == 115200
    assert world.gps.baud_mismatch_bytes == 0  # the ACK at 9600, everything after at 115200: nothing lost
    assert _count(sent, 6.0, 10.0) == (0, 20, 0) and runtime.vehicle.estimator is not None


def test_lockstep_without_gps_ubx_baud_the_port_stays_and_a_bad_baud_is_refused() -> None:
    _sent, runtime, texts, world = _lockstep(NEO_6M, 5.0, baud=9600)
    assert world.gps.ublox.baud == 9600 and not any("baud" in w for w in runtime.ublox.acked)
    _sent, runtime, texts, world = _lockstep(NEO_6M, 6.0, {"GPS_UBX_BAUD": 100000}, baud=9600)
    assert (mavlink.MAV_SEVERITY_WARNING, "GPS: config not acknowledged: 100000 baud") in [(s, x) for _, s, x in texts]
    assert world.gps.ublox.baud == 9600 and runtime.gps_transport.baud == 9600
    assert runtime.ublox.acked[-1] == "5 Hz rate"  # the rest at 9600


def test_lockstep_a_moved_receiver_that_restarts_at_9600_is_found_and_moved_again() -> None:
    """Power-cycled, the NEO-6M is back at 9600 and the companion at 115200 reads its NMEA as garbage: 4 s
    after the last fix (ArduPilot's GPS_TIMEOUT_MS) the search begins again at the URL's 9600, finds it
    there, and it is detected and moved again, and UBX at 5 Hz resumes."""
    sent, runtime, texts, world = _lockstep(NEO_6M, 18.0, {"GPS_UBX_BAUD": 115200}, baud=9600, at_s=6.0,
                                            action=lambda w, _g, t: w.gps.power_cycle(t))
    silent = [t for t, _, x in texts if x == "GPS: receiver silent 4 s: searching bauds"]
    assert len(silent) == 1 and 9.5 < silent[0] < 10.5, texts  # 4 s after the last fix
    assert [x for _, _, x in texts].count("GPS: receiver found at 9600 baud (NMEA)") == 2
    assert [x for _, _, x in texts].count("GPS: u-blox 6 moved to 115200 baud") == 2
    assert world.gps.framing_errors > 0  # its NMEA at 9600 read at 115200 in between
    assert world.gps.ublox.baud == 115200 and runtime.gps_transport.baud == 115200
    assert _count(sent, 14.0, 18.0) == (0, 20, 0)


def test_the_serial_port_follows_on_a_pty() -> None:
    """The rover's own port code on a pty (as in the SITL): set_baud changes the line's termios speed, which
    the other end of a pty reads (Linux shares one termios between master and slave), and bytes still pass."""
    import os
    import termios

    from companion.io.transports import open_transport
    from sitl.world import make_pty

    master, path = make_pty()
    port = open_transport(f"{path}:9600", name="gps")
    try:
        assert termios.tcgetattr(master)[5] == termios.B9600  # ospeed
        assert port.set_baud(115200) and port.baud == 115200
        assert termios.tcgetattr(master)[5] == termios.B115200
        port.write(b"$PUBX,00*33\r\n")
        import select

        assert select.select([master], [], [], 5.0)[0] and os.read(master, 64) == b"$PUBX,00*33\r\n"
    finally:
        port.close()
        os.close(master)


def _already_moved(world, _gcs, _t) -> None:  # noqa: ANN001
    world.gps.ublox.baud = 115200  # moved by the companion's previous run, and still powered


def test_lockstep_a_companion_restarted_finds_its_receiver_still_at_115200() -> None:
    """The companion restarted (a crash, systemd) while the receiver stayed at 115200: MON-VER at the URL's
    9600 goes unanswered, is asked at 115200, answered, and the receiver is configured there (no CFG-PRT)."""
    sent, runtime, texts, world = _lockstep(NEO_6M, 14.0, {"GPS_UBX_BAUD": 115200}, baud=9600, at_s=2.0,
                                            action=_already_moved)
    said = [x for _, _, x in texts]
    assert "GPS: u-blox 6 configured at 5 Hz" in said and "GPS: no u-blox answer (MON-VER): not configured" \
        not in said, said
    assert runtime.gps_transport.baud == 115200 and "115200 baud" not in runtime.ublox.acked
    assert _count(sent, 10.0, 14.0) == (0, 20, 0)


def _probe_bauds(cfg: UbloxConfigurator, until_s: float) -> tuple[list[tuple[float, int]], list, bytes]:
    """Poll a configurator hearing nothing every 0.1 s: the (time, baud) of each baud change, the events
    and every byte it asked to send."""
    changes, events, sent = [], [], b""
    for k in range(round(until_s * 10) + 1):
        out = cfg.poll(k / 10)
        if out.baud is not None:
            changes.append((round(k / 10, 1), out.baud))
        events += [(round(k / 10, 1), e.kind) for e in out.events]
        sent += out.send
    return changes, events, sent


def test_the_search_listens_at_the_urls_baud_then_round_ardupilots_list_1_2_s_each() -> None:
    cfg = UbloxConfigurator(port_baud=38400, move_to_baud=115200)
    assert cfg.state is ConfigState.SEARCHING and cfg.baud == 38400
    changes, events, sent = _probe_bauds(cfg, 30.0)
    # AP_GPS::_baudrates from its second after the port's own baud, ArduPilot's GPS_BAUD_TIME_MS (1.2 s) each
    order = [115200, 4800, 19200, 38400, 57600, 230400, 460800, 9600]
    assert changes[:8] == [(round(1.2 * (k + 1), 1), b) for k, b in enumerate(order)]
    assert [b for _, b in changes[8:16]] == order  # and round again
    assert events == [(10.8, ConfigEventKind.NOT_FOUND)]  # said once, after every baud was listened to
    assert cfg.receiver_missing and sent == b""  # nothing is written to a port nobody is heard on
    assert ublox_text(ConfigEvent(ConfigEventKind.NOT_FOUND)) == (
        mavlink.MAV_SEVERITY_WARNING, "GPS: no receiver at any baud 4800-460800")


def test_garbage_finds_nothing_and_a_valid_frame_finds_the_receiver_at_that_baud() -> None:
    from sitl.gps import format_gga
    from sitl.uart_wire import misread

    gga = format_gga("120000.00", ("3824.37800", "11047.50800"), 1, 8, 0.9, 1400.0)
    cfg = UbloxConfigurator(port_baud=9600, move_to_baud=115200)
    cfg.poll(0.0)
    for k in range(1, 5):  # a receiver at 38400 read at the URL's 9600: its GGA misread
        assert cfg.on_bytes(misread(gga * 3, 38400, 9600, random.Random(k)).data, k * 0.2) == ConfigOutput()
    changes, _events, _sent = _probe_bauds(cfg, 5.0)
    assert cfg.baud == 38400 and changes[-1] == (4.8, 38400)
    out = cfg.on_bytes(gga[:30], 5.0)  # half a sentence is not yet a frame
    assert out == ConfigOutput() and cfg.state is ConfigState.SEARCHING
    out = cfg.on_bytes(gga[30:], 5.05)
    assert _kinds(out.events) == [ConfigEventKind.FOUND] and out.events[0].baud == 38400
    assert out.send == UBXMessage("MON", "MON-VER", 2).serialize() and cfg.state is ConfigState.DETECTING
    assert ublox_text(out.events[0]) == (mavlink.MAV_SEVERITY_INFO, "GPS: receiver found at 38400 baud (NMEA)")
    assert not cfg.receiver_missing and cfg.found_baud == 38400
    # MON-VER's answer: the u-blox 6 is moved from where it was found to GPS_UBX_BAUD
    sent = cfg.on_frame(NEO6M_VER, 5.1).send
    assert UBXReader.parse(sent, msgmode=1).identity == "CFG-PRT" and cfg.steps[0].baud == 115200


def test_without_a_uart_or_with_gps_auto_config_0_nothing_is_searched() -> None:
    for cfg in (UbloxConfigurator(enabled=False, port_baud=9600), UbloxConfigurator(port=UbxPort.USB, port_baud=9600),
                UbloxConfigurator()):
        changes, events, _sent = _probe_bauds(cfg, 15.0)
        assert changes == [] and events == [] and cfg.baud in (9600, None) and not cfg.receiver_missing
    assert UbloxConfigurator(enabled=False, port_baud=9600).state is ConfigState.OFF


# ----- the baud search in lockstep: receivers at another baud than the URL's, none at all, a u-blox 8 -----
@pytest.mark.parametrize("receiver_baud", [38400, 4800])
def test_lockstep_a_neo6m_at_another_baud_is_found_moved_to_gps_ubx_baud_and_gives_fixes(receiver_baud: int) -> None:
    """A NEO-6M whose UART runs at 38400 (or 4800: saved so by hand) with the URL saying 9600: the companion
    reads garbage at 9600, goes round ArduPilot's bauds, finds it by a valid NMEA sentence, moves it to
    GPS_UBX_BAUD 115200 and configures it there; its UBX fixes at 5 Hz reach the vehicle."""
    neo = dataclasses.replace(NEO_6M, factory_baud=receiver_baud)
    sent, runtime, texts, world = _lockstep(neo, 16.0, {"GPS_UBX_BAUD": 115200}, baud=9600)
    said = [x for _, _, x in texts]
    assert f"GPS: receiver found at {receiver_baud} baud (NMEA)" in said, said
    assert "GPS: u-blox 6 moved to 115200 baud" in said and "GPS: u-blox 6 configured at 5 Hz" in said, said
    found_s = next(t for t, _, x in texts if x.startswith("GPS: receiver found"))
    probe = 1 + [115200, 4800, 19200, 38400].index(receiver_baud)  # 9600 first, then the list
    assert 2.0 + 1.2 * probe < found_s < 2.0 + 1.2 * (probe + 1) + 0.05, texts
    assert world.gps.framing_errors > 0  # what it sent while the port was at other bauds, misread
    assert world.gps.ublox.baud == 115200 and runtime.gps_transport.baud == 115200 and not runtime.ublox.failed
    assert _count(sent, 12.0, 16.0) == (0, 20, 0)  # UBX at 5 Hz, read right at 115200
    assert runtime._last_fix is not None and runtime._last_fix.valid and runtime.vehicle.estimator is not None
    assert not runtime.ublox.receiver_missing


def _arm(_world, gcs_line: MemoryLine, _t: float) -> None:
    mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    gcs_line.feed(mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
                  .pack(mav))


def test_lockstep_a_silent_port_is_searched_at_every_baud_and_arming_says_gps_not_found() -> None:
    _sent, runtime, texts, world = _lockstep(NEO_6M, 16.0, baud=9600, silent=True, at_s=15.0, action=_arm)
    warned = [(round(t, 2), x) for t, sev, x in texts if sev == mavlink.MAV_SEVERITY_WARNING and x.startswith("GPS:")]
    # the companion's start at 2 s, then nine bauds of 1.2 s; said again to the ground station heard at 15 s
    assert warned == [(12.8, "GPS: no receiver at any baud 4800-460800"),
                      (15.0, "GPS: no receiver at any baud 4800-460800")], texts
    prearm = [x for _, sev, x in texts if x.startswith("PreArm:")]
    assert prearm and prearm[0].startswith("PreArm: GPS not found at any baud"), texts
    assert runtime.ublox.receiver_missing and runtime.ublox.state is ConfigState.SEARCHING
    assert runtime.gps_transport.bytes_out == 0 and world.gps.ublox.acks == 0  # nothing sent to nobody
    assert not runtime.vehicle.armed


def test_lockstep_a_neo_m8n_is_configured_with_nav_pvt_at_5_hz() -> None:
    sent, runtime, texts, world = _lockstep(NEO_M8N, 8.0, baud=9600)
    said = [x for _, _, x in texts]
    assert "GPS: u-blox 7/M8 HW 00080000 SW ROM CORE 3.01 (107" in said, said  # 50 characters
    assert "GPS: u-blox 7/M8 configured at 5 Hz" in said and not runtime.ublox.failed, said
    assert runtime.ublox.version.generation is Generation.U7_M8
    assert [s.what for s in runtime.ublox.steps][:2] == ["NAV-PVT output", "NMEA GGA off"]
    assert world.gps.ublox.ubx_out == {NAV_PVT} and not world.gps.ublox.nmea_out and world.gps.ublox.sbas
    assert _count(sent, 4.0, 8.0) == (0, 0, 20)  # NAV-PVT alone at 5 Hz, no NMEA
    assert runtime.ublox.measured_rate_hz == pytest.approx(5.0, abs=0.34)
    assert runtime._last_fix is not None and runtime._last_fix.valid and runtime.vehicle.estimator is not None


def test_lockstep_gps_auto_config_0_keeps_the_urls_baud_whatever_the_receiver_is_at() -> None:
    neo = dataclasses.replace(NEO_6M, factory_baud=38400)
    _sent, runtime, texts, world = _lockstep(neo, 14.0, {"GPS_AUTO_CONFIG": 0}, baud=9600)
    assert runtime.gps_transport.baud == 9600 and runtime.ublox.probes == 0 and runtime.gps_transport.bytes_out == 0
    assert not [x for _, _, x in texts if x.startswith("GPS:")] and not runtime.ublox.receiver_missing
    assert world.gps.framing_errors > 0 and runtime._last_fix is None  # set up by hand wrongly: garbage, no fix


def test_fuzz_random_bytes_never_end_the_search_and_never_write() -> None:
    rng = random.Random(11)
    cfg = UbloxConfigurator(port_baud=9600, move_to_baud=115200)
    t = 0.0
    for _ in range(3000):  # 30 s of reads of up to 200 random bytes every 10 ms
        t += 0.01
        assert cfg.on_bytes(rng.randbytes(rng.randrange(1, 200)), t).send == b""
        assert cfg.poll(t).send == b""
    assert cfg.state is ConfigState.SEARCHING and cfg.receiver_missing and cfg.probes == 25
