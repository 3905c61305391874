"""`sonqld demo`: plant, learner and daemon as separate processes over Zenoh on loopback.

Two plants: URIS target following (`--plant uris`, the default, with the dashboard) and the
paper's mountain car (`--plant mountain-car`, through the external behaviour).

The demo's own session is the hub: it listens on a free loopback port and every process
connects to it (gossip scouting then links them directly). It starts the learner and the
daemon, waits for their liveliness tokens, starts the plant (so simulated time starts when the
controller is ready), and the `sonqld dashboard` recorder when that subcommand exists. It
follows the telemetry and learner stats, shows progress, stops everything after the requested
simulated time, scores the last weights greedily against the PD reference on the same target
motion (same plant seed), and writes `summary.json`.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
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

EVAL_SAMPLES = 400
EVAL_EPISODES = 10_000
"""Fresh random starts the mountain car's greedy policy is scored on."""
STOP_WAIT_S = 10.0


@dataclass
class Progress:
    """What the demo hears: per DOF the reward curve, and the latest stats and weights."""

    curve: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    executed: dict[str, list[float]] = field(default_factory=dict)
    """Per DOF, the action executed at each tick that had a reward (the curve's ticks)."""
    version: dict[str, int] = field(default_factory=dict)
    stats: dict[str, LearnerStats] = field(default_factory=dict)
    weights: dict[str, Weights] = field(default_factory=dict)
    modes: dict[str, str] = field(default_factory=dict)
    sim_time: float = 0.0
    ticks: int = 0
    """The highest tick any telemetry reported, plus one."""
    alive: set[str] = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_telemetry(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            t = decode(key, sample.payload.to_bytes(), Telemetry)
        except DecodeError:
            return
        dof = parse_stream_key(key)[0].dof
        with self.lock:
            if t.avg_reward_20 is not None:
                self.curve.setdefault(dof, []).append((t.stamp, t.avg_reward_20))
                self.executed.setdefault(dof, []).append(
                    math.nan if t.executed_action is None else t.executed_action
                )
            self.version[dof] = t.weights_version
            self.modes[dof] = t.mode
            self.sim_time = max(self.sim_time, t.stamp)
            self.ticks = max(self.ticks, t.tick + 1)

    def on_stats(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            s = decode(key, sample.payload.to_bytes(), LearnerStats)
        except DecodeError:
            return
        with self.lock:
            self.stats[parse_stream_key(key)[0].dof] = s

    def on_weights(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        try:
            w = decode(key, sample.payload.to_bytes(), Weights)
        except DecodeError:
            return
        with self.lock:
            self.weights[parse_stream_key(key)[0].dof] = w

    def on_alive(self, sample: zenoh.Sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        with self.lock:
            (self.alive.add if sample.kind == zenoh.SampleKind.PUT else self.alive.discard)(role)

    def line(self) -> str:
        with self.lock:
            parts = [f"sim {self.sim_time:6.1f} s"]
            for dof, curve in sorted(self.curve.items()):
                stats = self.stats.get(dof)
                db = stats.db_size if stats else 0
                sweeps = stats.sweeps_per_s if stats else 0.0
                parts.append(
                    f"{dof}: avg20 {curve[-1][1]:+.2f} w v{self.version.get(dof, 0)} "
                    f"db {db} {sweeps:.0f} sweeps/s {self.modes.get(dof, '')}"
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


def run_demo(args: argparse.Namespace) -> int:
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        cfg = demo_config(args, endpoint)
    except ConfigError as exc:
        print(f"sonqld demo: invalid config: {exc}", file=sys.stderr)
        return 2
    config_file = out / "config.json"
    config_file.write_text(cfg.model_dump_json(indent=2))
    progress = Progress()
    sim_end = args.ticks * cfg.sample_time if args.ticks else args.sim_minutes * 60.0
    sonqld = [sys.executable, "-m", "sonqld.cli"]
    hub = zenoh.Config()
    hub.insert_json5("mode", '"peer"')
    hub.insert_json5("scouting/multicast/enabled", "false")
    hub.insert_json5("listen/endpoints", json.dumps([endpoint]))
    with ExitStack() as stack:
        session = zenoh.open(hub)
        stack.callback(session.close)
        robot = cfg.robot
        subs: list[Any] = [
            session.declare_subscriber(
                stream_pattern(StreamTopic.TELEMETRY, robot=robot), progress.on_telemetry
            ),
            session.declare_subscriber(
                stream_pattern(StreamTopic.LEARNER_STATS, robot=robot), progress.on_stats
            ),
            bus.latest_subscriber(
                session, stream_pattern(StreamTopic.WEIGHTS, robot=robot), progress.on_weights
            ),
            session.liveliness().declare_subscriber(
                f"sonql/{robot}/alive/*", progress.on_alive, history=True
            ),
        ]
        stack.callback(lambda: [s.undeclare() for s in subs])
        if not args.no_dashboard and args.plant == "uris" and has_dashboard():
            record = ["--save", str(out / "dashboard.rrd")]
            _spawn(
                stack,
                [*sonqld, "dashboard", "--robot", robot, "--connect", endpoint, *record],
                out / "dashboard.log",
            )
        learner = _spawn(
            stack, [*sonqld, "learn", "--config", str(config_file)], out / "learner.log"
        )
        daemon = _spawn(
            stack,
            [*sonqld, "run", "--config", str(config_file), "--metrics", str(out / "metrics.json")],
            out / "daemon.log",
        )
        _wait(lambda: {"learner", "daemon"} <= progress.alive, 60.0, "learner and daemon")
        plant = _spawn(stack, plant_argv(args, cfg, endpoint), out / "plant.log")
        started = time.monotonic()
        wall_limit = (
            120.0 + (sim_end if args.lock_step is not None else sim_end / args.time_scale) * 3
        )
        last_line = 0.0
        while progress.ticks < args.ticks if args.ticks else progress.sim_time < sim_end:
            for p, name in ((learner, "learner"), (daemon, "daemon"), (plant, "plant")):
                if p.poll() is not None:
                    print(f"\n{name} exited ({p.returncode}): {out}/{name}.log", file=sys.stderr)
                    return 1
            if time.monotonic() - started > wall_limit:
                print(f"\ntimed out after {wall_limit:.0f} s wall", file=sys.stderr)
                return 1
            if time.monotonic() - last_line >= 1.0:
                print("\r" + progress.line(), end="", flush=True)
                last_line = time.monotonic()
            time.sleep(0.05)
        wall = time.monotonic() - started
        print("\r" + progress.line())
        daemon.send_signal(signal.SIGTERM)
        daemon.wait(STOP_WAIT_S)
    summary = summarise(cfg, args, progress, out / "metrics.json", wall)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    for dof, r in summary["evaluation"].items():  # type: ignore[attr-defined]
        if "ratio" in r:
            print(
                f"{dof}: greedy {r['greedy']:+.3f} per sample, PD {r['pd']:+.3f} "
                f"({100 * r['ratio']:.0f} % of PD)"
            )
        else:
            print(
                f"{dof}: greedy mean episode length {r['mean_episode_length']:.2f} "
                f"± {r['standard_error']:.2f} over {r['episodes']:.0f} fresh starts"
            )
    print(f"summary: {out / 'summary.json'}")
    return 0


def summarise(
    cfg: AppConfig, args: argparse.Namespace, progress: Progress, metrics: Path, wall: float
) -> dict[str, object]:
    """The reward curves, the greedy policy's evaluation, real-time data."""
    behaviour = cfg.behaviour()
    learnt = cfg.learnt(behaviour)
    layers: dict[str, Layers] = {}
    for dof in learnt:
        w = progress.weights.get(dof)
        if w is not None:
            layers[dof] = check_weights(w, cfg.sonql(behaviour, dof))
    evaluation: dict[str, dict[str, float]] = {}
    if len(layers) == len(learnt) and args.plant == "mountain-car":
        evaluation = evaluate_mountain_car(cfg.sonql(behaviour, learnt[0]), layers, args.seed)
    elif len(layers) == len(learnt):
        pd = evaluate_pd(UrisConfig(), args.seed, EVAL_SAMPLES)
        greedy = episode.evaluate(cfg, UrisPlant(), args.seed, EVAL_SAMPLES, layers)
        evaluation = {
            d: {"greedy": greedy[d], "pd": pd[d], "ratio": greedy[d] / pd[d]} for d in learnt
        }
    rt = json.loads(metrics.read_text())["summary"] if metrics.exists() else {}
    return {
        "plant": args.plant,
        "dof": args.dof if args.plant == "uris" else learnt[0],
        "seed": args.seed,
        "clock": "lock-step" if args.lock_step is not None else f"time scale {args.time_scale:g}",
        "sweeps_per_sample": args.lock_step,
        "sim_seconds": progress.sim_time,
        "ticks": progress.ticks,
        "wall_seconds": wall,
        "reward_curve": {
            dof: {
                "stamp": [s for s, _ in c],
                "avg20": [a for _, a in c],
                "executed": progress.executed[dof],
            }
            for dof, c in progress.curve.items()
        },
        "evaluation": evaluation,
        "evaluation_samples": EVAL_SAMPLES,
        "learner": {dof: s.model_dump() for dof, s in progress.stats.items()},
        "weights_version": {dof: w.version for dof, w in progress.weights.items()},
        "realtime": rt,
    }


def plant_argv(args: argparse.Namespace, cfg: AppConfig, endpoint: str) -> list[str]:
    """The plant's command line: the demo's plant, clock and seed, connected to the hub."""
    argv = [sys.executable, "-m", "plant_sim.cli", args.plant, "--robot", cfg.robot]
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
