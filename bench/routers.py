"""Weights delay through two sites' routers (mutual TLS, access control) against direct peers.

Runs the plant, the daemon and the learner (deploy/config/uris-yaw.toml at --time-scale) for
--seconds twice, on loopback:

- `direct`: loopback peers, no router, no TLS (the one-machine default: the plant listens, the
  others use the shipped peer.json5 and gossip connects every pair);
- `routers`: tests/sites.py's two sites: site A's router (deploy/zenoh/site-a-router-mtls.json5)
  with the plant and the daemon as its clients, site B's (site-b-router-mtls.json5, connected
  to A's) with the learner, each process a client-mtls.json5 client with its own certificate.

Two figures per run, from the wall-stamp attachment the learner puts on every Weights message
(`sonqld.bus.wall_stamp`, one clock: one machine):

- publish -> arrival: the learner's put to its arrival in an operator session beside the
  daemon (site A's router; a peer in `direct`): the transport alone;
- publish -> use: what the daemon itself records (`sonqld run --metrics FILE`,
  `weights_publish_to_use`): the put to the first tick acting on those weights, so it adds
  the wait for the next tick (up to one period, 0.3 s / time scale).

    .venv/bin/python bench/routers.py --seconds 40
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from sites import STREAM, Sites, wait_for

from schemas import StreamTopic, stream_key
from sonqld import bus
from sonqld.daemon import percentiles


def run(mode: str, seconds: float, time_scale: float) -> dict[str, Any]:
    """One configuration: the two delays' percentiles (ms) and the weights counts."""
    with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
        sites = Sites(stack, Path(tmp), time_scale=time_scale, direct=mode == "direct")
        if mode == "routers":
            sites.start_router("a")
            sites.start_router("b")
        sites.open_observers()
        arrivals: list[float] = []
        lock = threading.Lock()

        def on_weights(sample: Any) -> None:
            age = bus.stamp_age(sample)
            if age is not None:
                with lock:
                    arrivals.append(age)

        key = stream_key(STREAM, StreamTopic.WEIGHTS)
        sub = sites.sessions["a"].declare_subscriber(key, on_weights)
        stack.callback(sub.undeclare)
        metrics = Path(tmp) / "metrics.json"
        order = (
            ["plant", "learner", "daemon"] if mode == "direct" else ["learner", "daemon", "plant"]
        )
        for role in order:
            extra = {"daemon": ["--metrics", str(metrics)], "plant": ["--seed", "3"]}.get(role, [])
            sites.start(role, *extra)
        wait_for(
            lambda: (t := sites.last("telemetry")) is not None and t.weights_version > 0,
            "the daemon acting on learnt weights",
            60.0,
        )
        with lock:
            arrivals.clear()  # from the first weights in use on: the steady state
        time.sleep(seconds)
        daemon = sites.procs["daemon"]
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(30)
        with lock:
            arrived = list(arrivals)
        used = json.loads(metrics.read_text())["weights_delay"]
        last = sites.last("telemetry")
        return {
            "mode": mode,
            "publish_to_arrival": percentiles(arrived),
            "publish_to_use": percentiles(used),
            "weights_arrived": len(arrived),
            "weights_used": len(used),
            "last_weights_version": last.weights_version if last else 0,
        }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--seconds", type=float, default=40.0, help="wall s measured per run (40)")
    p.add_argument("--time-scale", type=float, default=20.0, help="simulated time speed-up (20)")
    p.add_argument("--out", type=Path, help="write the figures here as JSON")
    args = p.parse_args()
    results = []
    for mode in ("direct", "routers"):
        print(f"[routers] {mode}: {args.seconds:.0f} s ...", file=sys.stderr, flush=True)
        results.append(run(mode, args.seconds, args.time_scale))
    period_ms = 300.0 / args.time_scale
    print(
        f"weights delay, {args.seconds:.0f} s per run at {args.time_scale:g}x "
        f"(tick period {period_ms:.1f} ms)"
    )
    print(f"{'':9s} {'publish -> arrival (ms)':>42s}   {'publish -> use (ms)':>42s}")
    for r in results:
        cells = []
        for name in ("publish_to_arrival", "publish_to_use"):
            f = r[name]
            cells.append(
                f"n {f['n']:4d}  p50 {f['p50_ms']:6.2f}  p99 {f['p99_ms']:6.2f}  "
                f"max {f['max_ms']:6.2f}"
                if f["n"]
                else "n 0"
            )
        print(f"{r['mode']:9s} {cells[0]:>42s}   {cells[1]:>42s}")
    if args.out:
        args.out.write_text(
            json.dumps(
                {"time_scale": args.time_scale, "seconds": args.seconds, "runs": results}, indent=2
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
