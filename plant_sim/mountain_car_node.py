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

import numpy as np
import zenoh

from plant_sim import mountain_car as mc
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
from sonqld.rejections import Rejections
from sonqld.sdnotify import notify

log = logging.getLogger("plant_sim.mountain_car")

DOF = "force"
SAMPLE_TIME = 0.1
"""Simulated s per step: the car has no clock of its own; this one sets the daemon's tick."""
RESEND_S = 1.0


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
            **end,  # type: ignore[arg-type]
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
) -> int:
    """Run the node until SIGTERM/SIGINT; returns the number of actions rejected."""
    validate_name(robot, "robot")
    plant = MountainCarPlant()
    obs = plant.reset(seed)
    rejections = Rejections(log)
    loop = asyncio.get_running_loop()
    actions: asyncio.Queue[Action] = asyncio.Queue()
    stop = asyncio.Event()
    action_key = behaviour_key(robot, behavior, BehaviourTopic.ACTION)

    def on_sample(sample: zenoh.Sample) -> None:  # zenoh's thread
        try:
            action = decode(action_key, sample.payload.to_bytes(), Action)
        except DecodeError as exc:
            rejections.add(f"{action_key}:{exc.reason}", exc.detail)
            return
        with contextlib.suppress(RuntimeError):  # the loop has closed: shutting down
            loop.call_soon_threadsafe(actions.put_nowait, action)

    session = zenoh.open(conf)
    try:
        out = session.declare_publisher(behaviour_key(robot, behavior, BehaviourTopic.OBSERVATION))
        sub = session.declare_subscriber(action_key, on_sample)
        token = session.liveliness().declare_token(alive_key(robot, "plant"))
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        mode = "lock-step" if time_scale is None else f"time scale {time_scale:g}"
        log.info("mountain car %s up (%s), actions on %s", robot, mode, action_key)
        notify(ready=True, status=f"mountain car {robot} up ({mode})")
        out.put(encode(obs))
        period = None if time_scale is None else plant.sample_time / time_scale
        latest: Action | None = None
        next_step = loop.time() + (period or 0.0)
        while not stop.is_set():
            timeout = RESEND_S if period is None else max(0.0, next_step - loop.time())
            try:
                async with asyncio.timeout(timeout):
                    latest = await actions.get()
                if period is None:
                    obs = plant.step(latest)
                    out.put(encode(obs))
                continue
            except TimeoutError:
                pass
            if period is None:
                out.put(encode(obs))  # nobody answered: say it again, unchanged
                continue
            now = obs.stamp + plant.sample_time
            fresh = latest is not None and latest.stamp + latest.ttl >= now
            obs = plant.step(latest if fresh else Action(seq=0, stamp=now, actions={}, ttl=1.0))
            out.put(encode(obs))
            next_step += period
        notify(stopping=True)
        token.undeclare()
        sub.undeclare()
        log.info("mountain car %s down after %d episodes", robot, len(plant.episodes))
    finally:
        session.close()
    return sum(rejections.counts.values())
