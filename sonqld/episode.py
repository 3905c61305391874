"""Plant, daemon logic and learner in one process, in lock-step: the reference run.

This is exactly what the three processes do over Zenoh in lock-step (the plant advances one
sample per command, the learner does `sweeps` sweeps per sample and publishes, the daemon acts
on the weights trained on its last sample), without the bus. The parity benchmarks run it for
many seeds; the integration tests check a Zenoh run against it; the demo uses `evaluate` to
score the learnt policy greedily. Any behaviour, any `Plant`: URIS's is
`plant_sim.uris.node.UrisPlant`, the mountain car's `plant_sim.mountain_car_node.MountainCarPlant`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from schemas import LearningSample, StreamId, StreamTopic, stream_key
from sonqld.appconfig import AppConfig
from sonqld.contract import Behaviour
from sonqld.control import Controller, Decision, check_weights
from sonqld.core import Layers, SONQLConfig
from sonqld.learning import StreamLearner, pool_key, stream_seed


class Plant(Protocol):
    """A plant driven one command at a time, as `plant-sim ... --lock-step` is over Zenoh."""

    def reset(self, seed: int) -> Any:
        """Start afresh; the first reading (the behaviour's `reading_type`)."""

    def step(self, command: Any) -> Any:
        """Execute the command for one sample time; the next reading."""

    def score(self) -> dict[str, float]:
        """Per DOF, how well the last step did (what `evaluate` averages)."""


def make_learner(
    cfg: AppConfig,
    behaviour: Behaviour,
    dof: str,
    core: dict[str, Any] | None = None,
    pooled: bool = False,
) -> StreamLearner:
    """The learner of one DOF's stream (or of its fleet's pool), seeded as `sonqld learn`
    seeds it.

    `core` overrides fields of the core's `SONQLConfig` that the app config does not carry
    (benchmarks screening core options).
    """
    key = stream_key(StreamId(cfg.robot, cfg.behavior, dof), StreamTopic.SAMPLES)
    sc = cfg.sonql(behaviour, dof)
    if core:
        sc = SONQLConfig.model_validate(sc.model_dump() | core)
    name = pool_key(cfg.behavior, dof) if pooled else key
    return StreamLearner(sc, stream_seed(cfg.learner.seed, name), cfg.learner.device)


@dataclass
class LearningRun:
    """Per learnt DOF: the reward of every transition, its 20-sample average, final weights."""

    rewards: dict[str, list[float]] = field(default_factory=dict)
    avg20: dict[str, list[float]] = field(default_factory=dict)
    layers: dict[str, Layers] = field(default_factory=dict)
    db_size: dict[str, int] = field(default_factory=dict)
    samples: dict[str, list[LearningSample]] = field(default_factory=dict)
    """What the daemon sent the learner, in order (what bench/fleet_scale.py replays)."""


def record(run: LearningRun, decision: Decision) -> None:
    """Append one tick's rewards from its telemetry."""
    for dof, t in decision.telemetry.items():
        if t.reward is not None and t.avg_reward_20 is not None:
            run.rewards.setdefault(dof, []).append(t.reward)
            run.avg20.setdefault(dof, []).append(t.avg_reward_20)


Learners = dict[str, StreamLearner]
"""A robot's learners, per learnt DOF."""


def learn(
    cfg: AppConfig,
    plant: Plant,
    seed: int,
    ticks: int,
    sweeps: int,
    core: dict[str, Any] | None = None,
) -> LearningRun:
    """`ticks` control ticks of on-line learning on the plant seeded `seed`."""
    return learn_fleet([cfg], [plant], [seed], ticks, sweeps, core=core)[0]


def learn_fleet(
    cfgs: list[AppConfig],
    plants: Sequence[Plant],
    seeds: list[int],
    ticks: int,
    sweeps: int,
    *,
    pooled: bool = False,
    core: dict[str, Any] | None = None,
    after_tick: Callable[[int, list[Learners]], None] | None = None,
) -> list[LearningRun]:
    """Robots learning side by side (`cfgs`: each one's config, `sonqld.fleet.robot_config`),
    tick by tick and robot by robot, as a lock-step fleet does over Zenoh: each robot its own
    learners, or (`pooled`) one per DOF fed by all of them, whose weights every robot takes
    at once. `after_tick(tick, learners)` sees each robot's learners after every tick."""
    behaviour = cfgs[0].behaviour()
    readings = [plant.reset(seed) for plant, seed in zip(plants, seeds, strict=True)]
    ctls = [Controller(cfg, behaviour) for cfg in cfgs]
    if pooled:
        pool = {dof: make_learner(cfgs[0], behaviour, dof, core, pooled) for dof in ctls[0].learnt}
        learners = [pool] * len(cfgs)
    else:
        learners = [
            {dof: make_learner(cfg, behaviour, dof, core) for dof in ctls[0].learnt} for cfg in cfgs
        ]
    runs = [LearningRun() for _ in cfgs]
    for tick in range(ticks):
        for i, ctl in enumerate(ctls):
            ctl.accept(readings[i])
            for dof, sample in (ctl.sense(readings[i]) or {}).items():
                runs[i].samples.setdefault(dof, []).append(sample)
                learner = learners[i][dof]
                learner.take(sample, feed=cfgs[i].robot if pooled else "")
                for _ in range(sweeps):
                    learner.sweep()
                w = learner.weights()
                layers = check_weights(w, learner.sonql.config)
                for c in ctls if pooled else [ctl]:
                    c.install_weights(dof, layers, w.version, w.stamp)
            decision = ctl.act(0.0)
            record(runs[i], decision)
            readings[i] = plants[i].step(decision.command)
        if after_tick is not None:
            after_tick(tick, learners)
    for run, own in zip(runs, learners, strict=True):
        for dof, learner in own.items():
            run.layers[dof] = check_weights(learner.weights(), learner.sonql.config)
            run.db_size[dof] = learner.db_size
    return runs


def greedy(cfg: AppConfig, layers: dict[str, Layers]) -> Controller:
    """The controller acting greedily (ε = 0) on `layers`, one per learnt DOF."""
    ctl = Controller(cfg, cfg.behaviour())
    for dof in ctl.learnt:
        ctl.set_epsilon(dof, 0.0)
        ctl.install_weights(dof, layers[dof], 1, 0.0)
    return ctl


def evaluate(
    cfg: AppConfig, plant: Plant, seed: int, samples: int, layers: dict[str, Layers]
) -> dict[str, float]:
    """Mean `plant.score()` per sample of the greedy policy on the plant seeded `seed`."""
    ctl = greedy(cfg, layers)
    reading = plant.reset(seed)
    totals: dict[str, float] = {}
    for _ in range(samples):
        ctl.accept(reading)
        ctl.sense(reading)
        reading = plant.step(ctl.act(0.0).command)
        for dof, score in plant.score().items():
            totals[dof] = totals.get(dof, 0.0) + score
    return {dof: total / samples for dof, total in totals.items()}


def mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")
