"""What ``bench nav --gps rtk`` adds to its table: the corrections' path, pooled over the runs.

Owns the pooling of the ``rtk`` and ``telemetry_hz`` keys of ``sitl.lockstep`` reports (the
corrections' age at the receiver, the share of epochs RTK fixed, the losses on the way, the
telemetry rates the ground station got) and their lines under the bench's table.
"""

from __future__ import annotations

from sitl.stats import percentile

__all__ = ["format_rtk_lines", "rtk_summary"]

WATCHED_STREAMS = ("ATTITUDE", "GLOBAL_POSITION_INT", "GPS_RAW_INT", "VFR_HUD", "SYS_STATUS", "NAMED_VALUE_FLOAT")


def rtk_summary(reports: list[dict]) -> dict | None:
    """Pooled figures of the runs that have an ``rtk`` key (None if none has)."""
    runs = [r["rtk"] for r in reports if r.get("rtk")]
    if not runs:
        return None
    medians = [r["age_median_s"] for r in runs if r["age_median_s"] is not None]
    p95s = [r["age_p95_s"] for r in runs if r["age_p95_s"] is not None]
    fixed = [r["fixed_fraction"] for r in runs]
    out: dict = {
        "runs": len(runs),
        "corrections": runs[0]["corrections"],
        "age_median_s": round(percentile(medians, 50), 3) if medians else None,
        "age_p95_s_median": round(percentile(p95s, 50), 3) if p95s else None,
        "age_p95_s_max": round(max(p95s), 3) if p95s else None,
        "fixed_fraction": {"median": round(percentile(fixed, 50), 4), "min": round(min(fixed), 4)},
        "standalone_fraction_median": round(percentile([r["standalone_fraction"] for r in runs], 50), 4),
        "receiver_frames_bad": sum(r["receiver_frames_bad"] for r in runs),
        "companion_port_dropped_bytes": sum(r["companion_port_dropped_bytes"] for r in runs),
        "radio_uplink_overflowed_bytes": sum(r["radio_uplink_overflowed_bytes"] for r in runs),
        "base_bytes_per_s": round(percentile([r["base_bytes_per_s"] for r in runs], 50), 1),
    }
    rates = [r["telemetry_hz"] for r in reports if r.get("telemetry_hz")]
    if rates:
        out["telemetry_hz_min"] = {name: min(r.get(name, 0.0) for r in rates) for name in WATCHED_STREAMS}
    return out


def format_rtk_lines(result: dict, followers: list[str]) -> str:
    lines = []
    for f in followers:
        s = result.get(f, {}).get("rtk")
        if not s:
            continue
        corr = s["corrections"]
        where = f"{corr['bytes']} B x {corr['rate_hz']:g} Hz" if corr else "none"
        lines.append(f"{f:<10} RTK: corrections {where}; age median {s['age_median_s']} s, "
                     f"p95 {s['age_p95_s_median']} s (max {s['age_p95_s_max']}); "
                     f"fixed {s['fixed_fraction']['median']:.1%} of epochs (min "
                     f"{s['fixed_fraction']['min']:.1%}); bad frames {s['receiver_frames_bad']}, port drops "
                     f"{s['companion_port_dropped_bytes']} B, radio overflow {s['radio_uplink_overflowed_bytes']} B")
        if "telemetry_hz_min" in s:
            rates = ", ".join(f"{k} {v:g}" for k, v in s["telemetry_hz_min"].items())
            lines.append(f"{'':<10} telemetry at the ground station, lowest run (Hz): {rates}")
    return "\n".join(lines)
