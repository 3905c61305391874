"""A fleet of robots of one behaviour, pure: their names, seeds and configs.

`sonqld demo --robots N` runs it over Zenoh; `sonqld.episode.learn_fleet` runs it in-process.
Robot i is seeded `seed + i * ROBOT_SEED_STRIDE` (its plant and its daemon's exploration), so
robot 0 is the single robot's run, and fleets of neighbouring seeds share no robot.
"""

from __future__ import annotations

from collections.abc import Sequence

from schemas import StreamTopic, stream_pattern
from sonqld.appconfig import AppConfig

ROBOT_SEED_STRIDE = 10_000


def robot_seed(seed: int, index: int) -> int:
    """The seed of robot `index` of a fleet started with `seed`."""
    return seed + index * ROBOT_SEED_STRIDE


def robot_names(base: str, n: int) -> list[str]:
    """`base` alone, or its stem numbered 1..n (uris1 → uris1 … urisN)."""
    if n == 1:
        return [base]
    stem = base.rstrip("0123456789") or base
    return [f"{stem}{i + 1}" for i in range(n)]


def robot_config(
    cfg: AppConfig, robot: str, index: int, shared_cpus: Sequence[int] = ()
) -> AppConfig:
    """Robot `index`'s daemon config: its name, and its own seed. Daemons that share a machine's
    `shared_cpus` and would each keep to the CPU they start on (`cpus = "one"`) are dealt them
    in turn instead: started together, several would often start on the same one."""
    realtime = cfg.daemon.realtime
    if shared_cpus and realtime.cpus == "one":
        realtime = realtime.model_copy(update={"cpus": [shared_cpus[index % len(shared_cpus)]]})
    seed = robot_seed(cfg.daemon.seed, index)
    daemon = cfg.daemon.model_copy(update={"seed": seed, "realtime": realtime})
    return cfg.model_copy(update={"robot": robot, "daemon": daemon})


def learner_config(cfg: AppConfig, robots: list[str]) -> AppConfig:
    """The fleet's one learner: every robot's streams of the behaviour."""
    if len(robots) == 1:
        return cfg
    streams = stream_pattern(StreamTopic.SAMPLES, behavior=cfg.behavior)
    learner = cfg.learner.model_copy(update={"streams": streams})
    return cfg.model_copy(update={"robot": robots[0], "learner": learner})
