#!/usr/bin/env python3
"""Fingerprints of lockstep runs, to show a speed change changed no behaviour and no figure.

    .venv/bin/python tools/lockstep_identical.py --out before.json      # before the change
    .venv/bin/python tools/lockstep_identical.py --check before.json    # after: every run identical

Each run (2 courses x 3 seeds x the ``companion`` and ``paper`` followers) keeps its whole
``sim`` report except the wall-time fields, and a SHA-256 of the full-precision track (truth,
estimate, cross-track errors, modes, duty, status light, every raw fix), so a change in the last
bit of a float that the report's rounding hides still fails the check.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
from pathlib import Path

from companion.mission.plan_files import load_mission
from companion.mission.plan_zones import load_plan_zones
from sitl.lockstep import run_sim

COURSES = ("mdrs_urc", "purbachal_square")
SEEDS = (1, 2, 3)
FOLLOWERS = ("companion", "paper")
WALL_FIELDS = ("wall_time_s", "sim_s_per_wall_s")


def fingerprint(plan: Path, seed: int, follower: str) -> dict:
    result = run_sim(load_mission(plan), zones=load_plan_zones(plan), seed=seed, follower=follower,
                     plan_name=plan.stem)
    report = {k: v for k, v in result.report.items() if k not in WALL_FIELDS}
    track = repr(dataclasses.astuple(result.track)).encode()
    return {"report": report, "track_sha256": hashlib.sha256(track).hexdigest()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--out", help="write the fingerprints here")
    group.add_argument("--check", help="compare with fingerprints written before")
    args = parser.parse_args()
    courses = Path(__file__).resolve().parents[1] / "companion/data/courses"
    runs = {}
    for course in COURSES:
        for seed in SEEDS:
            for follower in FOLLOWERS:
                key = f"{course} seed {seed} {follower}"
                runs[key] = fingerprint(courses / f"{course}.plan", seed, follower)
                print(key, runs[key]["track_sha256"][:12], flush=True)
    # Through JSON both ways, so tuples and lists compare alike.
    runs = json.loads(json.dumps(runs))
    if args.out:
        Path(args.out).write_text(json.dumps(runs, indent=1, sort_keys=True))
        return 0
    before = json.loads(Path(args.check).read_text())
    differ = [key for key in before if before[key] != runs.get(key)]
    for key in differ:
        old, new = before[key], runs.get(key) or {}
        fields = [k for k in old["report"] if old["report"][k] != new.get("report", {}).get(k)]
        print(f"DIFFERS: {key}: track {'same' if old['track_sha256'] == new.get('track_sha256') else 'differs'}, "
              f"report fields {fields}")
    print("identical" if not differ else f"{len(differ)} of {len(before)} runs differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
