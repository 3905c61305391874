"""`sonqld demo`: plant, learner and daemon as separate processes over Zenoh on loopback.

Two plants: URIS target following (`--plant uris`, the default, with the dashboard) and the
paper's mountain car (`--plant mountain-car`, through the external behaviour). `--robots N`
runs a URIS fleet: N daemons (one per robot, as on robots), one learner for all, one plant
process with each robot in its own tank and its own seed; `--shared` pools their experience
(`learner.pool = "fleet"`).

The demo's own session is the hub: it listens on a free loopback port and every process
connects to it (gossip scouting then links them directly). It starts the learner and the
daemon, waits for their liveliness tokens, starts the plant (so simulated time starts when the
controller is ready), and the `sonqld dashboard` recorder when that subcommand exists. It
follows the telemetry and learner stats, shows progress, stops everything after the requested
number of ticks, scores the weights trained on each robot's last sample greedily against the
PD reference on the same target motion (same plant seed), and writes `summary.json`. In
lock-step two runs of a seed write the same summary, but for its `run` (the machine's share).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from plant_sim.uris.config import UrisConfig
from plant_sim.uris.node import UrisPlant
from plant_sim.uris.pd import evaluate as evaluate_pd
from schemas import (
    DecodeError,
    LearnerStats,
    LearningSample,
    StreamTopic,
    Telemetry,
    Weights,
    decode,
    parse_stream_key,
    stream_pattern,
)
from sonqld import bus, episode
from sonqld.appconfig import CONFIG_DIR, AppConfig, ConfigError, ZenohConfig, load
from sonqld.control import check_weights
from sonqld.core import Layers, SONQLConfig
from sonqld.daemon import percentiles, realtime_permitted
from sonqld.fleet import learner_config, robot_config, robot_names, robot_seed

EVAL_SAMPLES = 400
EVAL_EPISODES = 10_000
"""Fresh random starts the mountain car's greedy policy is scored on."""
STOP_WAIT_S = 10.0
CHECKOUT = Path(__file__).resolve().parents[1]
"""The tree this sonqld is imported from. A benchmark that starts `sonqld demo` starts it here:
`python -m` puts the working directory first on the path, before PYTHONPATH, so a run with
PYTHONPATH set to another tree would otherwise start this directory's processes."""
PLANT_METRICS = "plant-metrics.json"
"""The plant's round trips, reading put to command in (`plant_sim.round_trip`)."""
FINAL_WEIGHTS_S = 10.0
"""Wall s to wait, after the last tick, for the weights trained on its sample."""


@dataclass
class Progress:
    """What the demo hears, per (robot, DOF): the reward curve up to the run's last tick, the
    weights, the latest stats; per robot the last tick's sim time."""

    last_tick: int
    """The run's last tick (0-based): the curve stops there, the evaluated weights are the
    first trained on its sample."""
    curve: dict[tuple[str, str], list[tuple[float, float, float]]] = field(default_factory=dict)
    """(stamp, 20-sample average reward, executed action) of each tick that had a reward."""
    version: dict[tuple[str, str], int] = field(default_factory=dict)
    stats: dict[tuple[str, str], LearnerStats] = field(default_factory=dict)
    weights: dict[tuple[str, str], list[Weights]] = field(default_factory=dict)
    """Every publication heard, oldest first: `final` picks the one to evaluate."""
    sampled: dict[tuple[str, str], list[float]] = field(default_factory=dict)
    """The stamps of the samples the daemons sent, in order."""
    modes: dict[tuple[str, str], str] = field(default_factory=dict)
    ticks: dict[str, int] = field(default_factory=dict)
    """Per robot, the highest tick its telemetry reported, plus one."""
    end_stamp: dict[str, float] = field(default_factory=dict)
    """Per robot, the sim time of its last tick, once reached."""
    alive: set[tuple[str, str]] = field(default_factory=set)
    """(robot, role) of the liveliness tokens up."""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_telemetry(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            t = decode(key, sample.payload.to_bytes(), Telemetry)
        except DecodeError:
            return
        sid = parse_stream_key(key)[0]
        if t.tick > self.last_tick:
            return  # the daemons run on a little after the end: not part of the run
        with self.lock:
            if t.avg_reward_20 is not None:
                executed = math.nan if t.executed_action is None else t.executed_action
                self.curve.setdefault((sid.robot, sid.dof), []).append(
                    (t.stamp, t.avg_reward_20, executed)
                )
            self.version[sid.robot, sid.dof] = t.weights_version
            self.modes[sid.robot, sid.dof] = t.mode
            self.ticks[sid.robot] = max(self.ticks.get(sid.robot, 0), t.tick + 1)
            if t.tick == self.last_tick:
                self.end_stamp[sid.robot] = t.stamp

    def on_stats(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            s = decode(key, sample.payload.to_bytes(), LearnerStats)
        except DecodeError:
            return
        sid = parse_stream_key(key)[0]
        with self.lock:
            self.stats[sid.robot, sid.dof] = s

    def on_weights(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            w = decode(key, sample.payload.to_bytes(), Weights)
        except DecodeError:
            return
        sid = parse_stream_key(key)[0]
        with self.lock:
            self.weights.setdefault((sid.robot, sid.dof), []).append(w)

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            s = decode(key, sample.payload.to_bytes(), LearningSample)
        except DecodeError:
            return
        sid = parse_stream_key(key)[0]
        with self.lock:
            self.sampled.setdefault((sid.robot, sid.dof), []).append(s.stamp)

    def on_alive(self, sample: zenoh.Sample) -> None:
        _, robot, _, role = str(sample.key_expr).split("/")
        with self.lock:
            up = sample.kind == zenoh.SampleKind.PUT
            (self.alive.add if up else self.alive.discard)((robot, role))

    def done(self, robots: list[str]) -> bool:
        with self.lock:
            return all(r in self.end_stamp for r in robots)

    def final(self, robot: str, dof: str) -> Weights | None:
        """The first weights trained on the DOF's last sample up to the robot's last tick
        (stamped with its time or later), else None: what the run learnt, the same in every
        lock-step run of a seed."""
        with self.lock:
            end = self.end_stamp.get(robot)
            heard = self.weights.get((robot, dof), [])
            sent = [t for t in self.sampled.get((robot, dof), []) if end is not None and t <= end]
        if not sent:
            return None
        return next((w for w in heard if w.stamp >= sent[-1]), None)

    def line(self) -> str:
        with self.lock:
            sim = max(self.end_stamp.values(), default=0.0) or max(
                (c[-1][0] for c in self.curve.values()), default=0.0
            )
            parts = [f"sim {sim:6.1f} s"]
            single = len(self.ticks) <= 1
            for (robot, dof), curve in sorted(self.curve.items()):
                name = dof if single else f"{robot} {dof}"
                if not single:
                    parts.append(f"{name} {curve[-1][1]:+.2f}")
                    continue
                stats = self.stats.get((robot, dof))
                db = stats.db_size if stats else 0
                sweeps = stats.sweeps_per_s if stats else 0.0
                parts.append(
                    f"{name}: avg20 {curve[-1][1]:+.2f} w v{self.version.get((robot, dof), 0)} "
                    f"db {db} {sweeps:.0f} sweeps/s {self.modes.get((robot, dof), '')}"
                )
            return " | ".join(parts)


def demo_config(args: argparse.Namespace, endpoint: str) -> AppConfig:
    """The config every process of the demo runs: the file's, with the demo's clock and seed.

    In scaled time the learner's `publish_period` (wall seconds) shrinks by the time scale,
    as the tick period does, so the weights lag the samples by the share of a tick they would
    on the robot (at 5×, 0.1 s unscaled would be 1.7 ticks instead of a third of one).
    """
    default = "mountain-car" if args.plant == "mountain-car" else f"uris-{args.dof}"
    path = args.config or CONFIG_DIR / f"{default}.toml"
    lock_step = args.lock_step is not None
    learner: dict[str, object] = {"seed": args.seed}
    if lock_step:  # the daemon waits for every sample's weights; else the config's own mode
        learner |= {"sweeps_per_sample": args.lock_step, "publish_period": 0.0}
    if args.shared:
        learner["pool"] = "fleet"
    overrides: dict[str, object] = {
        "daemon": {
            "seed": args.seed,
            "lock_step": lock_step,
            "time_scale": 1.0 if lock_step else args.time_scale,
        },
        "learner": learner,
        "zenoh": ZenohConfig(connect=(endpoint,)).model_dump(),
    }
    cfg = load(path, overrides)
    if lock_step:
        return cfg
    period = cfg.learner.publish_period / args.time_scale
    return cfg.model_copy(
        update={"learner": cfg.learner.model_copy(update={"publish_period": period})}
    )


def _spawn(stack: ExitStack, argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    """Start a child with its output in `log`; on exit SIGTERM it, then SIGKILL if it lingers."""
    out = stack.enter_context(log.open("wb"))
    proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)

    def stop() -> None:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(STOP_WAIT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    stack.callback(stop)
    return proc


def _wait(condition: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():  # type: ignore[operator]
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _named(out: Path, stem: str, robot: str, robots: list[str], suffix: str) -> Path:
    """`stem.suffix` for a single robot, `stem-ROBOT.suffix` in a fleet."""
    return out / (f"{stem}{suffix}" if len(robots) == 1 else f"{stem}-{robot}{suffix}")


def machine_cpus() -> list[int]:
    """The CPUs this process may run on, which the processes it starts inherit."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def run_demo(args: argparse.Namespace) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    if args.robots > 1 and args.plant != "uris":
        print("sonqld demo: --robots needs --plant uris", file=sys.stderr)
        return 2
    try:
        cfg = demo_config(args, endpoint)
    except ConfigError as exc:
        print(f"sonqld demo: invalid config: {exc}", file=sys.stderr)
        return 2
    robots = robot_names(cfg.robot, args.robots)
    fleet = len(robots) > 1 and realtime_permitted(cfg.daemon.realtime)
    shared = machine_cpus() if fleet else []  # "one" does nothing without real time
    configs = {r: robot_config(cfg, r, i, shared) for i, r in enumerate(robots)}
    files = {r: _named(out, "config", r, robots, ".json") for r in robots}
    for r, c in configs.items():
        files[r].write_text(c.model_dump_json(indent=2))
    learner_file = files[robots[0]] if len(robots) == 1 else out / "learner.json"
    learner_file.write_text(learner_config(cfg, robots).model_dump_json(indent=2))
    ticks = args.ticks or round(args.sim_minutes * 60.0 / cfg.sample_time)
    progress = Progress(last_tick=ticks - 1)
    sonqld = [sys.executable, "-m", "sonqld.cli"]
    hub = zenoh.Config()
    hub.insert_json5("mode", '"peer"')
    hub.insert_json5("scouting/multicast/enabled", "false")
    hub.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with ExitStack() as stack:
        session = zenoh.open(hub)
        stack.callback(session.close)
        b = cfg.behavior
        subs: list[Any] = [
            session.declare_subscriber(
                stream_pattern(StreamTopic.TELEMETRY, behavior=b), progress.on_telemetry
            ),
            session.declare_subscriber(
                stream_pattern(StreamTopic.LEARNER_STATS, behavior=b), progress.on_stats
            ),
            session.declare_subscriber(
                stream_pattern(StreamTopic.SAMPLES, behavior=b), progress.on_sample
            ),
            bus.latest_subscriber(
                session, stream_pattern(StreamTopic.WEIGHTS, behavior=b), progress.on_weights
            ),
            session.liveliness().declare_subscriber(
                "sonql/*/alive/*", progress.on_alive, history=True
            ),
        ]
        stack.callback(lambda: [s.undeclare() for s in subs])
        watched = args.dashboard_robot or robots[0]
        if not args.no_dashboard and args.plant == "uris" and has_dashboard():
            if watched not in robots:
                print(f"sonqld demo: --dashboard-robot {watched}: not one of {robots}")
                return 2
            record = ["--save", str(out / "dashboard.rrd")]
            _spawn(
                stack,
                [*sonqld, "dashboard", "--robot", watched, "--connect", endpoint, *record],
                out / "dashboard.log",
            )
        learner = _spawn(
            stack, [*sonqld, "learn", "--config", str(learner_file)], out / "learner.log"
        )
        daemons = {}
        for r in robots:
            metrics = str(_named(out, "metrics", r, robots, ".json"))
            argv = [*sonqld, "run", "--config", str(files[r]), "--metrics", metrics]
            daemons[r] = _spawn(stack, argv, _named(out, "daemon", r, robots, ".log"))
        needed = {(robots[0], "learner")} | {(r, "daemon") for r in robots}
        _wait(lambda: needed <= progress.alive, 60.0 * len(robots), "learner and daemons")
        plant_metrics = out / PLANT_METRICS
        plant_metrics.unlink(missing_ok=True)  # a reused --out: never report an old run's
        plant = _spawn(
            stack,
            [*plant_argv(args, cfg, robots, endpoint), "--metrics", str(plant_metrics)],
            out / "plant.log",
        )
        started = time.monotonic()
        sim_end = ticks * cfg.sample_time
        wall = sim_end if args.lock_step is not None else sim_end / args.time_scale
        wall_limit = (120.0 + wall * 3) * max(1.0, len(robots) / 2)
        last_line = 0.0
        children = {"learner": learner, "plant": plant} | {
            f"daemon {r}": d for r, d in daemons.items()
        }
        while not progress.done(robots):
            for name, p in children.items():
                if p.poll() is not None:
                    log = name.replace(" ", "-") if len(robots) > 1 else name.split()[0]
                    print(f"\n{name} exited ({p.returncode}): {out}/{log}.log", file=sys.stderr)
                    return 1
            if time.monotonic() - started > wall_limit:
                print(f"\ntimed out after {wall_limit:.0f} s wall", file=sys.stderr)
                return 1
            if time.monotonic() - last_line >= 1.0:
                print("\r" + progress.line(), end="", flush=True)
                last_line = time.monotonic()
            time.sleep(0.05)
        elapsed = time.monotonic() - started
        print("\r" + progress.line())
        for d in daemons.values():
            d.send_signal(signal.SIGTERM)
        learnt = [(r, dof) for r in robots for dof in cfg.learnt(cfg.behaviour())]
        try:  # the learner may still be training on the last samples (scaled time)
            _wait(lambda: all(progress.final(*k) for k in learnt), FINAL_WEIGHTS_S, "")
        except TimeoutError:
            missing = [f"{r}/{dof}" for r, dof in learnt if progress.final(r, dof) is None]
            print(f"no weights trained on the last sample of {missing}", file=sys.stderr)
        for d in daemons.values():
            d.wait(STOP_WAIT_S)
        plant.send_signal(signal.SIGTERM)  # it writes its round trips as it stops
        with contextlib.suppress(subprocess.TimeoutExpired):  # then killed on the way out
            plant.wait(STOP_WAIT_S)
    summary = summarise(cfg, args, robots, progress, out, elapsed)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    for robot, r in summary["robots"].items():  # type: ignore[attr-defined]
        for dof, e in r["evaluation"].items():
            name = dof if len(robots) == 1 else f"{robot} {dof}"
            if "ratio" in e:
                print(
                    f"{name}: greedy {e['greedy']:+.3f} per sample, PD {e['pd']:+.3f} "
                    f"({100 * e['ratio']:.0f} % of PD)"
                )
            else:
                print(
                    f"{name}: greedy mean episode length {e['mean_episode_length']:.2f} "
                    f"± {e['standard_error']:.2f} over {e['episodes']:.0f} fresh starts"
                )
    print(f"summary: {out / 'summary.json'}")
    return 0


def summarise(
    cfg: AppConfig,
    args: argparse.Namespace,
    robots: list[str],
    progress: Progress,
    out: Path,
    wall: float,
) -> dict[str, object]:
    """Per robot the reward curves and the greedy evaluation of the weights trained on its
    last sample; under `run`, what depends on the machine (wall time, real-time figures,
    learner speed): in lock-step everything else is the same in every run of a seed."""
    behaviour = cfg.behaviour()
    learnt = cfg.learnt(behaviour)
    per_robot: dict[str, object] = {}
    for i, robot in enumerate(robots):
        seed = robot_seed(args.seed, i)
        final = {dof: w for dof in learnt if (w := progress.final(robot, dof)) is not None}
        layers = {dof: check_weights(w, cfg.sonql(behaviour, dof)) for dof, w in final.items()}
        evaluation: dict[str, dict[str, float]] = {}
        if len(layers) == len(learnt) and args.plant == "mountain-car":
            evaluation = evaluate_mountain_car(cfg.sonql(behaviour, learnt[0]), layers, seed)
        elif len(layers) == len(learnt):
            pd = evaluate_pd(UrisConfig(), seed, EVAL_SAMPLES)
            greedy = episode.evaluate(cfg, UrisPlant(), seed, EVAL_SAMPLES, layers)
            evaluation = {
                d: {"greedy": greedy[d], "pd": pd[d], "ratio": greedy[d] / pd[d]} for d in learnt
            }
        curves = {dof: c for (r, dof), c in progress.curve.items() if r == robot}
        per_robot[robot] = {
            "seed": seed,
            "reward_curve": {
                dof: {
                    "stamp": [s for s, _, _ in c],
                    "avg20": [a for _, a, _ in c],
                    "executed": [e for _, _, e in c],
                }
                for dof, c in curves.items()
            },
            "evaluation": evaluation,
            "weights_version": {dof: w.version for dof, w in final.items()},
            "samples_seen": {dof: w.samples_seen for dof, w in final.items()},
            "db_size": {dof: w.db_size for dof, w in final.items()},
        }
    realtime = {}
    plant = out / PLANT_METRICS
    trips = json.loads(plant.read_text())["round_trip"] if plant.exists() else {}
    for robot in robots:
        metrics = _named(out, "metrics", robot, robots, ".json")
        realtime[robot] = json.loads(metrics.read_text())["summary"] if metrics.exists() else {}
        if robot in trips:
            realtime[robot]["plant_round_trip"] = percentiles(trips[robot])
    return {
        "plant": args.plant,
        "dof": args.dof if args.plant == "uris" else learnt[0],
        "seed": args.seed,
        "clock": "lock-step" if args.lock_step is not None else f"time scale {args.time_scale:g}",
        "sweeps_per_sample": args.lock_step,
        "pool": cfg.learner.pool,
        "ticks": progress.last_tick + 1,
        "sim_seconds": max(progress.end_stamp.values(), default=0.0),
        "evaluation_samples": EVAL_SAMPLES,
        "robots": per_robot,
        "run": {
            "wall_seconds": wall,
            "realtime": realtime,
            "learner": {
                f"{r}/{dof}": s.model_dump() for (r, dof), s in sorted(progress.stats.items())
            },
        },
    }


def plant_argv(
    args: argparse.Namespace, cfg: AppConfig, robots: list[str], endpoint: str
) -> list[str]:
    """The plant's command line: the demo's plant, robots, clock and seed, connected to the
    hub (a fleet in one process, each robot in its own tank)."""
    argv = [sys.executable, "-m", "plant_sim.cli", args.plant]
    for robot in robots:
        argv += ["--robot", robot]
    if args.plant == "mountain-car":
        argv += ["--behavior", cfg.behavior]
    argv += ["--connect", endpoint, "--seed", str(args.seed)]
    if args.lock_step is not None:
        return [*argv, "--lock-step"]
    argv += ["--time-scale", str(args.time_scale)]
    rt = cfg.daemon.realtime
    if rt.policy != "other":
        # The plant's own clock (URIS: the camera's frames): readings on time, as hardware.
        argv += ["--realtime-priority", str(rt.priority), "--spin", str(rt.spin)]
    return argv


def evaluate_mountain_car(
    config: SONQLConfig, layers: dict[str, Layers], seed: int
) -> dict[str, dict[str, float]]:
    """The greedy policy's mean episode length over EVAL_EPISODES fresh random starts."""
    from plant_sim import mountain_car as mc
    from sonqld_bench.evaluation import greedy_lengths

    ((dof, net),) = layers.items()
    p, v = mc.random_starts(np.random.default_rng([seed, 2]), EVAL_EPISODES)
    lengths = greedy_lengths([(w[None], b[None]) for w, b in net], config, p[None], v[None])[0]
    return {
        dof: {
            "mean_episode_length": float(lengths.mean()),
            "standard_error": float(lengths.std(ddof=1) / math.sqrt(lengths.size)),
            "episodes": float(lengths.size),
        }
    }


def has_dashboard() -> bool:
    """Whether this installation has the `sonqld dashboard` bridge (and Rerun)."""
    return all(importlib.util.find_spec(m) is not None for m in ("sonqld.dashboard", "rerun"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
