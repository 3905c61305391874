"""The paper's mountain car as a plant of the external behaviour, in process or over Zenoh.

The car speaks the external behaviour's messages (`schemas.Observation` out, `schemas.Action`
in, on `sonql/{robot}/{behavior}/observation` and `.../action`): one DOF, `force`, whose state
is (position, velocity) and whose actions are -1, 0 and +1 (full reverse, coast, full
forward); the reward is the paper's -1 per step, +1 on reaching the goal. An episode ends at
the goal (a terminal transition) or after 200 steps (bootstrapped); the next observation then
starts a new one at a random start and carries the state the last step ended in
(`end_states`). `deploy/config/mountain-car.toml` is the daemon's side.

- `MountainCarPlant`: one step per action, in process (`sonqld.episode.Plant`): the reference a
  lock-step run over Zenoh must equal bit for bit.
- `serve`: the node (`plant-sim mountain-car`), in lock-step (one step per action, the last
  observation re-sent every second while none comes) or in scaled time (one step every
  sample time / K wall seconds with the newest action still in force, else coasting).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import zenoh

from plant_sim import mountain_car as mc
from plant_sim import run_at_fifo
from plant_sim.round_trip import RoundTrips, dump
from schemas import (
    Action,
    BehaviourTopic,
    DecodeError,
    Observation,
    alive_key,
    behaviour_key,
    decode,
    encode,
    validate_name,
)
from sonqld.bus import detected_publisher
from sonqld.identity import Follower, feed, source_of, watch
from sonqld.rejections import Rejections
from sonqld.sdnotify import notify

log = logging.getLogger("plant_sim.mountain_car")

DOF = "force"
SAMPLE_TIME = 0.1
"""Simulated s per step: the car has no clock of its own; this one sets the daemon's tick."""
RESEND_S = 1.0
COMMAND_SILENCE_S = 1.0
"""Wall s a token-less commander must be silent before another may take over."""


class MountainCarPlant:
    """The car one action at a time; see the module docstring."""

    def __init__(self, max_steps: int = mc.MAX_STEPS, sample_time: float = SAMPLE_TIME) -> None:
        self.max_steps = max_steps
        self.sample_time = sample_time
        self.rng = np.random.default_rng()
        self.position = self.velocity = 0.0
        self.steps = self.seq = 0
        self.last_reward = 0.0
        self.episodes: list[int] = []
        """Length of every episode ended so far."""

    def _start(self) -> None:
        p, v = mc.random_starts(self.rng, 1)
        self.position, self.velocity, self.steps = float(p[0]), float(v[0]), 0

    def _observation(self, reward: float, **end: object) -> Observation:
        obs = Observation(
            seq=self.seq,
            stamp=self.seq * self.sample_time,
            states={DOF: [self.position, self.velocity]},
            rewards={DOF: reward},
            **end,
        )
        self.seq += 1
        return obs

    def reset(self, seed: int | None) -> Observation:
        self.rng = np.random.default_rng(seed)
        self.seq, self.episodes = 0, []
        self._start()
        return self._observation(0.0)

    def step(self, action: Action) -> Observation:
        force = float(action.actions.get(DOF, 0.0))
        p, v, goal = mc.step_batch(
            np.array([self.position]), np.array([self.velocity]), np.array([force])
        )
        self.position, self.velocity = float(p[0]), float(v[0])
        self.steps += 1
        reward = self.last_reward = float(mc.reward(goal)[0])
        if not goal[0] and self.steps < self.max_steps:
            return self._observation(reward, applied={DOF: force})
        self.episodes.append(self.steps)
        end = [self.position, self.velocity]
        self._start()
        return self._observation(
            reward, terminal=bool(goal[0]), end_states={DOF: end}, applied={DOF: force}
        )

    def score(self) -> dict[str, float]:
        return {DOF: self.last_reward}


async def serve(
    robot: str,
    behavior: str,
    conf: zenoh.Config,
    *,
    time_scale: float | None,
    seed: int | None = None,
    realtime_priority: int | None = None,
    spin: float = 0.0,
    metrics: Path | None = None,
) -> int:
    """Run the node until SIGTERM/SIGINT; returns the number of actions rejected. With
    `metrics`, the round trips from each observation's put to the action that answers it go
    there at exit (`plant_sim.round_trip`).

    `realtime_priority` (SCHED_FIFO, where allowed) and `spin` (scaled time: busy-wait the
    last `spin` wall s before each step) keep the steps on time, as a plant's own clock is.
    """
    validate_name(robot, "robot")
    plant = MountainCarPlant()
    rejections = Rejections(log)
    loop = asyncio.get_running_loop()
    actions: asyncio.Queue[Action] = asyncio.Queue()
    stop = asyncio.Event()
    action_key = behaviour_key(robot, behavior, BehaviourTopic.ACTION)

    commander = Follower(need_token=False, silence=COMMAND_SILENCE_S)
    trips = RoundTrips()

    def on_sample(sample: zenoh.Sample) -> None:
        """Zenoh's thread: only the followed daemon's valid actions reach the loop."""
        arrival = time.monotonic()
        if not commander.admit(source_of(sample), arrival)[0]:
            rejections.add(f"{action_key}:foreign_source")
            return
        try:
            action = decode(action_key, sample.payload.to_bytes(), Action)
        except DecodeError as exc:
            rejections.add(f"{action_key}:{exc.reason}", exc.detail)
            return
        trips.answered(action.stamp, arrival)
        with contextlib.suppress(RuntimeError):  # the loop has closed: shutting down
            loop.call_soon_threadsafe(actions.put_nowait, action)

    run_at_fifo(realtime_priority, log)
    session = zenoh.open(conf)
    try:
        out = detected_publisher(
            session, behaviour_key(robot, behavior, BehaviourTopic.OBSERVATION)
        )
        watcher = watch(session, action_key, feed(commander))
        sub = session.declare_subscriber(action_key, on_sample)
        token = session.liveliness().declare_token(alive_key(robot, "plant"))
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        mode = "lock-step" if time_scale is None else f"time scale {time_scale:g}"
        log.info("mountain car %s up (%s), actions on %s", robot, mode, action_key)
        notify(ready=True, status=f"mountain car {robot} up ({mode})")

        def publish(observation: Observation) -> None:
            payload = encode(observation)
            trips.sent(observation.stamp)
            out.put(payload)

        obs = plant.reset(seed)
        publish(obs)
        if time_scale is None:
            await _lock_step(plant, obs, actions, stop, publish)
        else:
            await _scaled(plant, obs, actions, stop, publish, time_scale, spin)
        notify(stopping=True)
        token.undeclare()
        sub.undeclare()
        watcher.undeclare()
        log.info("mountain car %s down after %d episodes", robot, len(plant.episodes))
    finally:
        session.close()
        if metrics is not None:
            dump(metrics, {robot: trips})
    return sum(rejections.counts.values())


async def _lock_step(
    plant: MountainCarPlant,
    obs: Observation,
    actions: asyncio.Queue[Action],
    stop: asyncio.Event,
    publish: Callable[[Observation], None],
) -> None:
    """One step per action; the last observation again every RESEND_S while none comes."""
    while not stop.is_set():
        try:
            async with asyncio.timeout(RESEND_S):
                action = await actions.get()
        except TimeoutError:
            publish(obs)  # nobody answered: say it again, unchanged (same seq)
            continue
        obs = plant.step(action)
        publish(obs)


async def _scaled(
    plant: MountainCarPlant,
    obs: Observation,
    actions: asyncio.Queue[Action],
    stop: asyncio.Event,
    publish: Callable[[Observation], None],
    time_scale: float,
    spin: float,
) -> None:
    """One step every sample_time / K wall s, with the newest action still in force (its
    `stamp + ttl` not passed in simulated time), else coasting."""
    loop = asyncio.get_running_loop()
    period = plant.sample_time / time_scale
    due = loop.time() + period
    latest: Action | None = None
    while not stop.is_set():
        wait = due - loop.time() - spin
        if wait > 0:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait):
                    latest = await actions.get()
            continue
        while loop.time() < due:  # spin: the step goes out on time
            pass
        while not actions.empty():
            latest = actions.get_nowait()
        now = obs.stamp + plant.sample_time
        fresh = latest is not None and latest.stamp + latest.ttl >= now
        coast = Action(seq=0, stamp=now, actions={}, ttl=1.0)
        obs = plant.step(latest if fresh and latest is not None else coast)
        publish(obs)
        due += period
        if due < loop.time():  # overran whole periods: skip them, never burst
            due = loop.time() + period
