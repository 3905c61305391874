"""A fleet of robots of one behaviour, pure: their names, seeds and configs.

`sonqld demo --robots N` runs it over Zenoh; `sonqld.episode.learn_fleet` runs it in-process.
Robot i is seeded `seed + i * ROBOT_SEED_STRIDE` (its plant and its daemon's exploration), so
robot 0 is the single robot's run, and fleets of neighbouring seeds share no robot.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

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
    """Robot `index`'s daemon config: its name, and its own seed. Daemons on a machine's
    `shared_cpus` that would each keep to the CPU they start on (`cpus = "one"`) are dealt
    them in turn instead: started together, several would often start on the same one, and
    a CPU known beforehand can be kept free of the rest (`cpus_apart`)."""
    realtime = cfg.daemon.realtime
    if shared_cpus and realtime.cpus == "one":
        realtime = realtime.model_copy(update={"cpus": [shared_cpus[index % len(shared_cpus)]]})
    seed = robot_seed(cfg.daemon.seed, index)
    daemon = cfg.daemon.model_copy(update={"seed": seed, "realtime": realtime})
    return cfg.model_copy(update={"robot": robot, "daemon": daemon})


def cpus_apart(machine: Sequence[int], daemons: Iterable[AppConfig]) -> list[int]:
    """The CPUs of `machine` that no daemon keeps to: where the learner (and the dashboard)
    should run, so that their work does not evict a daemon's code and data from its core
    between two ticks. None where a daemon may run on any CPU, or where none is left."""
    kept: set[int] = set()
    for cfg in daemons:
        cpus = cfg.daemon.realtime.cpus
        if not isinstance(cpus, list):  # "any", or "one" decided at start: not known here
            return []
        kept.update(cpus)
    return [c for c in machine if c not in kept]


def learner_config(cfg: AppConfig, robots: list[str]) -> AppConfig:
    """The fleet's one learner: every robot's streams of the behaviour."""
    if len(robots) == 1:
        return cfg
    streams = stream_pattern(StreamTopic.SAMPLES, behavior=cfg.behavior)
    learner = cfg.learner.model_copy(update={"streams": streams})
    return cfg.model_copy(update={"robot": robots[0], "learner": learner})
