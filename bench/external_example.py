"""examples/centre.py on many seeds: does a tool's own task get learnt through sonqld?

For each seed a fresh learner and daemon (examples/centre.toml, on a free loopback port) and
the example script as the plant; the script scores the greedy policy against random actions
on its own task. Prints one line per seed and how many seeds beat random by MARGIN or more.

    .venv/bin/python bench/external_example.py --seeds 10
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

from sonqld.demo import free_port

ROOT = Path(__file__).resolve().parents[1]
MARGIN = 0.5
"""Mean reward per step by which the greedy policy must beat random actions ("clearly")."""


def one_seed(seed: int, work: Path) -> dict[str, float]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    config = tomllib.loads((ROOT / "examples" / "centre.toml").read_text())
    path = work / f"centre-{seed}.json"
    path.write_text(json.dumps(config | {"zenoh": {"connect": [endpoint]}}))
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "sonqld.cli", role, "--config", str(path)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        for role in ("learn", "run")
    ]
    script = [sys.executable, str(ROOT / "examples" / "centre.py"), "--listen", endpoint]
    try:
        done = subprocess.run(
            [*script, "--seed", str(seed)],
            capture_output=True,
            text=True,
            timeout=300,
            check=True,
        )
    finally:
        for p in procs:
            p.kill()
            p.wait()
    result: dict[str, float] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    args = ap.parse_args()
    gains = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            t0 = time.monotonic()
            r = one_seed(seed, Path(tmp))
            gains.append(r["greedy"] - r["random"])
            print(
                f"seed {seed}: greedy {r['greedy']:+.3f}, random {r['random']:+.3f} per step "
                f"({time.monotonic() - t0:.1f} s)",
                flush=True,
            )
    wins = sum(g >= MARGIN for g in gains)
    print(
        f"greedy beats random by >= {MARGIN}: {wins}/{len(gains)} seeds; "
        f"gain median {statistics.median(gains):+.3f}, min {min(gains):+.3f}"
    )


if __name__ == "__main__":
    main()
