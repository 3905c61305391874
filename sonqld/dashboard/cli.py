"""`sonqld dashboard`: the bridge's command line, kept free of heavy imports until it runs."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
"""Where the URIS plant node listens by default; gossip then finds the daemon and learner."""


def add_parser(commands: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register `dashboard` on the `sonqld` command line."""
    p = commands.add_parser(
        "dashboard",
        help="live Rerun dashboard of one robot, bridged from Zenoh",
        description="Subscribe to ROBOT's telemetry, learner stats, weights, sensors and ground "
        "truth over Zenoh and log them to Rerun. Servers bind --bind (127.0.0.1); Rerun's usage "
        "analytics are off. SIGTERM/SIGINT flush and close the recording.",
    )
    p.add_argument("--robot", default="uris1", help="robot name (default uris1)")
    p.add_argument("--behavior", help="only this behaviour's streams (default: any)")
    p.add_argument("--config", type=Path, help="DashboardConfig as .json or .toml")
    net = p.add_argument_group(
        "zenoh (default: loopback peer connecting to " + DEFAULT_CONNECT + ")"
    )
    net.add_argument("--zenoh-config", help="Zenoh json5 config file")
    net.add_argument("--connect", action="append", metavar="ENDPOINT", help="repeatable")
    net.add_argument("--listen", action="append", metavar="ENDPOINT", help="repeatable")
    out = p.add_argument_group("outputs (at least one)")
    out.add_argument("--save", type=Path, metavar="FILE.rrd", help="record to an .rrd file")
    server = out.add_mutually_exclusive_group()
    server.add_argument("--spawn", action="store_true", help="start a native viewer")
    server.add_argument("--web", action="store_true", help="serve the web viewer (--web-port)")
    server.add_argument(
        "--serve-grpc", action="store_true", help="serve gRPC on --port for viewers to connect"
    )
    out.add_argument(
        "--viewer",
        action="append",
        default=[],
        metavar="URL",
        help="push to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy (repeatable)",
    )
    out.add_argument("--bind", default="127.0.0.1", help="address servers bind (127.0.0.1)")
    out.add_argument("--port", type=int, default=9876, help="gRPC port of a started server")
    out.add_argument("--web-port", type=int, default=9090, help="HTTP port of the web viewer")
    out.add_argument(
        "--memory-limit", default="1GiB", help="viewer/server memory; beyond it the oldest goes"
    )
    p.add_argument("--duration", type=float, help="stop after this many wall-clock seconds")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ...")


def run(args: argparse.Namespace) -> int:
    """Run the bridge until SIGTERM/SIGINT (or --duration); 2 on bad arguments."""
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    from pydantic import ValidationError

    from sonqld.bus import zenoh_config
    from sonqld.dashboard.bridge import Outputs, analytics_off_env
    from sonqld.dashboard.bridge import run as bridge
    from sonqld.dashboard.config import DashboardConfig

    os.environ.update(analytics_off_env())  # before any viewer, server or sink starts

    names = {"robot": args.robot, "behavior": args.behavior}
    try:
        cfg = (
            DashboardConfig.from_file(args.config, **names)
            if args.config
            else DashboardConfig(**names)
        )
        outputs = Outputs(
            save=args.save,
            spawn=args.spawn,
            web=args.web,
            serve_grpc=args.serve_grpc,
            viewers=tuple(args.viewer),
            bind=args.bind,
            port=args.port,
            web_port=args.web_port,
            memory_limit=args.memory_limit,
        )
    except (ValidationError, ValueError, OSError) as exc:
        print(f"sonqld dashboard: {exc}", file=sys.stderr)
        return 2
    connect = args.connect
    if not (args.zenoh_config or args.connect or args.listen):
        connect = [DEFAULT_CONNECT]
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if args.duration is not None:
        timer = threading.Timer(args.duration, stop.set)
        timer.daemon = True
        timer.start()
    bridge(cfg, zenoh_config(args.zenoh_config, args.listen, connect), outputs, stop)
    return 0


def command(
    robot: str,
    *,
    connect: Sequence[str] = (),
    save: Path | None = None,
    extra: Sequence[str] = (),
) -> list[str]:
    """The argv that runs the bridge as a subprocess (for `sonqld demo` and tests).

    SIGTERM it to stop: it flushes and closes the .rrd so `rerun rrd verify` passes.
    """
    argv = [sys.executable, "-m", "sonqld.cli", "dashboard", "--robot", robot]
    for endpoint in connect:
        argv += ["--connect", endpoint]
    if save is not None:
        argv += ["--save", str(save)]
    return [*argv, *extra]
