"""Plots of a simulated run, for a person to look at (like the paper's figures 5 and 6).

Top: the planned legs, raw GPS fixes, the follower's filtered track and the true track, in the
mission's local east-north frame (metres from home). Bottom: cross-track error against time,
true and as the follower believed it.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from sitl.lockstep import SimResult  # noqa: E402


def plot_run(result: SimResult, out_path: str | Path, title: str | None = None) -> Path:
    track = result.track
    report = result.report
    fig, (ax_map, ax_xt) = plt.subplots(2, 1, figsize=(9, 11), gridspec_kw={"height_ratios": [3, 1.3]})
    for i, (e0, n0, e1, n1) in enumerate(track.legs_en):
        ax_map.plot([e0, e1], [n0, n1], color="black", lw=1.2, ls="--", label="planned legs" if i == 0 else None)
        ax_map.plot([e1], [n1], marker="o", color="black", ms=5)
    labelled: set[bool] = set()
    for inclusion, outline in track.zones_en:
        ze, zn = zip(*outline, *outline[:1], strict=True)
        label = None if inclusion in labelled else "inclusion zone" if inclusion else "exclusion zone"
        labelled.add(inclusion)
        if inclusion:
            ax_map.plot(ze, zn, color="tab:blue", lw=1.0, ls=":", label=label)
        else:
            ax_map.fill(ze, zn, color="tab:red", alpha=0.25, lw=0.8, label=label)
    if track.route_en:
        re_, rn = zip(*track.route_en, strict=True)
        ax_map.plot(re_, rn, color="tab:purple", lw=1.1, marker=".", ms=4, label="route around zones (OA_TYPE 2)")
    if track.gps_en:
        ge, gn = zip(*track.gps_en, strict=True)
        ax_map.scatter(ge, gn, s=2, color="tab:orange", alpha=0.35, label="raw GPS fixes", linewidths=0)
    est = [p for p in track.est_en if p is not None]
    if est:
        ee, en = zip(*est, strict=True)
        ax_map.plot(ee, en, color="tab:blue", lw=1.0, label=f"{report['follower']} estimate")
    if track.true_en:
        te, tn = zip(*track.true_en, strict=True)
        ax_map.plot(te, tn, color="tab:green", lw=1.4, label="true track")
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.set_xlabel("east of home (m)")
    ax_map.set_ylabel("north of home (m)")
    ax_map.grid(alpha=0.3)
    ax_map.legend(loc="best", fontsize=8)
    heading = title or (
        f"{report.get('plan', '')}  follower={report['follower']}  gps={report['gps']}  seed={report['seed']}\n"
        f"stop error {report['final_stop_error_m']:.2f} m (own estimate {report['control_stop_error_m']:.2f} m), "
        f"cross-track RMS {report['xtrack_rms_m']:.2f} m, GPS CEP {report['gps_cep_m']:.2f} m"
    )
    ax_map.set_title(heading, fontsize=9)

    t = track.t_s
    ax_xt.plot(t, [v if v is not None else float("nan") for v in track.xtrack_true_m], color="tab:green",
               lw=0.9, label="true cross-track")
    ax_xt.plot(t, [v if v is not None else float("nan") for v in track.xtrack_control_m], color="tab:blue",
               lw=0.9, label="cross-track the follower believes")
    ax_xt.axhline(0.0, color="black", lw=0.6)
    ax_xt.set_xlabel("time (s)")
    ax_xt.set_ylabel("cross-track (m, + right)")
    ax_xt.grid(alpha=0.3)
    ax_xt.legend(loc="best", fontsize=8)
    fig.tight_layout()
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
