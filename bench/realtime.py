"""Real-time figures of the daemon under load: ≥ 10,000 ticks at 20× time scale.

Runs `sonqld demo` (plant, free-running learner saturating a core, daemon at SCHED_FIFO where
allowed) while a CPU hog spins on every other core, then prints the daemon's tick lateness,
reading-to-command latency, the plant's round trip (a reading's put to the command answering it,
on the plant's clock: both hops over Zenoh and the daemon's hand-over included), weights
publish-to-use delay (p50/p99/max) and the learner's sweeps/s, and writes them to
OUT/realtime.json.

Beside it, the machine's own floor: a probe process at a SCHED_FIFO priority above the
daemon's that only sleeps to each period's deadline and records how late it wakes, and the
share of CPU time the hypervisor stole (/proc/stat). A daemon can be no more punctual than
that probe; on a shared VM the probe's p99 is often above the targets by itself. Both clocks
are `time.monotonic()`, so the late ticks that overlap a late wake-up of the probe (a stall of
the machine, not of the daemon) are counted apart (`late_ticks`).

`--reserve-core N` gives the daemon a core of its own, as a real-time deployment would
(`isolcpus`, a cpuset, systemd's `CPUAffinity=`): the daemon and the probe on core N
(`daemon.realtime.cpus`), the hog, the plant and the learner on the others. The load is the
same; only where it runs changes.

    .venv/bin/python bench/realtime.py --ticks 10000 --out bench-out/realtime [--reserve-core 1]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import subprocess
import sys
import time
from multiprocessing.synchronize import Event
from pathlib import Path

from sonqld.appconfig import CONFIG_DIR, load
from sonqld.daemon import percentiles
from sonqld.demo import CHECKOUT

PERIOD_S = 0.3
PROBE_PRIORITY = 50
"""Above the daemon's and the plant's SCHED_FIFO priority (20 by default): nothing of ours
delays the probe, so its lateness is the kernel's and the hypervisor's."""


def hog() -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def idler(cpus: set[int]) -> subprocess.Popen[bytes]:
    """A spinner at SCHED_IDLE on `cpus`: any other thread takes the core from it at once, and
    the core never halts (on a VM a halted vCPU's wake-up costs a trip through the host)."""
    spin = f"import os; os.sched_setaffinity(0, {sorted(cpus)})\n"
    spin += "os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))\nwhile True: pass"
    return subprocess.Popen([sys.executable, "-c", spin])


def wake_probe(period: float, stop: Event, out: Path, cpus: set[int] | None) -> None:
    """Sleep to each deadline until `stop`; write each wake-up's [deadline, lateness] (s) to
    `out` (deadlines on `time.monotonic()`, the clock of the daemon's `tick_start`)."""
    if cpus is not None:
        os.sched_setaffinity(0, cpus)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PROBE_PRIORITY))
    except (AttributeError, PermissionError) as exc:
        print(f"wake probe at normal priority: {exc}", file=sys.stderr)
    wakes = []
    deadline = time.monotonic() + period
    while not stop.is_set():
        time.sleep(max(0.0, deadline - time.monotonic()))
        wakes.append((deadline, time.monotonic() - deadline))
        deadline += period
    out.write_text(json.dumps(wakes))


def late_ticks(
    metrics: dict[str, list[float]], wakes: list[list[float]], over: float
) -> dict[str, float]:
    """The daemon's ticks later than `over` s, and how many of them overlap a wake-up of the
    probe more than 1 ms late: a stall of the machine that both processes saw."""
    stalls = [(d, d + late) for d, late in wakes if late > 1e-3]
    ticks = zip(metrics["tick_start"], metrics["lateness"], strict=True)
    late = [(start - lag, start) for start, lag in ticks if lag > over]
    shared = sum(any(a <= d and b >= c for c, d in stalls) for a, b in late)
    return {"over_ms": over * 1e3, "ticks": len(late), "beside_a_probe_stall": shared}


def cpu_times() -> list[int]:
    """The aggregate `cpu` line of /proc/stat (user … steal …), or [] off Linux."""
    try:
        return [int(f) for f in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    except OSError:
        return []


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=10_000)
    ap.add_argument("--time-scale", type=float, default=20.0)
    ap.add_argument("--hogs", type=int, default=max(1, (os.cpu_count() or 2) - 1))
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument(
        "--override",
        type=json.loads,
        default={},
        help="JSON merged over the config's top-level tables as `sonqld.appconfig.load` merges "
        '(a nested table replaces the file\'s), e.g. \'{"daemon": {"stale_after": 3}}\'',
    )
    ap.add_argument(
        "--reserve-core",
        type=int,
        help="the daemon (and the probe) alone on this core, everything else on the others",
    )
    ap.add_argument(
        "--keep-awake",
        action="store_true",
        help="with --reserve-core: a SCHED_IDLE spinner keeps that core from halting",
    )
    args = ap.parse_args()
    if args.keep_awake and args.reserve_core is None:
        raise SystemExit("--keep-awake needs --reserve-core")
    everything = os.sched_getaffinity(0)
    reserved = None if args.reserve_core is None else {args.reserve_core}
    if reserved is not None and not (reserved < everything):
        raise SystemExit(
            f"--reserve-core {args.reserve_core}: not one of CPUs {everything} "
            "with another left for the rest"
        )
    minutes = args.ticks * PERIOD_S / 60.0
    period_ms = PERIOD_S / args.time_scale * 1e3
    args.out.mkdir(parents=True, exist_ok=True)
    probe_file = args.out / "wake_probe.json"
    stop = multiprocessing.Event()
    probe = multiprocessing.Process(
        target=wake_probe, args=(period_ms / 1e3, stop, probe_file, reserved)
    )
    if reserved is not None:  # the hogs, the plant and the learner inherit it
        os.sched_setaffinity(0, everything - reserved)
    hogs = [hog() for _ in range(args.hogs)]
    if args.keep_awake and reserved is not None:
        hogs.append(idler(reserved))
    before = cpu_times()
    try:
        config = args.out / "bench-config.json"  # the learner free-running, saturating a core
        if not isinstance(args.override, dict):
            raise SystemExit(f"--override: a JSON object, got {args.override!r}")
        learner = {"sweeps_per_sample": None} | args.override.get("learner", {})
        overrides = args.override | {"learner": learner}
        free = load(CONFIG_DIR / "uris-yaw.toml", overrides)
        if reserved is not None:
            realtime = free.daemon.realtime.model_copy(update={"cpus": sorted(reserved)})
            daemon = free.daemon.model_copy(update={"realtime": realtime})
            free = free.model_copy(update={"daemon": daemon})
        config.write_text(free.model_dump_json())
        argv = [sys.executable, "-m", "sonqld.cli", "demo", "--dof", "yaw", "--no-dashboard"]
        argv += ["--config", str(config.resolve())]
        argv += ["--time-scale", str(args.time_scale), "--sim-minutes", f"{minutes:.4f}"]
        demo = subprocess.Popen([*argv, "--out", str(args.out.resolve())], cwd=CHECKOUT)
        probe.start()
        if demo.wait() != 0:
            raise SystemExit(f"sonqld demo failed ({demo.returncode}): see {args.out}")
    finally:
        stop.set()
        probe.join(timeout=5.0)
        for h in hogs:
            h.kill()
            h.wait()
    spent = [b - a for a, b in zip(before, cpu_times(), strict=False)]
    summary = json.loads((args.out / "summary.json").read_text())
    (rt,) = summary["run"]["realtime"].values()
    metrics = json.loads((args.out / "metrics.json").read_text())
    wakes = json.loads(probe_file.read_text())
    result = {
        "ticks": rt["tick_lateness"]["n"],
        "override": args.override,
        "time_scale": args.time_scale,
        "period_ms": period_ms,
        "hogs": args.hogs,
        "reserved_core": args.reserve_core,
        "keep_awake": args.keep_awake,
        "realtime": rt,
        "learner_sweeps_per_s": {
            k: s["sweeps_per_s"] for k, s in summary["run"]["learner"].items()
        },
        "wall_seconds": summary["run"]["wall_seconds"],
        "wake_probe": percentiles([late for _, late in wakes]),
        "late_ticks": [late_ticks(metrics, wakes, over) for over in (1e-3, period_ms / 2e3)],
        "steal_percent": 100.0 * spent[7] / sum(spent) if len(spent) > 7 else None,
    }
    (args.out / "realtime.json").write_text(json.dumps(result, indent=2))
    print(
        f"{result['ticks']} ticks, period {period_ms:.1f} ms, {args.hogs} hog(s), {rt['realtime']}"
    )
    names = ("tick_lateness", "reading_to_command", "plant_round_trip", "weights_publish_to_use")
    rows = {name: rt[name] for name in names if name in rt}
    rows["wake probe (the floor)"] = result["wake_probe"]
    for name, f in rows.items():
        cells = "  ".join(f"{p} {f.get(p + '_ms', math.nan):.3f} ms" for p in ("p50", "p99", "max"))
        print(f"{name:24s} {cells}")
    for late in result["late_ticks"]:
        print(
            f"ticks later than {late['over_ms']:.1f} ms: {late['ticks']}, of which "
            f"{late['beside_a_probe_stall']} while the probe too woke > 1 ms late"
        )
    if result["steal_percent"] is not None:
        print(f"steal: {result['steal_percent']:.1f} % of the CPU time during the run")
    print(f"learner sweeps/s (last stats): {result['learner_sweeps_per_s']}")


if __name__ == "__main__":
    main()
