"""Mutation fuzzing at volume as an outside peer, against the real plant, learner and daemon.

Starts the three processes (deploy/config/uris-yaw.toml at 20×) on a loopback hub, captures
their messages, floods schema-aware mutants of them (tests/mutator.py) on every key they
subscribe to for --seconds, as fast as this process can (or --rate messages/s), then runs
--recovery seconds without fuzzing. Prints the figures and writes them as JSON (--out):
inputs per key and mutation kind, rejections per key and reason (daemon telemetry, learner
status and exit log, plant exit log), processes alive and exit codes, ticks missed or late,
forged weights used (must be 0), the learner's samples against the daemon's, whether the
daemon takes up new weights and the reward recovers afterwards, RSS over time. Bounded: it
stops by itself. Exit status 0 when every requirement holds, 1 otherwise.

    .venv/bin/python bench/fuzz.py --seconds 120 --out fuzz.json
    .venv/bin/python bench/fuzz.py --seconds 30 --rate 2000
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from fuzz_run import Plan, run, summary


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=120.0, help="wall s of flooding (120)")
    p.add_argument("--rate", type=float, help="cap, messages/s over all keys (default: no cap)")
    p.add_argument("--capture", type=float, default=3.0, help="wall s of capture first (3)")
    p.add_argument("--recovery", type=float, default=20.0, help="wall s without fuzzing (20)")
    p.add_argument("--seed", type=int, default=0, help="the mutator's seed (0)")
    p.add_argument("--per-key", type=int, default=600, help="distinct mutants per key (600)")
    p.add_argument("--time-scale", type=float, default=20.0, help="simulated time speed-up (20)")
    p.add_argument(
        "--impersonate",
        action="store_true",
        help="put with the followed publishers' copied source info (a deliberate peer)",
    )
    p.add_argument("--out", type=Path, help="write the figures here as JSON")
    p.add_argument("--logs", type=Path, help="copy the processes' logs into this directory")
    args = p.parse_args()
    plan = Plan(
        flood_s=args.seconds,
        capture_s=args.capture,
        recovery_s=args.recovery,
        rate=args.rate,
        seed=args.seed,
        per_key=args.per_key,
        time_scale=args.time_scale,
        impersonate=args.impersonate,
        progress=lambda text: print(f"[fuzz] {text}", file=sys.stderr, flush=True),
    )
    with tempfile.TemporaryDirectory() as tmp:
        report = run(Path(tmp), plan)
        if args.logs:
            args.logs.mkdir(parents=True, exist_ok=True)
            for log in Path(tmp).glob("*.log"):
                shutil.copy(log, args.logs / log.name)
    text = json.dumps(report, indent=2, default=str)
    print(text)
    print(summary(report))
    if args.out:
        args.out.write_text(text)
    return 0 if all(report["requirements"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
