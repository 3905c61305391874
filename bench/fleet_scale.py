"""How far one machine goes: streams per learner, daemons per machine, at a 0.3 s sample time.

`learner`: one `sonqld learn` process (the config's sweeps per sample, 3 for URIS yaw) and one
publisher process that plays N daemons: per stream the spec and a real daemon's samples
(recorded from in-process lock-step runs, replayed at one per 0.3 s in real time, the streams
staggered over the period). For N = 1, 2, 4, … it measures, after a warm-up, whether the
learner keeps up (it takes ≥ 98 % of the samples sent, and at the window's end each stream's
weights were trained on a sample at most two sample times old) and its CPU share and memory (RSS)
per stream. After the first N that does not keep up it tries once halfway back, then stops.

`daemons`: `sonqld demo --robots N --time-scale 1` (N daemons at SCHED_FIFO where allowed,
one learner, one plant process) for N = 1, 2, 4, …: per robot tick lateness and
reading→command latency, the worst robot against the real-time targets (lateness p99 ≤ 1 ms,
max ≤ 7.5 ms; reading→command p99 ≤ 2 ms), and the daemons' memory.

    .venv/bin/python bench/fleet_scale.py learner --out bench-out/scale-learner.json
    .venv/bin/python bench/fleet_scale.py daemons --out bench-out/scale-daemons.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import psutil
import zenoh

from plant_sim.uris.node import UrisPlant
from schemas import (
    LearnerStats,
    StreamId,
    StreamTopic,
    Weights,
    decode,
    encode,
    parse_stream_key,
    stream_key,
    stream_pattern,
)
from sonqld import bus, episode
from sonqld.appconfig import CONFIG_DIR, ZenohConfig, load
from sonqld.daemon import stream_spec
from sonqld.demo import CHECKOUT, free_port

SAMPLE_TIME = 0.3
TARGETS = {"lateness_p99_ms": 1.0, "lateness_max_ms": 7.5, "reading_to_command_p99_ms": 2.0}
MAX_AGE_S = 2 * SAMPLE_TIME
"""Keeping up: at the end of the window (its last tenth, median over streams and checks)
each stream's newest learnt sample is at most this old (it has waited for up to a sample
time, plus the sweeps and the 0.1 s publish period). A learner that falls behind ends far
beyond it, its backlog growing; a stall of a loaded machine passes (it shows in the p99)."""
SEQUENCES = 8
"""Distinct recorded sample sequences, shared out among the streams."""


def recorded(ticks: int) -> list[list[Any]]:
    """SEQUENCES daemons' yaw samples from lock-step runs of seeds 0.."""
    out = []
    for seed in range(SEQUENCES):
        cfg = load(CONFIG_DIR / "uris-yaw.toml", {"daemon": {"seed": seed}})
        run = episode.learn(cfg, UrisPlant(), seed, ticks, 1)
        out.append(run.samples["yaw"])
    return out


class Inbox:
    """The learner's latest weights and stats per stream (robot)."""

    def __init__(self) -> None:
        self.weights: dict[str, Weights] = {}
        self.stats: dict[str, LearnerStats] = {}
        self.lock = threading.Lock()

    def on_weights(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        w = decode(key, sample.payload.to_bytes(), Weights)
        with self.lock:
            self.weights[parse_stream_key(key)[0].robot] = w

    def on_stats(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        stats = decode(key, sample.payload.to_bytes(), LearnerStats)
        with self.lock:
            self.stats[parse_stream_key(key)[0].robot] = stats

    def samples_seen(self) -> int:
        with self.lock:
            return sum(w.samples_seen for w in self.weights.values())


def learner_step(
    n: int, sequences: list[list[Any]], warm: float, window: float, tmp: Path
) -> dict[str, Any]:
    """N streams into one learner for `warm` + `window` s of real time."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    base = load(
        CONFIG_DIR / "uris-yaw.toml",
        {
            "learner": {
                "streams": stream_pattern(StreamTopic.SAMPLES, behavior="target_following"),
                "publish_period": 0.1,
            },
            "zenoh": ZenohConfig(connect=(endpoint,)).model_dump(),
        },
    )
    config = tmp / f"learner-{n}.json"
    config.write_text(base.model_dump_json())
    behaviour = base.behaviour()
    spec = encode(stream_spec(base, behaviour, "yaw"))
    hub = zenoh.Config()
    hub.insert_json5("mode", '"peer"')
    hub.insert_json5("scouting/multicast/enabled", "false")
    hub.insert_json5("listen/endpoints", json.dumps([endpoint]))
    inbox = Inbox()
    with ExitStack() as stack:
        session = zenoh.open(hub)
        stack.callback(session.close)
        b = "target_following"
        subs = [
            session.declare_subscriber(
                stream_pattern(StreamTopic.WEIGHTS, behavior=b), inbox.on_weights
            ),
            session.declare_subscriber(
                stream_pattern(StreamTopic.LEARNER_STATS, behavior=b), inbox.on_stats
            ),
        ]
        stack.callback(lambda: [s.undeclare() for s in subs])
        sids = [StreamId(f"scale{i}", "target_following", "yaw") for i in range(n)]
        specs = [bus.latest_publisher(session, stream_key(s, StreamTopic.SPEC)) for s in sids]
        pubs = [bus.stream_publisher(session, stream_key(s, StreamTopic.SAMPLES)) for s in sids]
        for p in specs:
            p.put(spec)
        log = stack.enter_context((tmp / f"learner-{n}.log").open("wb"))
        learner = subprocess.Popen(
            [sys.executable, "-m", "sonqld.cli", "learn", "--config", str(config.resolve())],
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=CHECKOUT,
        )
        stack.callback(learner.kill)
        proc = psutil.Process(learner.pid)
        time.sleep(3.0)  # the learner up and subscribed
        sent = [0] * n
        start = time.monotonic()
        tick = 0
        cpu0 = rss0 = received0 = None
        sent0: list[int] = []
        lags: list[float] = []
        while time.monotonic() - start < warm + window:
            for i, pub in enumerate(pubs):  # staggered over the period
                due = start + (tick + i / n) * SAMPLE_TIME
                time.sleep(max(0.0, due - time.monotonic()))
                seq = sequences[i % SEQUENCES]
                s = seq[tick % len(seq)]
                stamp = tick * SAMPLE_TIME
                pub.put(encode(s.model_copy(update={"seq": tick, "stamp": stamp})))
                sent[i] += 1
            tick += 1
            elapsed = time.monotonic() - start
            if cpu0 is None and elapsed >= warm:
                t = proc.cpu_times()
                cpu0, rss0 = (t.user + t.system, time.monotonic()), proc.memory_info().rss
                received0 = inbox.samples_seen()
                sent0 = list(sent)
            if cpu0 is not None:  # how old each stream's newest learnt sample is
                with inbox.lock:
                    latest = dict(inbox.weights)
                newest = (tick - 1) * SAMPLE_TIME
                lags += [
                    newest - latest[s.robot].stamp if s.robot in latest else newest for s in sids
                ]
        t = proc.cpu_times()
        with inbox.lock:  # the last second's, while the samples still came
            sweeps = sum(st.sweeps_per_s for st in inbox.stats.values())
        assert cpu0 is not None and received0 is not None
        cpu = (t.user + t.system - cpu0[0]) / (time.monotonic() - cpu0[1])
        rss = proc.memory_info().rss
        time.sleep(1.5)  # the last weights and stats
        received = inbox.samples_seen()
        with inbox.lock:
            db = [w.db_size for w in inbox.weights.values()]
    published = sum(sent) - sum(sent0)
    final = statistics.median(lags[-max(1, len(lags) // 10) :]) if lags else float("inf")
    lags.sort()
    p99_lag = lags[int(0.99 * (len(lags) - 1))] if lags else float("inf")
    took = (received - received0) / published if published else 0.0
    keeps_up = took >= 0.98 and final <= MAX_AGE_S
    return {
        "streams": n,
        "keeps_up": keeps_up,
        "samples_taken_share": took,
        "newest_sample_age_final_s": final,
        "newest_sample_age_p99_s": p99_lag,
        "learner_cpu_share": cpu,
        "learner_rss_mb": rss / 2**20,
        "rss_growth_per_stream_kb": (rss - (rss0 or rss)) / 1024 / n,
        "sweeps_per_s": sweeps,
        "db_size_median": statistics.median(db) if db else 0,
    }


def run_learner(args: argparse.Namespace) -> dict[str, Any]:
    sequences = recorded(400)
    steps: list[dict[str, Any]] = []

    def step(n: int) -> bool:
        s = learner_step(n, sequences, args.warm, args.window, args.out.parent)
        steps.append(s)
        print(
            f"{n:4d} streams: keeps up {s['keeps_up']!s:5}  took "
            f"{100 * s['samples_taken_share']:5.1f} %  newest-sample age at the end "
            f"{s['newest_sample_age_final_s']:5.2f} s, p99 {s['newest_sample_age_p99_s']:5.2f} s"
            f"  CPU {100 * s['learner_cpu_share']:5.1f}"
            f" %  RSS {s['learner_rss_mb']:6.1f} MB  {s['sweeps_per_s']:6.0f} sweeps/s  "
            f"db median {s['db_size_median']}",
            flush=True,
        )
        return bool(s["keeps_up"])

    good, n = 0, 1
    while n <= args.max and step(n):
        good, n = n, 2 * n
    if good and n <= args.max and n - good > 1:
        step((good + n) // 2)
    return {"part": "learner", "sample_time": SAMPLE_TIME, "steps": steps}


def rss_of(marker: str, role: str) -> list[float]:
    """RSS (MB) of our processes whose command line names `marker` and `role`."""
    out = []
    for p in psutil.process_iter(["cmdline", "memory_info"]):
        cmd = " ".join(p.info["cmdline"] or [])
        if marker in cmd and f"sonqld.cli {role}" in cmd:
            out.append(p.info["memory_info"].rss / 2**20)
    return out


def daemons_step(n: int, minutes: float, out: Path) -> dict[str, Any]:
    run = out / f"daemons-{n}"
    argv = [sys.executable, "-m", "sonqld.cli", "demo", "--dof", "yaw", "--no-dashboard"]
    argv += ["--robots", str(n), "--time-scale", "1", "--sim-minutes", str(minutes)]
    argv += ["--out", str(run.resolve())]
    demo = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=CHECKOUT)
    rss: list[float] = []
    while demo.poll() is None:
        time.sleep(5.0)
        rss = rss_of(str(run), "run") or rss
    if demo.returncode != 0:
        raise SystemExit(
            f"demo failed: {demo.stderr.read().decode()[-1000:] if demo.stderr else ''}"
        )
    summary = json.loads((run / "summary.json").read_text())
    rt = summary["run"]["realtime"]
    # a robot without a figure (`{"n": 0}`: it never ticked, or never commanded) is the worst
    worst = {
        "lateness_p99_ms": max(r["tick_lateness"].get("p99_ms", math.inf) for r in rt.values()),
        "lateness_max_ms": max(r["tick_lateness"].get("max_ms", math.inf) for r in rt.values()),
        "reading_to_command_p99_ms": max(
            r["reading_to_command"].get("p99_ms", math.inf) for r in rt.values()
        ),
    }
    trips = [t for r in rt.values() if (t := r.get("plant_round_trip", {})).get("n")]
    plant = {f"plant_round_trip_{p}_ms": max(t[f"{p}_ms"] for t in trips) for p in ("p50", "p99")}
    return {
        "daemons": n,
        "within_targets": all(worst[k] <= v for k, v in TARGETS.items()),
        "worst_robot": worst | (plant if trips else {}),
        "stale_ticks": sum(r["stale_ticks"] for r in rt.values()),
        "ticks_per_robot": min(r["tick_lateness"]["n"] for r in rt.values()),
        "daemon_rss_mb": statistics.median(rss) if rss else None,
        "realtime": next(iter(rt.values()))["realtime"],
    }


def run_daemons(args: argparse.Namespace) -> dict[str, Any]:
    steps = []
    n = 1
    while n <= args.max:
        step = daemons_step(n, args.minutes, args.out.parent)
        steps.append(step)
        w = step["worst_robot"]
        print(
            f"{n:3d} daemons: within targets {step['within_targets']!s:5}  worst lateness p99 "
            f"{w['lateness_p99_ms']:.3f} ms, max {w['lateness_max_ms']:.2f} ms, reading→command "
            f"p99 {w['reading_to_command_p99_ms']:.2f} ms, plant round trip p99 "
            f"{w.get('plant_round_trip_p99_ms', math.nan):.2f} ms  stale {step['stale_ticks']}  "
            f"daemon RSS {step['daemon_rss_mb']} MB  ({step['realtime']})",
            flush=True,
        )
        n *= 2
    return {"part": "daemons", "targets": TARGETS, "steps": steps}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="part", required=True)
    lp = sub.add_parser("learner", help="streams per learner")
    lp.add_argument("--max", type=int, default=1024, help="most streams tried")
    lp.add_argument("--warm", type=float, default=20.0, help="s before measuring")
    lp.add_argument("--window", type=float, default=40.0, help="s measured")
    dp = sub.add_parser("daemons", help="daemons per machine")
    dp.add_argument("--max", type=int, default=16, help="most daemons tried")
    dp.add_argument("--minutes", type=float, default=1.0, help="real minutes per step")
    for p in (lp, dp):
        p.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    load_before = os.getloadavg()
    result = run_learner(args) if args.part == "learner" else run_daemons(args)
    result |= {"cpus": os.cpu_count(), "load_before": load_before, "load_after": os.getloadavg()}
    args.out.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
