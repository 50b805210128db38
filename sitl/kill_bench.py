"""The kill-switch benchmark (``rover-companion bench kill``): how fast a kill stops the motors, measured at the base.

One lockstep run of the rover's own program (``sitl.kill_rig``) with the base firmware in simavr:
the rover is armed and drives (AUTO on the mission, MANUAL with MANUAL_CONTROL streaming, or AUTO
with a mission upload in progress), and at a seeded random moment (microsecond resolution) the
ground station sends a kill: QGC's Emergency Stop (ARM_DISARM p1=0 p2=21196) or
DO_FLIGHTTERMINATION p1=1, in turn, sometimes repeated. The latency is from the kill's arrival at
the companion to the first moment the firmware's Timer 4 compare registers read neutral (both
sides zero duty). Then the bench checks what the base did: the motors stayed off, the firmware
reported its latch, every copy of the kill was acked ACCEPTED, one "killing the base" and one
"Base kill latched" text per kill (not one per copy), the upload finished; then it arms again.

The second part goes through the radio model (``sitl.radio``: 57600 baud, 40 ms, 30 % loss each
way, telemetry streaming) with a client that repeats the kill every 0.2 s until it hears the
COMMAND_ACK: from the first send to motors off.

The clock is simulated time (see ``sitl.kill_rig``): simavr counts the ATmega2560's cycles and
paces UART0 at 115200 baud; the companion's processing takes no simulated time, and its host CPU
time for the loop pass that handled each kill is reported beside (``companion_pass_us``), and
added to each kill's latency (``latency_plus_pass_ms``: as if that pass had taken as long on the Pi).
"""

from __future__ import annotations

import enum
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mission.items import Mission
from companion.safety import KillRequest
from sitl.bench import percentile
from sitl.kill_rig import KillRig, kill_message, seeded
from sitl.radio import RadioConfig

__all__ = ["KillRecord", "DriveState", "LOSSY_RADIO", "run_kill_bench"]

LOSSY_RADIO = RadioConfig(baud=57600, latency_s=0.040, loss=0.30)
REPEAT_S = 0.2  # the lossy client's kill repeat period
AFTER_KILL_S = 0.3  # how long the bench watches the base after a kill (duplicates and sticks go on)
DRIVE_S = (0.15, 0.8)  # the kill comes this long (uniform) after the motors start
UPLOAD_LEAD_S = (0.005, 0.04)  # an upload starts this long before the kill: still in progress at it
DRIVE_TIMEOUT_S = 15.0
RESUME_S = 1.5  # an arm in AUTO drives on the mission within this, unless the mission has finished
MANUAL_MODE, AUTO_MODE = 0, 10
CLOCK_TEXT = ("simulated time, one lockstep clock for the world, the firmware and the companion: simavr runs the "
              "ATmega2560 cycle by cycle and paces UART0 at 115200 baud (94 us a byte); the companion's processing "
              "takes no simulated time (its host CPU time per kill is companion_pass_us, added to the latency in "
              "latency_plus_pass_ms)")


class DriveState(enum.Enum):
    """What the rover was doing when the kill came."""

    AUTO = "auto"  # driving the mission
    MANUAL = "manual"  # teleoperated, MANUAL_CONTROL arriving at 20 Hz, before and after the kill
    UPLOAD = "upload"  # driving the mission while a mission upload is in progress


@dataclass(slots=True)
class KillRecord:
    """One kill and what the base did."""

    link: str  # "direct" or "lossy"
    request: str  # companion.safety.KillRequest value
    state: str  # DriveState value
    sent_s: float  # the first copy sent
    arrived_s: float | None  # the first copy at the companion
    off_s: float | None  # the firmware's compare registers neutral
    latency_ms: float | None  # arrival -> off
    from_send_ms: float | None  # first send -> off
    copies_sent: int
    copies_delivered: int
    acks_sent: int  # COMMAND_ACK for the kill written by the companion
    acks_accepted: int
    acks_received: int  # ... that reached the operator
    kill_texts: int  # "...: disarmed, killing the base"
    latch_texts: int  # "Base kill latched: ..."
    latched: bool  # the firmware reported its latch and still did at the end
    stayed_off: bool  # the outputs did not leave neutral after the kill (until the next arm)
    pass_us: float | None = None  # host CPU time of the companion's loop pass that handled the first copy
    upload_in_progress: bool | None = None
    upload_result: int | None = None

    @property
    def ok(self) -> bool:
        """Stopped, latched, every delivered copy acked ACCEPTED, one text each, no drive after."""
        return (self.off_s is not None and self.latched and self.stayed_off
                and self.acks_sent == self.copies_delivered == self.acks_accepted and self.copies_delivered >= 1
                and self.kill_texts == 1 and self.latch_texts == 1
                and self.upload_result in (None, mavlink.MAV_MISSION_ACCEPTED))


def _summary(values: list[float]) -> dict:
    if not values:
        return {"median": None, "p99": None, "max": None, "min": None}
    return {"median": round(percentile(values, 50), 3), "p99": round(percentile(values, 99), 3),
            "max": round(max(values), 3), "min": round(min(values), 3)}


class _Bench:
    def __init__(self, rig: KillRig, seed: int) -> None:
        self.rig = rig
        self.rng = seeded(seed, "moments")
        self.records: list[KillRecord] = []
        self.skipped = 0  # a chosen moment at which the motors happened to be neutral
        self.no_drive = 0  # a cycle whose rover did not start driving in time
        self.mode: int | None = AUTO_MODE  # the mode the operator last set (the setup's AUTO)

    def _drive(self, state: DriveState, lossy: bool) -> bool:
        """Arm and drive in ``state``; True once the base applies a non-neutral duty."""
        rig = self.rig
        rig.manual = None
        mode = MANUAL_MODE if state is DriveState.MANUAL else AUTO_MODE
        if mode != self.mode:  # a kill leaves the mode as it was: only a change is asked for
            self.mode = mode if rig.set_mode(mode) == mavlink.MAV_RESULT_ACCEPTED else None
        if state is DriveState.MANUAL:
            rig.manual = (0.6, self.rng.uniform(-0.3, 0.3))
        if not rig.arm():
            return False
        if mode == MANUAL_MODE or rig.wait_driving(RESUME_S):
            return rig.wait_driving(DRIVE_TIMEOUT_S)
        # Not driving: the mission had finished (HOLD), or a failsafe held it: start it again.
        self.mode = AUTO_MODE if rig.command_until_acked(mavlink.MAV_CMD_MISSION_START, 0, 0) == \
            mavlink.MAV_RESULT_ACCEPTED else None
        return rig.wait_driving(DRIVE_TIMEOUT_S)

    def cycle(self, request: KillRequest, state: DriveState, lossy: bool) -> None:
        rig = self.rig
        if not self._drive(state, lossy):
            self.no_drive += 1
            return
        kill_us = rig.t_us + round(self.rng.uniform(*DRIVE_S) * 1e6)
        upload_us = kill_us - round(self.rng.uniform(*UPLOAD_LEAD_S) * 1e6) if state is DriveState.UPLOAD else None
        if upload_us is not None:
            rig.advance_to(upload_us / 1e6)
            rig.start_upload()
        rig.advance_to(kill_us / 1e6)
        if rig.motors_off:
            self.skipped += 1
            return
        in_progress = None if rig.upload is None or state is not DriveState.UPLOAD else rig.upload.result is None
        t_k = rig.t_s
        delivered_before = len(rig.delivered)
        msg = kill_message(request)
        copies = 0
        if lossy:
            while copies == 0 or (not rig.received.acks_for(msg.command, t_k) and rig.t_s - t_k < 5.0):
                rig.send(msg)
                copies += 1
                rig.advance_until(lambda: bool(rig.received.acks_for(msg.command, t_k)), rig.t_s + REPEAT_S)
            rig.advance_to(rig.t_s + AFTER_KILL_S)
        else:
            rig.send(msg, now=True)
            copies = 1
            for delay_s in sorted(self.rng.uniform(0.005, AFTER_KILL_S - 0.1)
                                  for _ in range(self.rng.choice((0, 0, 1, 2)))):
                rig.advance_to(t_k + delay_s)
                rig.send(msg, now=True)
                copies += 1
            rig.advance_to(t_k + AFTER_KILL_S)
        if state is DriveState.UPLOAD and rig.upload is not None:
            upload = rig.upload
            rig.advance_until(lambda: upload.result is not None, rig.t_s + 10.0)
        self.records.append(self._record(request, state, lossy, t_k, delivered_before, copies, in_progress))
        rig.manual = None
        rig.upload = None

    def _record(self, request: KillRequest, state: DriveState, lossy: bool, t_k: float, delivered_before: int,
                copies: int, in_progress: bool | None) -> KillRecord:
        rig = self.rig
        kill_us = round(t_k * 1e6)
        delivered = rig.delivered[delivered_before:]
        arrived_s = delivered[0][0] if delivered else None
        arrived_us = round(arrived_s * 1e6) if arrived_s is not None else None
        off_us = rig.probe.first_neutral_from(arrived_us) if arrived_us is not None else None
        command = kill_message(request).command
        acks = rig.sent.acks_for(command, t_k)
        latched = rig.base_latched and any(t >= t_k and value for t, value in rig.base_latch_changes)
        upload = rig.upload
        return KillRecord(
            link="lossy" if lossy else "direct",
            request=request.value,
            state=state.value,
            sent_s=round(t_k, 6),
            arrived_s=round(arrived_s, 6) if arrived_s is not None else None,
            off_s=off_us / 1e6 if off_us is not None else None,
            latency_ms=(off_us - arrived_us) / 1000.0 if off_us is not None and arrived_us is not None else None,
            from_send_ms=(off_us - kill_us) / 1000.0 if off_us is not None else None,
            copies_sent=copies,
            copies_delivered=len(delivered),
            acks_sent=len(acks),
            acks_accepted=sum(1 for a in acks if a[2] == mavlink.MAV_RESULT_ACCEPTED),
            acks_received=len(rig.received.acks_for(command, t_k)),
            kill_texts=len(rig.sent.texts_since(t_k, "killing the base")),
            latch_texts=len(rig.sent.texts_since(t_k, "Base kill latched")),
            latched=latched,
            stayed_off=off_us is not None and not rig.probe.drove_between(off_us, rig.t_us),
            pass_us=round(rig.kill_pass_cpu_s[delivered_before] * 1e6, 1) if delivered else None,
            upload_in_progress=in_progress,
            upload_result=upload.result if upload is not None and state is DriveState.UPLOAD else None,
        )


_STATES = (DriveState.AUTO, DriveState.MANUAL, DriveState.UPLOAD)
_REQUESTS = (KillRequest.EMERGENCY_STOP, KillRequest.FLIGHT_TERMINATION)


def run_kill_bench(mission: Mission, *, kills: int = 200, lossy_kills: int = 40, seed: int = 1,
                   base: str = "simavr", progress: Callable[[str], None] | None = None,
                   state_writes: str = "thread") -> dict:
    """Run ``kills`` kills on a direct link, then ``lossy_kills`` through the lossy radio; the report.

    :param base: ``simavr`` (the firmware: the measured figures) or ``sim`` (the stand-in, for a
        quick check of the behaviour; its latency is the stand-in's millisecond tick, not the firmware's).
    :param state_writes: ``thread``: state files written by the port's writer thread, as on the
        rover (waited for between passes: the run is the same every time); ``inline``: by the
        pass that saves them, as before (``write_pass_ms`` then includes their fsync).
    """
    wall0 = time.perf_counter()
    with KillRig(mission, base=base, seed=seed, state_writes=state_writes) as rig:
        if not rig.wait_started():
            raise RuntimeError(f"the rover never started its mission: {rig.setup.failure or 'no pre-arm pass'}")
        rig.send(mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_ALL, 4, 1))
        bench = _Bench(rig, seed)
        attempts = 0
        while len(bench.records) < kills and attempts < 3 * kills + 10:
            i = attempts
            attempts += 1
            before = len(bench.records)
            bench.cycle(_REQUESTS[i % 2], _STATES[(i // 2) % 3], lossy=False)
            if progress is not None and len(bench.records) > before and len(bench.records) % 25 == 0:
                progress(f"{len(bench.records)}/{kills} kills, simulated {rig.t_s:.0f} s")
        direct_records = list(bench.records)
        if lossy_kills > 0:
            rig.use_radio(LOSSY_RADIO, seed=seed)
            attempts = 0
            while len(bench.records) - len(direct_records) < lossy_kills and attempts < 3 * lossy_kills + 10:
                before = len(bench.records)
                bench.cycle(_REQUESTS[attempts % 2], DriveState.AUTO, lossy=True)
                attempts += 1
                done = len(bench.records) - len(direct_records)
                if progress is not None and len(bench.records) > before and done % 10 == 0:
                    progress(f"{done}/{lossy_kills} kills through the lossy radio, simulated {rig.t_s:.0f} s")
        lossy_records = bench.records[len(direct_records):]
        sim_s = rig.t_s
        store_ms = [w * 1000.0 for w in rig.store_pass_wall_s]
        write_ms = [w * 1000.0 for w in rig.write_pass_wall_s]
        radio_stats = {d: asdict(rig.radio.stats(d)) for d in ("to_vehicle", "to_gcs")} if rig.radio else None
    wall_s = time.perf_counter() - wall0
    return _report(direct_records, lossy_records, bench, seed=seed, base=base, sim_s=sim_s, wall_s=wall_s,
                   store_ms=store_ms, write_ms=write_ms, state_writes=state_writes, radio_stats=radio_stats)


def _report(direct: list[KillRecord], lossy: list[KillRecord], bench: _Bench, *, seed: int, base: str,
            sim_s: float, wall_s: float, store_ms: list[float], write_ms: list[float], state_writes: str,
            radio_stats: dict | None) -> dict:
    latencies = [r.latency_ms for r in direct if r.latency_ms is not None]
    lossy_ms = [r.from_send_ms for r in lossy if r.from_send_ms is not None]
    everyone = direct + lossy
    by_state = {s.value: _summary([r.latency_ms for r in direct if r.state == s.value and r.latency_ms is not None])
                for s in _STATES}
    by_request = {q.value: _summary([r.latency_ms for r in direct if r.request == q.value and r.latency_ms is not None])
                  for q in _REQUESTS}
    failures = [asdict(r) for r in everyone if not r.ok]
    return {
        "latency_ms": _summary(latencies),
        "kills": len(direct),
        "lossy_ms": _summary(lossy_ms),
        "lossy_kills": len(lossy),
        "lossy_arrival_to_off_ms": _summary([r.latency_ms for r in lossy if r.latency_ms is not None]),
        "lossy_copies": dict(sorted(Counter(r.copies_sent for r in lossy).items())),
        "lossy_radio": {"baud": LOSSY_RADIO.baud, "latency_ms": LOSSY_RADIO.latency_s * 1000.0,
                        "loss": LOSSY_RADIO.loss, "repeat_s": REPEAT_S, "stats": radio_stats},
        "by_state_ms": by_state,
        "by_request_ms": by_request,
        "stopped": sum(1 for r in everyone if r.off_s is not None and r.stayed_off),
        "acked": sum(1 for r in everyone if r.acks_sent == r.copies_delivered == r.acks_accepted),
        "latched": sum(1 for r in everyone if r.latched),
        "copies_delivered": sum(r.copies_delivered for r in everyone),
        "acks_sent": sum(r.acks_sent for r in everyone),
        "duplicates": sum(max(0, r.copies_delivered - 1) for r in everyone),
        "uploads_in_progress": sum(1 for r in direct if r.upload_in_progress),
        "uploads_accepted": sum(1 for r in direct if r.upload_result == mavlink.MAV_MISSION_ACCEPTED),
        "ok": sum(1 for r in everyone if r.ok),
        "failures": failures,
        "skipped_moments": bench.skipped,
        "no_drive_cycles": bench.no_drive,
        "companion_pass_us": _summary([r.pass_us for r in direct if r.pass_us is not None]),
        "upload_store_pass_ms": _summary(store_ms),
        "write_pass_ms": _summary(write_ms),
        "write_passes": len(write_ms),
        "state_writes": state_writes,
        "latency_plus_pass_ms": _summary([r.latency_ms + r.pass_us / 1000.0 for r in direct
                                          if r.latency_ms is not None and r.pass_us is not None]),
        "seed": seed,
        "base": base,
        "clock": CLOCK_TEXT,
        "sim_time_s": round(sim_s, 3),
        "wall_time_s": round(wall_s, 2),
    }


def summary_line(report: dict) -> str:
    lat, lossy = report["latency_ms"], report["lossy_ms"]
    return (f"kill: {report['kills']} kills, arrival -> neutral median {lat['median']} ms, p99 {lat['p99']} ms, "
            f"max {lat['max']} ms; lossy radio {report['lossy_kills']} kills, first send -> neutral median "
            f"{lossy['median']} ms, p99 {lossy['p99']} ms; {report['ok']} of "
            f"{report['kills'] + report['lossy_kills']} ok, {len(report['failures'])} failures")
