"""`plant-sim`: run a plant simulator as a Zenoh node (`plant-sim uris --robot NAME ...`)."""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys

from pydantic import ValidationError


def _uris_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "uris",
        help="the URIS underwater robot following a target in its tank",
        description="Publish uris/ROBOT/sensors and uris/ROBOT/truth each 0.3 s sample, obey "
        "uris/ROBOT/cmd/velocity, hold the token sonql/ROBOT/alive/plant. Default network: a "
        "Zenoh peer on loopback, multicast scouting off, listening on tcp/127.0.0.1:7447.",
    )
    p.add_argument("--robot", required=True, help="robot name, one key chunk of [a-z0-9_-]")
    p.add_argument("--config", help="UrisConfig as .json or .toml (default: built-in values)")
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
    p.add_argument("--seed", type=int, help="seed for target path, start pose and noise")
    p.add_argument(
        "--realtime-priority",
        type=int,
        metavar="P",
        help="run at SCHED_FIFO priority P, where allowed (the camera's frame clock)",
    )
    p.add_argument(
        "--spin",
        type=float,
        default=0.0,
        metavar="S",
        help="scaled time: spin the last S wall s before each sample (precise readings)",
    )
    p.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING, ... (default INFO)")


def _run_uris(args: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    import zenoh

    from plant_sim.uris.config import UrisConfig
    from plant_sim.uris.node import serve
    from schemas import InvalidKeyError, validate_name
    from sonqld.bus import zenoh_config

    try:
        validate_name(args.robot, "robot")
        cfg = UrisConfig.from_file(args.config) if args.config else UrisConfig()
    except (InvalidKeyError, ValidationError, OSError, ValueError) as exc:
        parser.error(str(exc))
    if args.time_scale <= 0:
        parser.error("--time-scale must be positive")
    try:
        conf = zenoh_config(args.zenoh_config, args.listen, args.connect)
        asyncio.run(
            serve(
                args.robot,
                cfg,
                conf,
                time_scale=None if args.lock_step else args.time_scale,
                seed=args.seed,
                realtime_priority=args.realtime_priority,
                spin=args.spin,
            )
        )
    except zenoh.ZError as exc:
        logging.getLogger("plant_sim").error("zenoh: %s", exc)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="plant-sim", description=__doc__)
    sub = parser.add_subparsers(dest="plant", required=True, metavar="PLANT")
    _uris_parser(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s"
    )
    return _run_uris(args, parser)


if __name__ == "__main__":
    sys.exit(main())
