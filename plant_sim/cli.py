"""`plant-sim`: run a plant simulator as a Zenoh node (`plant-sim uris --robot NAME ...`,
`plant-sim mountain-car`)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

from pydantic import ValidationError


def _uris_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "uris",
        help="the URIS underwater robot following a target in its tank",
        description="Publish uris/ROBOT/sensors and uris/ROBOT/truth each 0.3 s sample, obey "
        "uris/ROBOT/cmd/velocity, hold the token sonql/ROBOT/alive/plant. Default network: a "
        "Zenoh peer on loopback, multicast scouting off, listening on tcp/127.0.0.1:7447.",
    )
    p.add_argument(
        "--robot",
        required=True,
        action="append",
        help="robot name, one key chunk of [a-z0-9_-]; repeat it for a fleet in one process "
        "(each robot in its own tank, robot i seeded SEED + 10000 i)",
    )
    p.add_argument("--config", help="UrisConfig as .json or .toml (default: built-in values)")
    _network_and_clock(p)
    _realtime(p)


def _realtime(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--realtime-priority",
        type=int,
        metavar="P",
        help="run at SCHED_FIFO priority P, where allowed (the plant's own clock)",
    )
    p.add_argument(
        "--spin",
        type=float,
        default=0.0,
        metavar="S",
        help="scaled time: spin the last S wall s before each sample (precise readings)",
    )
    p.add_argument(
        "--metrics",
        type=Path,
        metavar="FILE",
        help="at exit, write the round trips (s) from each reading's put to the command "
        "answering it here, per robot: the controller's latency as the plant sees it",
    )


def _run_uris(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from plant_sim.uris.config import UrisConfig
    from plant_sim.uris.node import serve

    try:
        cfg = UrisConfig.from_file(args.config) if args.config else UrisConfig()
    except (ValidationError, OSError, ValueError) as exc:
        parser.error(str(exc))
    if len(set(args.robot)) != len(args.robot):
        parser.error(f"--robot names repeat: {args.robot}")
    return _serve(args, parser, lambda conf, clock: serve(args.robot, cfg, conf, **clock))


def _mountain_car_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "mountain-car",
        help="the paper's mountain car, a plant of the external behaviour",
        description="Publish sonql/ROBOT/BEHAVIOR/observation each step, obey "
        "sonql/ROBOT/BEHAVIOR/action, hold the token sonql/ROBOT/alive/plant "
        "(deploy/config/mountain-car.toml is the daemon's side). Default network: a Zenoh peer "
        "on loopback, multicast scouting off, listening on tcp/127.0.0.1:7447.",
    )
    p.add_argument("--robot", default="car1", help="robot name (default car1)")
    p.add_argument("--behavior", default="mountain_car", help="behaviour name (mountain_car)")
    _network_and_clock(p)
    _realtime(p)


def _network_and_clock(p: argparse.ArgumentParser) -> None:
    p.add_argument("--zenoh-config", help="Zenoh json5 config file (default: loopback peer)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="repeatable")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument(
        "--time-scale", type=float, default=1.0, metavar="K", help="K× the wall clock (default 1)"
    )
    clock.add_argument(
        "--lock-step", action="store_true", help="advance one sample per received command"
    )
    p.add_argument("--seed", type=int, help="seed of the plant's randomness")
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ... (default INFO)")


def _run_mountain_car(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from plant_sim.mountain_car_node import serve

    return _serve(args, parser, lambda conf, clock: serve(args.robot, args.behavior, conf, **clock))


def _serve(
    args: argparse.Namespace,
    parser: argparse.ArgumentParser,
    node: Callable[[Any, dict[str, Any]], Coroutine[Any, Any, object]],
) -> int:
    """Check the names and the clock, open the network, run `node(conf, clock)` to the end."""
    import zenoh

    from schemas import InvalidKeyError, validate_name
    from sonqld.bus import zenoh_config

    try:
        for robot in args.robot if isinstance(args.robot, list) else [args.robot]:
            validate_name(robot, "robot")
        if hasattr(args, "behavior"):  # the mountain car's: it runs the external behaviour
            validate_name(args.behavior, "behavior")
    except InvalidKeyError as exc:
        parser.error(str(exc))
    if args.time_scale <= 0:
        parser.error("--time-scale must be positive")
    clock = {
        "time_scale": None if args.lock_step else args.time_scale,
        "seed": args.seed,
        "realtime_priority": args.realtime_priority,
        "spin": args.spin,
        "metrics": args.metrics,
    }
    try:
        asyncio.run(node(zenoh_config(args.zenoh_config, args.listen, args.connect), clock))
    except zenoh.ZError as exc:
        logging.getLogger("plant_sim").error("zenoh: %s", exc)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="plant-sim", description=__doc__)
    sub = parser.add_subparsers(dest="plant", required=True, metavar="PLANT")
    _uris_parser(sub)
    _mountain_car_parser(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    if args.plant == "mountain-car":
        return _run_mountain_car(args, parser)
    return _run_uris(args, parser)


if __name__ == "__main__":
    sys.exit(main())
