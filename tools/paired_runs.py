"""Paired comparison of two followers in a ``bench nav`` JSON: per run (same plan and seed), ours minus a peer.

The pooled medians of ``bench nav`` compare two samples; each run of one follower has a twin through
the other on the same plan, seed, drawn rover and receiver errors, so the per-run difference removes
what the runs share (with the NEO-6M, most of the true stop error is the receiver's bias where and when
the rover stops). For each key this prints the number of pairs, the median of the differences (a minus
b; negative: a is better), a percentile bootstrap confidence interval of that median (resampling the
pairs, seeded), and how many pairs a won. Stop keys are paired over the runs both completed.

    .venv/bin/python tools/paired_runs.py docs/bench/nav-neo6m.json --a companion --b pure-pursuit
"""

from __future__ import annotations

import argparse
import json
import math
import random
import statistics
import sys
from pathlib import Path

KEYS = ("final_stop_error_m", "control_stop_error_m", "control_xtrack_rms_m", "control_xtrack_with_turns_rms_m",
        "control_legs_xtrack_rms_m", "mission_time_s")
STOP_KEYS = frozenset({"final_stop_error_m", "control_stop_error_m", "mission_time_s"})  # both completed


def paired_differences(rows: list[dict], a: str, b: str, key: str) -> list[float]:
    """a's value minus b's for every (plan, seed) both ran (both completed, for a stop key)."""
    by_run: dict[tuple[str, int], dict[str, dict]] = {}
    for row in rows:
        by_run.setdefault((row["plan"], row["seed"]), {})[row["follower"]] = row
    diffs = []
    for run in by_run.values():
        if a not in run or b not in run:
            continue
        ra, rb = run[a], run[b]
        if key in STOP_KEYS and not (ra["reached"] and rb["reached"]):
            continue
        va, vb = ra.get(key), rb.get(key)  # a key newer than the JSON: no pair
        if va is None or vb is None or math.isnan(va) or math.isnan(vb):
            continue
        diffs.append(va - vb)
    return diffs


def bootstrap_median_ci(diffs: list[float], level: float = 0.95, resamples: int = 10000,
                        seed: int = 1) -> tuple[float, float]:
    """Percentile bootstrap interval of the median of ``diffs`` (resampling with replacement)."""
    rng = random.Random(seed)
    n = len(diffs)
    medians = sorted(statistics.median(rng.choices(diffs, k=n)) for _ in range(resamples))
    lo = medians[int(math.floor((1.0 - level) / 2.0 * resamples))]
    hi = medians[min(resamples - 1, int(math.ceil((1.0 + level) / 2.0 * resamples)) - 1)]
    return lo, hi


def compare(result: dict, a: str, b: str, keys: tuple[str, ...] = KEYS) -> dict:
    rows = result.get("rows")
    if not rows:
        raise ValueError("this bench JSON has no per-run rows (bench nav writes them since the paired comparison)")
    out: dict = {"a": a, "b": b, "gps": result.get("gps"), "keys": {}}
    for key in keys:
        diffs = paired_differences(rows, a, b, key)
        if not diffs:
            out["keys"][key] = {"pairs": 0}
            continue
        lo, hi = bootstrap_median_ci(diffs)
        out["keys"][key] = {"pairs": len(diffs), "median_diff": round(statistics.median(diffs), 4),
                            "ci95": [round(lo, 4), round(hi, 4)], "a_better": sum(1 for d in diffs if d < 0.0),
                            "b_better": sum(1 for d in diffs if d > 0.0)}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("json", type=Path, help="a bench nav JSON")
    parser.add_argument("--a", default="companion", help="follower a (default companion)")
    parser.add_argument("--b", action="append", help="follower b, repeatable (default pure-pursuit and l1)")
    args = parser.parse_args(argv)
    try:
        result = json.loads(args.json.read_text())
        reports = [compare(result, args.a, b) for b in (args.b or ["pure-pursuit", "l1"])]
    except (OSError, ValueError, KeyError) as exc:
        sys.stderr.write(f"paired_runs: {args.json}: {exc}\n")
        return 1
    for rep in reports:
        print(f"{rep['a']} - {rep['b']} ({rep['gps']}):")
        for key, k in rep["keys"].items():
            if not k["pairs"]:
                print(f"  {key:<31} no pairs")
                continue
            unit = key.rsplit("_", 1)[-1]
            print(f"  {key:<31} pairs {k['pairs']:>3}  median diff {k['median_diff']:+.4f} {unit}  95% CI "
                  f"[{k['ci95'][0]:+.4f}, {k['ci95'][1]:+.4f}]  {rep['a']} better in {k['a_better']}, "
                  f"{rep['b']} in {k['b_better']}")
    print(json.dumps(reports))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
