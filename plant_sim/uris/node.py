"""The URIS plant as a Zenoh node: sensors out, velocity commands in, in real, scaled or
lock-step time.

Keys (schemas.keys): publishes `uris/{robot}/sensors` (SensorReading) and `uris/{robot}/truth`
(GroundTruth) once per sample, subscribes `uris/{robot}/cmd/velocity` (VelocityCommand) and
holds the liveliness token `sonql/{robot}/alive/plant`. One node may run a fleet: several
robots, each in its own tank with its own seed, on one session and one clock.

Clocks (`PlantRunner`, transport-free so tests can drive it directly):
- scaled time, `time_scale` K (1 = real time): simulated time runs K times the wall clock.
  A command takes effect at the substep it arrives in, as on the robot, where the low-level
  controller picks up a new set-point at once; readings go out at every sample boundary.
- lock-step (`time_scale=None`): each valid command advances the plant exactly one sample,
  then the reading goes out. While no command comes the last reading is re-sent every
  `resend_period` seconds, unchanged (same `seq`), so a controller that starts late or
  missed a reading is not left waiting forever; consumers drop a repeated `seq`.

A command holds until `min(stamp, now) + ttl` in simulated time (a stamp from the future
cannot stretch it); after that the thrusters are off. Commands that fail to decode, name an
unknown DOF or have expired on arrival are rejected, counted and logged, never applied.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from pathlib import Path

import zenoh

from plant_sim import run_at_fifo
from plant_sim.round_trip import RoundTrips, dump
from plant_sim.uris.config import Dof, UrisConfig
from plant_sim.uris.sim import Observation, UrisSim
from schemas import (
    DecodeError,
    DofMeasurement,
    GroundTruth,
    PlantTopic,
    Pose2D,
    SensorReading,
    TargetPosition,
    VelocityCommand,
    alive_key,
    decode,
    encode,
    plant_key,
    validate_name,
)
from sonqld.bus import detected_publisher
from sonqld.fleet import robot_seed
from sonqld.identity import Follower, feed, source_of, watch
from sonqld.rejections import Rejections
from sonqld.sdnotify import notify, watchdog_interval

log = logging.getLogger("plant_sim.uris")

COMMAND_SILENCE_S = 1.0
"""Wall s a token-less commander must be silent before another may take over (a daemon's
commands hold a token: its successor takes over as soon as it is gone)."""


def sensor_reading(obs: Observation) -> SensorReading:
    """The wire form of what the robot senses at one sample."""
    det, v = obs.detection, obs.vehicle
    return SensorReading(
        seq=obs.sample,
        stamp=obs.time,
        target_visible=det.visible,
        dofs={
            d.value: DofMeasurement(position=det.position[d.axis], velocity=det.velocity[d.axis])
            for d in Dof
        },
        vehicle_velocity={Dof.X.value: obs.surge, Dof.YAW.value: obs.yaw_rate},
        applied_setpoints={d.value: obs.applied[d.axis] for d in Dof},
        pose=Pose2D(x=v.x, y=v.y, yaw=v.heading),
    )


class UrisPlant:
    """The URIS plant one command at a time, in process (`sonqld.episode.Plant`): what the
    node does in lock-step over Zenoh, one `step` per command."""

    def __init__(self, cfg: UrisConfig | None = None) -> None:
        self.cfg = cfg or UrisConfig()
        self.sim = UrisSim(self.cfg)
        self.last: Observation | None = None

    def reset(self, seed: int) -> SensorReading:
        self.last = self.sim.reset(seed)
        return sensor_reading(self.last)

    def step(self, command: VelocityCommand) -> SensorReading:
        sp = command.setpoints
        self.last = self.sim.step((sp[Dof.X.value], sp[Dof.YAW.value]), command.ttl)
        return sensor_reading(self.last)

    def score(self) -> dict[str, float]:
        """The task's reward per DOF at the last step (the simulator's own reward config)."""
        assert self.last is not None, "score before reset"
        return {d.value: self.last.reward(d, self.cfg) for d in Dof}


def ground_truth(obs: Observation, cfg: UrisConfig) -> GroundTruth:
    """The wire form of the true state, for the dashboard and evaluation."""
    v = obs.vehicle
    return GroundTruth(
        stamp=obs.time,
        vehicle=Pose2D(x=v.x, y=v.y, yaw=v.heading),
        vehicle_velocity={Dof.X.value: obs.surge, Dof.YAW.value: obs.yaw_rate},
        target=TargetPosition(x=obs.target[0], y=obs.target[1]),
        tank_radius=cfg.tank.radius,
        camera_fov=cfg.camera.horizontal_fov,
    )


class PlantRunner:
    """Drives a UrisSim against a clock; `publish` gets every observation, `reject` reasons."""

    def __init__(
        self,
        sim: UrisSim,
        publish: Callable[[Observation], None],
        *,
        time_scale: float | None,
        reject: Callable[[str], None] = lambda reason: None,
        resend_period: float = 1.0,
        spin: float = 0.0,
    ) -> None:
        if time_scale is not None and time_scale <= 0:
            raise ValueError(f"time_scale must be positive, got {time_scale}")
        self.sim = sim
        self.time_scale = time_scale
        self.resend_period = resend_period
        self.spin = spin
        """Scaled time: wall s before a sample boundary at which the loop stops sleeping and
        spins, so readings go out on time (the camera's frame clock); 0 = sleep only."""
        self._publish = publish
        self._reject = reject
        self._pending: deque[VelocityCommand] = deque()
        self._wake = asyncio.Event()
        self._stopped = False

    def submit(self, cmd: VelocityCommand) -> None:
        """Queue a decoded command; call from the event loop's thread."""
        self._pending.append(cmd)
        self._wake.set()

    def stop(self) -> None:
        self._stopped = True
        self._wake.set()

    async def run(self) -> None:
        """Publish the initial reading, then run until `stop`."""
        self._publish(self.sim.last)
        if self.time_scale is None:
            await self._lock_step()
        else:
            await self._scaled(self.time_scale)

    async def _scaled(self, k: float) -> None:
        loop = asyncio.get_running_loop()
        dt = self.sim.cfg.substep
        t0 = loop.time() - self.sim.substep_count * dt / k
        while not self._stopped:
            due = int((loop.time() - t0) * k / dt + 1e-9)
            if due > self.sim.substep_count:
                for obs in self.sim.advance(due - self.sim.substep_count):
                    self._publish(obs)
            while self._pending:
                self._apply(self._pending.popleft())
            boundary = t0 + self.sim.next_sample_substep * dt / k
            if self.spin > 0 and boundary - loop.time() <= self.spin:
                while loop.time() < boundary:  # commands queue meanwhile; applied next
                    pass
                continue
            await self._wait(boundary - loop.time() - self.spin)

    async def _lock_step(self) -> None:
        while not self._stopped:
            if self._pending:
                if self._apply(self._pending.popleft()):
                    obs = self.sim.advance(self.sim.next_sample_substep - self.sim.substep_count)
                    self._publish(obs[-1])
            elif not await self._wait(self.resend_period) and not self._stopped:
                self._publish(self.sim.last)

    def _apply(self, cmd: VelocityCommand) -> bool:
        """Command the plant if `cmd` is usable; otherwise report why not."""
        unknown = set(cmd.setpoints) - {d.value for d in Dof}
        if unknown:
            self._reject("unknown_dof")
            return False
        now = self.sim.time
        remaining = min(cmd.stamp, now) + cmd.ttl - now
        if remaining <= 0:
            self._reject("expired")
            return False
        sp = (cmd.setpoints.get(Dof.X.value, 0.0), cmd.setpoints.get(Dof.YAW.value, 0.0))
        self.sim.command(sp, remaining)
        return True

    async def _wait(self, timeout: float) -> bool:
        """Sleep up to `timeout` s; True if woken early by a command or stop."""
        woke = True
        if timeout > 0 and not self._wake.is_set():
            try:
                async with asyncio.timeout(timeout):
                    await self._wake.wait()
            except TimeoutError:
                woke = False
        self._wake.clear()
        return woke


class _RobotNode:
    """One robot's plant on a shared session: its simulator, keys, commander and token."""

    def __init__(
        self,
        session: zenoh.Session,
        robot: str,
        cfg: UrisConfig,
        seed: int | None,
        rejected: Counter[str],
        count: threading.Lock,
        ping: Callable[[str], None],
        time_scale: float | None,
        spin: float,
    ) -> None:
        self.robot = robot
        self.sim = UrisSim(cfg)
        self.sim.reset(seed)
        rejections = Rejections(log)  # per "key:reason", rate-limited log; `rejected` per reason
        cmd_key = plant_key(robot, PlantTopic.VELOCITY_COMMAND)

        def reject(reason: str, detail: str = "") -> None:
            with count:
                rejected[reason] += 1
            rejections.add(f"{cmd_key}:{reason}", detail)

        sensors = detected_publisher(session, plant_key(robot, PlantTopic.SENSORS))
        truth = session.declare_publisher(plant_key(robot, PlantTopic.GROUND_TRUTH))

        self.trips = RoundTrips()

        def publish(obs: Observation) -> None:
            reading = sensor_reading(obs)
            payload = encode(reading)
            self.trips.sent(reading.stamp)
            sensors.put(payload)
            truth.put(encode(ground_truth(obs, cfg)))
            ping(rejections.summary(200))  # fed from the sample loop: a stall gets restarted

        self.runner = PlantRunner(
            self.sim, publish, time_scale=time_scale, reject=reject, spin=spin
        )
        commander = Follower(need_token=False, silence=COMMAND_SILENCE_S)
        self._watcher = watch(session, cmd_key, feed(commander))
        loop = asyncio.get_running_loop()

        def on_sample(sample: zenoh.Sample) -> None:
            """Zenoh's thread: only the followed daemon's valid commands reach the loop, so a
            flood costs the loop nothing."""
            arrival = time.monotonic()
            if not commander.admit(source_of(sample), arrival)[0]:
                reject("foreign_source")
                return
            try:
                cmd = decode(cmd_key, sample.payload.to_bytes(), VelocityCommand)
            except DecodeError as exc:
                reject(exc.reason, exc.detail)
                return
            self.trips.answered(cmd.stamp, arrival)
            with contextlib.suppress(RuntimeError):  # the loop has closed: shutting down
                loop.call_soon_threadsafe(self.runner.submit, cmd)

        self._subscriber = session.declare_subscriber(cmd_key, on_sample)
        self._token = session.liveliness().declare_token(alive_key(robot, "plant"))
        log.info("plant %s up, commands on %s", robot, cmd_key)

    def close(self) -> None:
        self._token.undeclare()
        self._subscriber.undeclare()
        self._watcher.undeclare()
        log.info("plant %s down at t=%.1f s", self.robot, self.sim.time)


async def serve(
    robots: str | list[str],
    cfg: UrisConfig,
    conf: zenoh.Config,
    *,
    time_scale: float | None = 1.0,
    seed: int | None = None,
    realtime_priority: int | None = None,
    spin: float = 0.0,
    metrics: Path | None = None,
) -> Counter[str]:
    """Run the plant of one robot, or of several (a fleet: each in its own tank, robot i
    seeded `robot_seed(seed, i)`, one session and one clock), until SIGTERM/SIGINT; returns
    the rejected commands by reason. With `metrics`, the round trips from each reading's put
    to the command that answers it go there at exit (`plant_sim.round_trip`)."""
    names = [robots] if isinstance(robots, str) else list(robots)
    for name in names:
        validate_name(name, "robot")
    if len(set(names)) != len(names):
        raise ValueError(f"robot names repeat: {names}")
    rejected: Counter[str] = Counter()  # touched on Zenoh's thread and the loop's: see reject
    count = threading.Lock()
    ping_every = watchdog_interval()  # under systemd: WatchdogSec / 2
    last_ping = time.monotonic()

    def ping(summary: str) -> None:
        nonlocal last_ping
        if ping_every is not None and time.monotonic() - last_ping >= ping_every:
            last_ping = time.monotonic()
            notify(watchdog=True, status=f"rejected: {summary or 'none'}")

    loop = asyncio.get_running_loop()
    run_at_fifo(realtime_priority, log)
    session = zenoh.open(conf)
    nodes: list[_RobotNode] = []
    try:
        for i, name in enumerate(names):
            seed_i = None if seed is None else robot_seed(seed, i)
            nodes.append(
                _RobotNode(session, name, cfg, seed_i, rejected, count, ping, time_scale, spin)
            )

        def stop() -> None:
            for n in nodes:
                n.runner.stop()

        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop)
        mode = "lock-step" if time_scale is None else f"time scale {time_scale:g}"
        notify(ready=True, status=f"plant {', '.join(names)} up ({mode})")
        try:
            await asyncio.gather(*(n.runner.run() for n in nodes))
        finally:
            notify(stopping=True)
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
        log.info("plant down, rejected: %s", dict(rejected) or "none")
    finally:
        for n in nodes:
            n.close()
        session.close()
        if metrics is not None:
            dump(metrics, {n.robot: n.trips for n in nodes})
    return rejected
