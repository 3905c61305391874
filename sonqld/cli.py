"""The `sonqld` command line: one entry point for the daemon, learner, demo and benchmarks."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import NoReturn

from sonqld import admin
from sonqld.appconfig import AppConfig, ConfigError, load
from sonqld.dashboard import cli as dashboard_cli


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sonqld", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    bench = commands.add_parser("bench", help="benchmarks of the SONQL core")
    benches = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    mc = benches.add_parser(
        "mountain-car", help="the paper's mountain-car table and Fig. 4/5, reproduced"
    )
    mc.add_argument("--trials", type=positive_int, default=100, help="independent trials")
    mc.add_argument(
        "--quick", action="store_true", help="10 trials × 12,000 iterations, no ablation (< 2 min)"
    )
    mc.add_argument("--seed", type=int, default=0)
    mc.add_argument(
        "--update", choices=["batch", "sequential"], default="batch", help="SONQL update mode"
    )
    mc.add_argument("--out", type=Path, required=True, help="directory for results.json")

    dashboard_cli.add_parser(commands)

    run = commands.add_parser("run", help="the real-time control daemon")
    run.add_argument("--config", type=Path, required=True, help="AppConfig .toml or .json")
    run.add_argument("--metrics", type=Path, help="write per-tick real-time figures here at exit")
    _log_level(run)

    learn = commands.add_parser("learn", help="the learner: database, network, weights")
    learn.add_argument("--config", type=Path, required=True, help="AppConfig .toml or .json")
    _log_level(learn)

    admin.add_parser(commands)

    router = commands.add_parser("router", help="a Zenoh router for several machines")
    router.add_argument("--config", help="Zenoh json5 file (deploy/zenoh/router*.json5)")
    router.add_argument(
        "--listen", action="append", metavar="ENDPOINT", help="default tcp/127.0.0.1:7447"
    )
    _log_level(router)

    _demo_arguments(commands.add_parser("demo", help="plant, learner and daemon over Zenoh"))
    return parser


def _log_level(p: argparse.ArgumentParser) -> None:
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ... (default INFO)")


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--plant", choices=["uris", "mountain-car"], default="uris", help="the simulated plant"
    )
    p.add_argument("--dof", choices=["yaw", "x", "both"], default="yaw", help="URIS: what to learn")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--time-scale", type=float, default=5.0, metavar="K", help="default 5")
    clock.add_argument(
        "--lock-step",
        type=int,
        metavar="SWEEPS",
        help="deterministic: the plant waits for each command, the learner does SWEEPS "
        "sweeps per sample and the daemon acts on the weights trained on its sample",
    )
    p.add_argument("--sim-minutes", type=float, default=2.0, help="simulated minutes (2)")
    p.add_argument("--ticks", type=positive_int, help="stop after this many ticks instead")
    p.add_argument("--seed", type=int, default=0, help="plant, daemon and learner seed")
    p.add_argument(
        "--config",
        type=Path,
        help="AppConfig (default deploy/config/uris-DOF.toml or mountain-car.toml)",
    )
    p.add_argument(
        "--robots", type=positive_int, default=1, help="URIS: a fleet of N robots (default 1)"
    )
    p.add_argument(
        "--shared",
        action="store_true",
        help="the robots pool their experience: one database and network per DOF",
    )
    p.add_argument("--no-dashboard", action="store_true", help="do not record the dashboard")
    p.add_argument(
        "--dashboard-robot", metavar="NAME", help="the robot the dashboard records (the first)"
    )
    p.add_argument("--out", type=Path, required=True, help="directory for summary.json and logs")


def _load(path: Path, log_level: str, daemon: bool = False) -> AppConfig:
    """The config, or exit 2 naming the bad field; the daemon's also has its behaviour checked
    (installed, its settings and DOFs valid): refused here, before anything says READY."""
    logging.basicConfig(
        level=log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    try:
        cfg = load(path)
        if daemon:
            cfg.behaviour()
        return cfg
    except ConfigError as exc:
        print(f"sonqld: invalid config: {exc}", file=sys.stderr)
        raise SystemExit(2) from exc


def exit_now(rc: int) -> NoReturn:
    """End a service that has shut down cleanly, without the interpreter's teardown.

    By then the final checkpoint is fsynced and the Zenoh session closed; what is left is
    freeing every module's objects (torch, numba, numpy, zenoh), 0.6 s to 1 s on an idle core
    and seconds under load, which would break the one-second stop on SIGTERM.
    """
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "dashboard":
        return dashboard_cli.run(args)
    if args.command == "status":
        return admin.status(args)
    if args.command == "run":
        import asyncio

        from sonqld.daemon import serve

        cfg = _load(args.config, args.log_level, daemon=True)
        exit_now(asyncio.run(serve(cfg, args.metrics, lambda: load(args.config))))
    if args.command == "learn":
        from sonqld.learner import check_config
        from sonqld.learner import serve as learn

        cfg = _load(args.config, args.log_level)
        problem = check_config(cfg)
        if problem:
            print(f"sonqld: invalid config: {problem}", file=sys.stderr)
            return 2
        exit_now(learn(cfg, lambda: load(args.config)))
    if args.command == "router":
        import zenoh

        from sonqld import router

        logging.basicConfig(
            level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
        )
        try:
            conf = router.router_config(args.config, args.listen)
        except (zenoh.ZError, OSError, ValueError) as exc:
            print(f"sonqld: invalid router config: {exc}", file=sys.stderr)
            return 2
        try:
            exit_now(router.serve(conf))
        except zenoh.ZError as exc:
            print(f"sonqld router: {exc}", file=sys.stderr)
            return 1
    if args.command == "demo":
        from sonqld.demo import run_demo

        return run_demo(args)
    if args.command == "bench":
        from sonqld_bench import forkserver

        forkserver.start()  # the workers' server loads torch while this process imports
        from sonqld_bench.run import run_mountain_car, table

        trials = min(args.trials, 10) if args.quick else args.trials
        results = run_mountain_car(
            args.out, trials=trials, quick=args.quick, seed=args.seed, update=args.update
        )
        print(table(results))
        print(f"results: {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
