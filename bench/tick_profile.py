"""Where a daemon tick's time goes: per-phase p50/p99 (µs) over N ticks, in process.

The uris-yaw controller on weights learnt in a short lock-step run, ε 0.3 (so the forward pass
and the random draws both run), fed readings a plant simulation produced beforehand. Each tick
times, one after the other, what the daemon does on it (`sonqld.daemon`): decode the reading,
`Controller.accept`, `.sense`, `.act`, encode and put the command (the reading-to-command
path), encode and put the samples, build, encode and put the telemetry (after the command).
Beside them, parts of `act` timed apart (the forward pass `q_values`, `epsilon_greedy_one`)
and the hand-over the clocked daemon pays before all of it: a reading put on a second Zenoh
session over loopback, its callback on Zenoh's thread, and the wake-up of the thread blocked
for it (`threading.Event`, as `ClockedDriver` waits).

    .venv/bin/python bench/tick_profile.py --ticks 3000 [--fifo] [--json OUT]

Runs against whatever `sonqld` is first on the path: `PYTHONPATH=OTHER_TREE` profiles another
checkout with the same script. Absolute figures move with the machine's load; compare runs
made one after the other, or phases within one run.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from plant_sim.uris.node import UrisPlant
from schemas import PlantTopic, SensorReading, decode, encode, plant_key
from sonqld import bus, episode
from sonqld.appconfig import CONFIG_DIR, load
from sonqld.core import q_values
from sonqld.core.policy import epsilon_greedy_one

PATH = ("decode", "accept", "sense", "act", "encode_cmd", "put_cmd")
AFTER = ("encode_samples", "put_samples", "build_telemetry", "encode_telemetry", "put_telemetry")
APART = ("q_values", "epsilon_greedy_one")


def stats(us: list[float]) -> dict[str, float]:
    a = np.asarray(us)
    return {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99))}


def controller(epsilon: float) -> Any:
    cfg = load(CONFIG_DIR / "uris-yaw.toml")
    run = episode.learn(cfg, UrisPlant(), 0, 60, 1)
    ctl = episode.greedy(cfg, run.layers)
    for dof in ctl.learnt:
        ctl.set_epsilon(dof, epsilon)
    return cfg, run.layers, ctl


def readings(ctl: Any, n: int) -> list[bytes]:
    """`n` encoded readings of a plant the controller drives."""
    plant = UrisPlant()
    reading = plant.reset(0)
    out = []
    for _ in range(n):
        ctl.accept(reading)
        ctl.sense(reading)
        reading = plant.step(ctl.act(0.0).command)
        out.append(encode(reading))
    return out


def sessions() -> tuple[zenoh.Session, zenoh.Session]:
    port = 17000 + os.getpid() % 20000
    a = zenoh.Config()
    a.insert_json5("mode", '"peer"')
    a.insert_json5("scouting/multicast/enabled", "false")
    a.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    b = zenoh.Config()
    b.insert_json5("mode", '"peer"')
    b.insert_json5("scouting/multicast/enabled", "false")
    b.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    b.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
    sa = zenoh.open(a)
    sb = zenoh.open(b)
    time.sleep(0.5)
    return sa, sb


def ticks(ctl: Any, raw: list[bytes], pubs: dict[str, Any], key: str) -> dict[str, list[float]]:
    """Each phase of each tick, µs."""
    times: dict[str, list[float]] = {p: [] for p in (*PATH, *AFTER)}
    clock = time.perf_counter_ns
    for payload in raw:
        t0 = clock()
        reading = decode(key, payload, SensorReading)
        t1 = clock()
        ctl.accept(reading)
        t2 = clock()
        samples = ctl.sense(reading) or {}
        t3 = clock()
        decision = ctl.act(0.0)
        t4 = clock()
        cmd = encode(decision.command)
        t5 = clock()
        pubs["cmd"].put(cmd)
        t6 = clock()
        encoded = [encode(s) for s in samples.values()]
        t7 = clock()
        for e in encoded:
            pubs["samples"].put(e)
        t8 = clock()
        telemetry = decision.telemetry
        t9 = clock()
        encoded = [encode(t) for t in telemetry.values()]
        t10 = clock()
        for e in encoded:
            pubs["telemetry"].put(e)
        t11 = clock()
        marks = (t0, t1, t2, t3, t4, t5, t6, t7, t8, t9, t10, t11)
        for name, a, b in zip(times, marks, marks[1:], strict=False):
            times[name].append((b - a) / 1e3)
    return times


def apart(ctl: Any, n: int) -> dict[str, list[float]]:
    """The forward pass and the ε-greedy draw of the learnt DOF, timed alone."""
    slot = next(iter(ctl.learnt.values()))
    s = slot.config.scale_state(np.asarray(slot.state))
    rng = np.random.default_rng(0)
    times: dict[str, list[float]] = {p: [] for p in APART}
    clock = time.perf_counter_ns
    for _ in range(n):
        t0 = clock()
        q = q_values(slot.layers, s, slot.scaled_actions)
        t1 = clock()
        epsilon_greedy_one(q, 0.3, rng)
        t2 = clock()
        times["q_values"].append((t1 - t0) / 1e3)
        times["epsilon_greedy_one"].append((t2 - t1) / 1e3)
    return times


def handover(sa: zenoh.Session, sb: zenoh.Session, raw: list[bytes], period: float) -> Any:
    """put → callback on Zenoh's thread → the blocked thread awake, µs, one every `period`."""
    key = "tickprofile/handover"
    arrived = threading.Event()
    stamps: list[int] = []

    def callback(sample: zenoh.Sample) -> None:
        stamps.append(time.perf_counter_ns())
        arrived.set()

    sub = sb.declare_subscriber(key, callback)
    pub = sa.declare_publisher(key)
    time.sleep(0.3)
    transport, wake = [], []
    for payload in raw:
        arrived.clear()
        stamps.clear()
        t0 = time.perf_counter_ns()
        pub.put(payload)
        if not arrived.wait(0.05):
            continue
        t2 = time.perf_counter_ns()
        transport.append((stamps[0] - t0) / 1e3)
        wake.append((t2 - stamps[0]) / 1e3)
        time.sleep(period)
    sub.undeclare()
    pub.undeclare()
    return {"put_to_callback": transport, "callback_to_woken": wake}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--epsilon", type=float, default=0.3)
    ap.add_argument("--fifo", action="store_true", help="SCHED_FIFO 20, as the daemon asks")
    ap.add_argument("--handover", type=int, default=1000, help="hand-overs, one per 15 ms")
    ap.add_argument("--profile", type=int, default=0, help="also print cProfile's top N")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.fifo:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
    cfg, layers, ctl = controller(args.epsilon)
    raw = readings(ctl, args.ticks)
    key = plant_key(cfg.robot, PlantTopic.SENSORS)
    sa, sb = sessions()
    pubs: dict[str, Any] = {
        "cmd": bus.detected_publisher(sa, "tickprofile/cmd"),
        "samples": bus.stream_publisher(sa, "tickprofile/samples"),
        "telemetry": sa.declare_publisher("tickprofile/telemetry"),
    }
    subs = [sb.declare_subscriber(f"tickprofile/{k}", lambda s: None) for k in pubs]
    time.sleep(0.3)
    ctl = episode.greedy(cfg, layers)
    for dof in ctl.learnt:
        ctl.set_epsilon(dof, args.epsilon)
    times = ticks(ctl, raw, pubs, key)
    times |= apart(ctl, args.ticks)
    times |= handover(sa, sb, raw[: args.handover], 0.015)
    load1 = os.getloadavg()[0]
    result: dict[str, Any] = {
        "ticks": args.ticks,
        "load_1min": load1,
        "fifo": args.fifo,
        "phases": {k: stats(v) for k, v in times.items() if v},
    }
    per_tick = [sum(times[p][i] for p in PATH) for i in range(args.ticks)]
    after = [sum(times[p][i] for p in AFTER) for i in range(args.ticks)]
    result["reading_to_command_in_process"] = stats(per_tick)
    result["after_command"] = stats(after)
    python = sys.version.split()[0]
    print(f"{args.ticks} ticks, load {load1:.1f}, fifo {args.fifo}, python {python}")
    groups: list[tuple[str, tuple[str, ...]]] = [
        ("reading to command", PATH),
        ("after the command", AFTER),
        ("inside act, apart", APART),
        ("hand-over (Zenoh loopback)", ("put_to_callback", "callback_to_woken")),
    ]
    for title, names in groups:
        print(f"-- {title}")
        for name in names:
            if name in result["phases"]:
                f = result["phases"][name]
                print(f"   {name:20s} p50 {f['p50_us']:8.1f} µs   p99 {f['p99_us']:8.1f} µs")
    for title, name in (("path", "reading_to_command_in_process"), ("after", "after_command")):
        f = result[name]
        print(f"sum {title:5s} per tick   p50 {f['p50_us']:8.1f} µs   p99 {f['p99_us']:8.1f} µs")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    if args.profile:
        ctl = episode.greedy(cfg, layers)
        for dof in ctl.learnt:
            ctl.set_epsilon(dof, args.epsilon)
        readings_ = [decode(key, r, SensorReading) for r in raw]

        def loop() -> None:
            for r in readings_:
                ctl.accept(r)
                ctl.sense(r)
                encode(ctl.act(0.0).command)

        prof = cProfile.Profile()
        prof.runcall(loop)
        pstats.Stats(prof).sort_stats("tottime").print_stats(args.profile)
    for s in subs:
        s.undeclare()
    for p in pubs.values():
        p.undeclare()
    sb.close()
    sa.close()


if __name__ == "__main__":
    main()
