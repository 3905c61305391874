"""`sonqld run`: the asyncio control daemon, a thin Zenoh adapter around `control.Controller`.

Three parts, each doing one thing:
- `Daemon`: the Zenoh wiring (the behaviour's reading and command keys, per learnt DOF the
  spec, samples, weights and telemetry, liveliness, admin queries, SIGHUP) and the tick's two
  halves: `sense` (phases 1-2: the reading's state, reward and samples) and `act` (phase 4:
  the command, then the telemetry, off the latency path).
- `ClockedDriver` (real and scaled time): one tick per period on the daemon's own clock
  (`sonqld.clock.TickClock`, pure), the command before the samples. While the loop waits
  for a tick's reading, the Zenoh thread that decodes it runs the tick: no hand-over between
  threads before the command.
- `LockStepDriver` (tests, benchmarks): one tick per reading, waiting between the halves for
  the weights trained on its samples, with a time-out.
Nothing on the real-time path waits on the learner, the disk or the dashboard: weights are
decoded and checked on Zenoh's thread and swapped in by the loop between ticks. From the first
reading on, `stale_after` sample times without a valid reading give zero set-points and
`stale_sensor` telemetry (on the clock's ticks when clocked, on a timer in lock-step).

Admin queries (`.../admin/status`, `.../admin/epsilon`) are answered from the loop's thread;
SIGHUP re-reads the config file and takes over ε and the behaviour's live settings
(appconfig.LIVE_FIELDS, `Behaviour.live_settings`). Bad input on any subscribed key is counted
per key and reason (sonqld.rejections) and shows in every telemetry message.

The process asks for SCHED_FIFO before Zenoh starts its threads, so they inherit it; where the
OS refuses, it says so and runs at normal priority.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import ctypes
import json
import logging
import math
import os
import resource
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import zenoh

from schemas import (
    AdminReply,
    DecodeError,
    LearningSample,
    StreamId,
    StreamSpec,
    StreamTopic,
    Weights,
    WireMessage,
    admin_pattern,
    alive_key,
    decode,
    encode,
    stream_key,
)
from sonqld import admin, bus
from sonqld.appconfig import AppConfig, RealtimeConfig, live_update
from sonqld.clock import TickClock
from sonqld.contract import Behaviour
from sonqld.control import Controller, Decision, WeightsRejected, check_weights
from sonqld.core import Layers
from sonqld.identity import Follower, Gate, feed, source_of, watch
from sonqld.rejections import Rejections
from sonqld.sdnotify import notify, watchdog_interval

log = logging.getLogger("sonqld.daemon")

_POLICIES = {"fifo": "SCHED_FIFO", "rr": "SCHED_RR"}
LOOP_TIMER_RESOLUTION = 0.001
"""asyncio's timers wake up to this late: its epoll selector rounds each timeout up to a whole
ms (`bench/loop_timer.py`: 0.65 ms late at p50, 1.1 at p99). A clocked tick's timer is set this
much before the tick is to start waiting; the wait itself (`threading.Event`) is precise."""
_MCL_CURRENT_FUTURE = 3


def apply_realtime(rt: RealtimeConfig) -> tuple[bool, str]:
    """Real-time scheduling and the CPUs for this thread and those it starts; (real-time
    granted, what happened)."""
    granted, note = _scheduling(rt)
    cpus = _cpus(rt.cpus, granted)
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, AttributeError) as exc:
            return granted, f"{note}; CPUs {cpus} refused ({exc}): any CPU"
        note += f"; on CPUs {cpus}"
    return granted, note


def _cpus(configured: list[int] | Literal["one", "any"], granted: bool) -> list[int] | None:
    """The CPUs to keep to (None: any): those configured; for "one", the CPU this thread is on,
    and only at real-time priority (at normal priority a busy CPU would hold it up)."""
    if isinstance(configured, list):
        return configured
    if configured == "any" or not granted:
        return None
    return [current_cpu()]


def current_cpu() -> int:
    """The CPU this thread runs on (glibc's `sched_getcpu`), else the lowest it may run on."""
    try:
        cpu = int(ctypes.CDLL(None).sched_getcpu())
    except (OSError, AttributeError):
        cpu = -1
    return cpu if cpu >= 0 else min(os.sched_getaffinity(0))


_CAP_SYS_NICE = 23


def realtime_permitted(rt: RealtimeConfig) -> bool:
    """Whether a process started now with `rt` would be granted real-time scheduling: Linux's
    CAP_SYS_NICE, or an RLIMIT_RTPRIO up to its priority (what `_scheduling` then asks for)."""
    if rt.policy == "other" or not hasattr(os, "sched_setscheduler"):
        return False
    try:
        status = Path("/proc/self/status").read_text()
        caps = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("CapEff")), 16)
    except (OSError, StopIteration, ValueError):
        caps = 0
    limit = resource.getrlimit(resource.RLIMIT_RTPRIO)[0]
    unlimited = limit == resource.RLIM_INFINITY
    return bool(caps >> _CAP_SYS_NICE & 1) or unlimited or limit >= rt.priority


def _scheduling(rt: RealtimeConfig) -> tuple[bool, str]:
    if rt.policy == "other":
        return False, "normal scheduling, as configured"
    policy = getattr(os, _POLICIES[rt.policy], None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        return False, f"{_POLICIES[rt.policy]} not available on this OS: normal scheduling"
    try:
        os.sched_setscheduler(0, policy, os.sched_param(rt.priority))
    except OSError as exc:
        return False, (
            f"{_POLICIES[rt.policy]} refused ({exc.strerror}): normal scheduling, expect "
            "millisecond jitter under load (grant CAP_SYS_NICE or LimitRTPRIO= to fix)"
        )
    note = f"{_POLICIES[rt.policy]} priority {rt.priority}"
    if rt.lock_memory:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT_FUTURE) != 0:
            note += f", mlockall refused ({os.strerror(ctypes.get_errno())})"
        else:
            note += ", memory locked"
    return True, note


def stream_spec(cfg: AppConfig, behaviour: Behaviour, dof: str) -> StreamSpec:
    """What the stream of `dof` learns, for the learners (`schemas.StreamSpec`). Settings at
    their defaults are left out: a learner refuses a setting it does not know (it could not
    honour it), so one older than a new setting still takes every spec that leaves it alone."""
    spec = behaviour.dofs[dof]
    return StreamSpec(
        kind=cfg.kind or cfg.behavior,
        sample_time=cfg.sample_time,
        state_names=list(spec.state_names),
        action_unit=spec.action_unit,
        sonql=cfg.sonql(behaviour, dof).model_dump(mode="json", exclude_defaults=True),
    )


def percentiles(seconds: Collection[float]) -> dict[str, float | int]:
    """Count, p50, p99 and max in ms: the form every real-time figure is reported in."""
    if not seconds:
        return {"n": 0}
    a = np.fromiter(seconds, float, len(seconds)) * 1e3
    return {
        "n": len(seconds),
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
    }


RECENT_TICKS = 10_000
"""Ticks the figures cover unless `--metrics FILE` asks for all: a service's memory stays flat."""


class _PendingTick(NamedTuple):
    """A tick between `sense` and `act`: when its reading came, and its samples' stamp and
    DOFs (lock-step waits for weights trained on those samples)."""

    arrival: float
    stamp: float
    dofs: frozenset[str]


@dataclass
class Metrics:
    """Wall-clock figures per tick: the newest `keep` (None: all, for `--metrics FILE`)."""

    keep: int | None = RECENT_TICKS
    realtime: str = ""
    stale_ticks: int = 0
    lateness: deque[float] = field(init=False)
    """Tick start minus its reading's arrival (clocked: minus the wait's start if the reading was
    there before it, minus the wait's end if none came); in lock-step minus the arrival, s."""
    tick_start: deque[float] = field(init=False)
    """`time.monotonic()` at each tick's start (one per `lateness`): the system-wide clock, to
    set a late tick beside what other processes saw at that moment."""
    latency: deque[float] = field(init=False)
    """Reading arrival to command sent, s."""
    weights_delay: deque[float] = field(init=False)
    """Learner's publication to the first tick acting on those weights, s."""

    def __post_init__(self) -> None:
        self.lateness = deque(maxlen=self.keep)
        self.tick_start = deque(maxlen=self.keep)
        self.latency = deque(maxlen=self.keep)
        self.weights_delay = deque(maxlen=self.keep)

    def tick(self, start: float, lateness: float) -> None:
        self.tick_start.append(start)
        self.lateness.append(lateness)

    def summary(self) -> dict[str, object]:
        return {
            "tick_lateness": percentiles(self.lateness),
            "reading_to_command": percentiles(self.latency),
            "weights_publish_to_use": percentiles(self.weights_delay),
            "stale_ticks": self.stale_ticks,
            "realtime": self.realtime,
        }

    def dump(self, path: Path) -> None:
        data = {
            "summary": self.summary(),
            "lateness": list(self.lateness),
            "tick_start": list(self.tick_start),
            "latency": list(self.latency),
            "weights_delay": list(self.weights_delay),
        }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        tmp.replace(path)


class Daemon:
    """The tick and the Zenoh wiring: a Controller, its publishers and subscribers, admin and
    SIGHUP. A driver (`ClockedDriver`, `LockStepDriver`) decides when a tick runs."""

    def __init__(
        self,
        cfg: AppConfig,
        behaviour: Behaviour,
        session: zenoh.Session,
        metrics: Metrics,
        reload: Callable[[], AppConfig] | None = None,
    ) -> None:
        self.cfg = cfg
        self.loop = asyncio.get_running_loop()
        self.rejections = Rejections(log)
        """What the daemon refused before the controller saw it (any thread)."""
        self.ctl = Controller(cfg, behaviour, refused=self.rejections.snapshot)
        self.metrics = metrics
        self.reload = reload
        """Re-reads the config file (SIGHUP); None when there is no file."""
        self.last_reload = ""
        self.stopped = asyncio.Event()
        self.sample_period = cfg.sample_time / cfg.daemon.time_scale
        """Wall s between readings."""
        self.stale_since: float | None = None
        self.last_valid = 0.0
        """Arrival of the last reading a tick used."""
        self._plant_source: str | None = None
        """The source of the readings sensed (a new one counts its `seq` afresh)."""
        self.published: dict[str, float] = {}
        """Per DOF: when the weights swapped in since the last tick were published."""
        self._watchdog_ping = watchdog_interval()
        self._last_ping = 0.0
        robot = cfg.robot
        self.streams = {d: StreamId(robot, cfg.behavior, d) for d in self.ctl.learnt}
        self._cmd = bus.detected_publisher(session, behaviour.command_key)
        self._last_command: WireMessage | None = None
        self._last_payload: bytes | None = None
        """The last valid reading as it came (`rehearse`)."""
        self._specs = {
            d: bus.latest_publisher(session, stream_key(s, StreamTopic.SPEC))
            for d, s in self.streams.items()
        }
        for d, publisher in self._specs.items():
            publisher.put(encode(stream_spec(cfg, behaviour, d)))
        self._samples = {
            d: bus.stream_publisher(session, stream_key(s, StreamTopic.SAMPLES))
            for d, s in self.streams.items()
        }
        self._telemetry = {
            d: session.declare_publisher(stream_key(s, StreamTopic.TELEMETRY))
            for d, s in self.streams.items()
        }
        self.driver: ClockedDriver | LockStepDriver = (
            LockStepDriver(self) if cfg.daemon.lock_step else ClockedDriver(self)
        )
        self._declared: list[Any] = []
        """Zenoh entities to undeclare on close."""
        readings = behaviour.reading_key
        stale = cfg.daemon.stale_after * self.sample_period
        self.plant = Follower(need_token=False, silence=stale)
        """The plant the readings come from: another is heard only once it has gone."""
        self.learners = {d: Gate(Follower(need_token=True)) for d in self.streams}
        """Per DOF, the learner whose weights are used: another only once it has gone."""
        self._declared.append(watch(session, readings, feed(self.plant)))
        self._declared.append(
            session.declare_subscriber(readings, self._reading_callback(readings, behaviour))
        )
        for d, s in self.streams.items():
            key = stream_key(s, StreamTopic.WEIGHTS)
            self._declared.append(watch(session, key, feed(self.learners[d])))
            self._declared.append(bus.latest_subscriber(session, key, self._weights_callback(d)))
        self._declared.append(
            session.liveliness().declare_subscriber(
                alive_key(robot, "learner"), self._learner_callback, history=True
            )
        )
        self._declared.append(session.liveliness().declare_token(alive_key(robot, "daemon")))
        self._declared.append(
            session.declare_queryable(admin_pattern(robot, cfg.behavior), self._on_query)
        )

    # -- Zenoh's threads: decode, check, hand over -----------------------------------------

    def _reading_callback(self, key: str, behaviour: Behaviour) -> Callable[[zenoh.Sample], None]:
        reading_type = behaviour.reading_type
        topic = self.ctl.reading_topic

        def callback(sample: zenoh.Sample) -> None:
            """Zenoh's thread: another source than the followed plant's costs one look-up,
            and nothing reaches the loop but the followed plant's valid readings."""
            arrival = time.monotonic()
            source = source_of(sample)
            if not self.plant.admit(source, arrival)[0]:
                self.rejections.add(f"{topic}:foreign_source")
                return
            payload = sample.payload.to_bytes()
            try:
                reading = decode(key, payload, reading_type)
            except DecodeError as exc:
                self.rejections.add(f"{topic}:{exc.reason}", exc.detail)
                return
            self._last_payload = payload
            self.driver.arrived(reading, arrival, source)

        return callback

    def _weights_callback(self, dof: str) -> Callable[[zenoh.Sample], None]:
        key = stream_key(self.streams[dof], StreamTopic.WEIGHTS)
        config = self.ctl.learnt[dof].config

        def callback(sample: zenoh.Sample) -> None:
            """Zenoh's thread: only the followed learner's weights are decoded and checked."""
            age = bus.stamp_age(sample)

            def deliver(new: bool) -> None:
                try:
                    msg = decode(key, sample.payload.to_bytes(), Weights)
                    layers = check_weights(msg, config)
                except (DecodeError, WeightsRejected) as exc:
                    self.rejections.add(f"weights/{dof}:{exc.reason}", str(exc))
                    return
                published = time.monotonic() - (age or 0.0)
                self._threadsafe(
                    self.on_weights, dof, layers, msg.version, msg.stamp, published, new
                )

            source = source_of(sample)
            follower = self.learners[dof].follower

            def refuse() -> None:
                if not follower.has_token(source):  # a standby learner is no stranger
                    self.rejections.add(f"weights/{dof}:foreign_source")

            self.learners[dof].offer(source, time.monotonic(), deliver, refuse)

        return callback

    def _learner_callback(self, sample: zenoh.Sample) -> None:
        self._threadsafe(self._set_learner_alive, sample.kind == zenoh.SampleKind.PUT)

    def _threadsafe(self, fn: Callable[..., object], *args: object) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: shutting down
            self.loop.call_soon_threadsafe(fn, *args)

    # -- the loop's thread ----------------------------------------------------------------

    def _set_learner_alive(self, alive: bool) -> None:
        if alive != self.ctl.learner_alive:
            log.info("learner %s", "up" if alive else "gone: keeping the last good weights")
        self.ctl.set_learner_alive(alive)

    def _on_query(self, query: zenoh.Query) -> None:
        """Zenoh's thread: status and ε are the daemon's; the loop answers, this replies."""
        key = str(query.key_expr)
        try:
            req = admin.request(query)
        except DecodeError as exc:
            self.rejections.add(f"{key}:{exc.reason}", exc.detail)
            query.reply_err(str(exc).encode())
            return
        if req.command not in ("status", "epsilon"):
            return  # the learner's
        targets = admin.targets(query, self.streams.values(), req.command)
        if not targets:
            return
        done: concurrent.futures.Future[list[tuple[str, AdminReply]]] = concurrent.futures.Future()

        def on_loop() -> None:
            done.set_result(
                [(k, self._admin(req.command, req.value, sid.dof)) for sid, k in targets]
            )

        self._threadsafe(on_loop)
        try:
            replies = done.result(admin.QUERY_TIMEOUT_S)
        except concurrent.futures.TimeoutError:
            query.reply_err(b"daemon busy: no answer in time")
            return
        for reply_key, msg in replies:
            admin.reply(query, reply_key, msg)

    def _admin(self, command: str, value: float | None, dof: str) -> AdminReply:
        message = "daemon"
        if command == "epsilon" and value is not None:
            old = self.ctl.set_epsilon(dof, value)
            log.info("%s: epsilon %g -> %g (admin)", dof, old, value)
            message = f"epsilon {old:g} -> {value:g}"
        return AdminReply(ok=True, message=message, status=self.status(dof))

    def status(self, dof: str) -> dict[str, bool | int | float | str | None]:
        slot = self.ctl.learnt[dof]
        return {
            "role": "daemon",
            "pid": os.getpid(),
            "stream": dof,
            "tick": self.ctl.tick,
            "epsilon": slot.epsilon,
            "weights_version": slot.version,
            "learner_alive": self.ctl.learner_alive,
            "stale": self.stale_since is not None,
            "samples_published": slot.seq,
            "rejections": ", ".join(f"{k}={v}" for k, v in self.ctl.rejection_counts().items()),
            "last_reload": self.last_reload,
        }

    def on_sighup(self) -> None:
        """Re-read the config; take over the live fields, say which changed."""
        if self.reload is None:
            log.warning("SIGHUP: no config file to reload")
            return
        notify(reloading=True)
        try:
            new = self.reload()
        except ValueError as exc:
            log.error("SIGHUP: config not reloaded: %s", exc)
            notify(ready=True, status=f"reload failed: {exc}")
            return
        merged, applied, ignored = live_update(self.cfg, new, self.ctl.behaviour)
        self.ctl.reconfigure(merged, applied)
        self.cfg = merged
        self.last_reload = "; ".join(map(str, applied)) or "nothing changed live"
        log.info("SIGHUP: %s", self.last_reload)
        if ignored:
            log.warning("SIGHUP: changed but needs a restart: %s", ", ".join(ignored))
        notify(ready=True, status=f"reloaded: {self.last_reload}")

    def on_weights(
        self,
        dof: str,
        layers: Layers,
        version: int,
        stamp: float,
        published: float,
        new_learner: bool = False,
    ) -> None:
        if new_learner:
            log.info("%s: following a new learner (its versions count afresh)", dof)
            self.ctl.new_learner(dof)
        if not self.ctl.install_weights(dof, layers, version, stamp):
            return
        self.published.setdefault(dof, published)
        self.driver.weights_installed()

    # -- the tick, in two halves (the driver runs them) -------------------------------------

    def sense(self, reading: Any, arrival: float, source: str) -> dict[str, LearningSample] | None:
        """Phases 1-2 on a new, valid reading: its samples; None if it is not one."""
        if self.stale_since is not None or source != self._plant_source:
            self.ctl.plant_restarted()  # another (or a restarted) plant counts from 0 again
            self._plant_source = source
        elif reading.seq < self.ctl.last_seq:
            self.rejections.add(f"{self.ctl.reading_topic}:replayed")
            return None
        if not self.ctl.accept(reading):
            return None
        self.last_valid = arrival
        if self.stale_since is not None:
            log.info("readings back after %.2f s", time.monotonic() - self.stale_since)
            self.stale_since = None
        return self.ctl.sense(reading)

    def publish(self, samples: dict[str, LearningSample]) -> None:
        for dof, sample in samples.items():
            self._samples[dof].put(encode(sample))

    def act(self, arrival: float) -> Decision:
        """Phase 4: act and send the command. The caller publishes the decision's telemetry
        (`publish_telemetry`), on the loop's thread, once nothing of the tick waits for it."""
        decision = self.ctl.act(time.monotonic() - arrival)
        self._send(decision)
        now = time.monotonic()
        self.metrics.latency.append(now - arrival)
        for published in self.published.values():
            self.metrics.weights_delay.append(now - published)
        self.published.clear()
        return decision

    def stale(self, lateness: float) -> None:
        """No valid reading for `stale_after` sample times: stop the robot, say why."""
        waited = self.cfg.daemon.stale_after * self.cfg.sample_time
        reason = f"no valid sensor reading for {waited:.2f} s (sim): zero set-points, no samples"
        if self.stale_since is None:
            self.stale_since = time.monotonic()
            log.warning("%s", reason)
        last = self.ctl.reading
        decision = self.ctl.stale(last.stamp if last else 0.0, lateness, reason)
        self._send(decision)
        self.publish_telemetry(decision)
        self.metrics.stale_ticks += 1

    def _send(self, decision: Decision) -> None:
        self._last_command = decision.command
        self._cmd.put(encode(decision.command))

    def rehearse(self) -> None:
        """The tick's pure work on the last valid reading, its result dropped: decode, then
        `Controller.rehearse` (checks, a sample, each network's forward pass and ε-greedy
        choice, a command), the last command's encoding. Run just before a reading is due, it
        brings that code and data back into the caches."""
        if self._last_payload is None:
            return
        behaviour = self.ctl.behaviour
        reading = decode(behaviour.reading_key, self._last_payload, behaviour.reading_type)
        self.ctl.rehearse(reading)
        if self._last_command is not None:
            encode(self._last_command)

    def publish_telemetry(self, decision: Decision) -> None:
        for dof, t in decision.telemetry.items():
            self._telemetry[dof].put(encode(t))
        now = time.monotonic()
        for gate in self.learners.values():
            gate.expire(now)
        if self._watchdog_ping is not None and now - self._last_ping >= self._watchdog_ping:
            notify(watchdog=True)
            self._last_ping = now

    def close(self) -> None:
        self.driver.close()
        publishers = [self._cmd, *self._specs.values(), *self._samples.values()]
        for d in [*self._declared, *publishers, *self._telemetry.values()]:
            d.undeclare()


class ClockedDriver:
    """Real and scaled time: one tick per period on the daemon's clock (`sonqld.clock`).

    The loop sleeps (`loop.call_at`, its timer set `LOOP_TIMER_RESOLUTION` early) until `spin`
    before the expected arrival, so Zenoh's callbacks are served meanwhile, then parks in the
    tick, blocked on an event (the GIL released), at most `wait` past the expected arrival.
    While it is parked nothing else touches the daemon's state, so the reading's own Zenoh
    thread, which has just decoded it, runs the tick there and then (`arrived`): sense, act,
    command, samples, with no hand-over between threads before the command. The loop's thread
    then wakes, publishes the telemetry once the tick and its next timer are done, and
    schedules the next tick. `rehearse` before the expected arrival, the parked loop runs the
    tick's pure work once (`Daemon.rehearse`), so that the tick finds its code and data warm.
    If the reading is not there when the wait ends, the loop's thread ticks on the newest one
    itself, or on none. A tick with no new reading does nothing; `stale_after` sample times
    without one is stale. A reading outside any tick's wait gets a tick of its own on the loop
    at once; if it came in the half period before its tick's timer fired, that timer's tick
    does not wait for another.
    """

    def __init__(self, daemon: Daemon) -> None:
        self.d = daemon
        rt = daemon.cfg.daemon.realtime
        self.clock = TickClock(daemon.sample_period, rt.spin, rt.wait)
        self._rehearse = min(rt.rehearse, rt.spin)
        self._latest: tuple[Any, float, str] | None = None
        """Newest decoded reading (reading, arrival, source): written by Zenoh's thread."""
        self._used: tuple[Any, float, str] | None = None
        self._arrived = threading.Event()
        """Set by Zenoh's thread after each new reading: ends the tick's wait for it."""
        self._window = threading.Lock()
        """Held by the thread that runs a parked tick, and by the loop's to open and close it."""
        self._waiting = False
        """A tick is parked, waiting for its reading (read by Zenoh's thread)."""
        self._waited_from = -math.inf
        """When the parked tick stopped sleeping: its lateness counts from there at most."""
        self._ran: _TickRun | None = None
        """The parked tick, run on Zenoh's thread."""
        self._timer: asyncio.TimerHandle | None = None

    def arrived(self, reading: Any, arrival: float, source: str) -> None:
        """Zenoh's thread: the newest reading; the parked tick runs on it here."""
        latest = self._latest = (reading, arrival, source)  # one reference swap: atomic
        if self._waiting and self._window.acquire(blocking=False):
            try:
                if self._waiting and self._ran is None:  # the loop's thread is still parked
                    self._ran = self._run(latest)
            finally:
                self._window.release()
        self._arrived.set()
        if not self.clock.started:
            self.d._threadsafe(self._start, arrival)
        elif not self._waiting:  # outside its tick's wait: tick on it as soon as possible
            self.d._threadsafe(self._late_tick)

    def _run(self, latest: tuple[Any, float, str]) -> _TickRun:
        start = time.monotonic()
        try:
            return _TickRun(start, self._tick_on(latest, start, self._waited_from), None)
        except Exception as exc:  # raised again on the loop's thread, as if it had run there
            return _TickRun(start, None, exc)

    def weights_installed(self) -> None:
        """Clocked ticks never wait for weights."""

    def _start(self, arrival: float) -> None:
        if self.clock.started:
            return
        self.d.last_valid = arrival
        self._schedule(self.clock.start(arrival))

    def _schedule(self, expected: float) -> None:
        wake = self.clock.wake(expected) - LOOP_TIMER_RESOLUTION
        self._timer = self.d.loop.call_at(wake, self._tick, expected)

    def _tick(self, expected: float) -> None:
        """Wait for the reading expected now (ticked on by Zenoh's thread if it comes), else
        tick on the newest one; publish the telemetry later, schedule the next tick. A reading
        that came before this timer fired has had its tick already (`_late_tick`): no wait."""
        latest = self._latest
        served = (
            latest is not None
            and latest is self._used
            and latest[1] >= expected - self.clock.period / 2
        )
        start = time.monotonic() if served else self._wait_and_tick(expected)
        if start - self.d.last_valid >= self.d.cfg.daemon.stale_after * self.clock.period:
            self.d.stale(time.monotonic() - expected)
        self._schedule(self.clock.advance(time.monotonic()))

    def _wait_and_tick(self, expected: float) -> float:
        """The parked tick: wait, rehearse, tick (here or on Zenoh's thread); when it started."""
        limit = self.clock.limit(expected)
        with self._window:
            self._ran = None
            self._waited_from = self.clock.wake(expected)
            self._waiting = True
        rehearse_at = expected - self._rehearse if self._rehearse > 0.0 else math.inf
        while self._ran is None and ((latest := self._latest) is None or latest is self._used):
            now = time.monotonic()
            if now >= rehearse_at:  # once; the lock keeps the real tick out meanwhile (a
                rehearse_at = math.inf  # reading that comes then is ticked on right after)
                with self._window:
                    if self._ran is None and self._latest is self._used:  # still nothing came
                        self.d.rehearse()
                continue
            remaining = min(limit, rehearse_at) - now
            if remaining <= 0:
                break
            self._arrived.wait(remaining)
            self._arrived.clear()
        with self._window:  # a tick running on Zenoh's thread ends first
            self._waiting = False
            ran = self._ran
        if ran is None:
            latest = self._latest  # one that came as the wait ended got no late tick: use it now
            ran = _TickRun(time.monotonic(), None, None)
            if latest is not None and latest is not self._used:
                ran = ran._replace(decision=self._tick_on(latest, ran.start, self._waited_from))
            else:
                self.d.metrics.tick(ran.start, ran.start - limit)
        elif ran.error is not None:
            raise ran.error
        elif self._latest is not self._used:  # came while Zenoh's thread ticked
            self.d.loop.call_soon(self._late_tick)
        if ran.decision is not None:
            self.d.loop.call_soon(self.d.publish_telemetry, ran.decision)
        return ran.start

    def _late_tick(self) -> None:
        """A reading that came while no tick waited (late, or early): use it now."""
        latest = self._latest
        if latest is not None and latest is not self._used:
            decision = self._tick_on(latest, time.monotonic(), -math.inf)
            if decision is not None:
                self.d.loop.call_soon(self.d.publish_telemetry, decision)

    def _tick_on(
        self, latest: tuple[Any, float, str], start: float, waited_from: float
    ) -> Decision | None:
        """Tick on `latest`; lateness from its arrival, or from when the wait began if later.
        The command goes first: the samples are not on the latency path. None: no new valid
        reading, no decision."""
        self._used = latest
        reading, arrival, source = latest
        self.d.metrics.tick(start, start - max(arrival, waited_from))
        self.clock.follow(arrival)
        samples = self.d.sense(reading, arrival, source)
        if samples is None:
            return None
        decision = self.d.act(arrival)
        self.d.publish(samples)
        return decision

    def close(self) -> None:
        if self._timer is not None:
            self._timer.cancel()


class _TickRun(NamedTuple):
    """A clocked tick's outcome: when it started, its decision, what it raised."""

    start: float
    decision: Decision | None
    error: Exception | None


class LockStepDriver:
    """Lock-step (tests, benchmarks): the readings drive the ticks, one per reading, and each
    tick waits between its halves for the weights trained on its samples, at most
    `lock_step_timeout`. `stale_after` sample times without a reading, on a timer, is stale."""

    def __init__(self, daemon: Daemon) -> None:
        self.d = daemon
        self._pending: _PendingTick | None = None
        self._timeout: asyncio.TimerHandle | None = None
        self._watchdog: asyncio.TimerHandle | None = None

    def arrived(self, reading: Any, arrival: float, source: str) -> None:
        """Zenoh's thread: every reading goes to the loop, in order."""
        self.d._threadsafe(self._on_reading, reading, arrival, source)

    def _on_reading(self, reading: Any, arrival: float, source: str) -> None:
        if self._pending is not None:
            return
        start = time.monotonic()
        samples = self.d.sense(reading, arrival, source)
        if samples is None:
            return
        self.d.publish(samples)
        self.d.metrics.tick(start, start - arrival)
        pending = self._pending = _PendingTick(arrival, reading.stamp, frozenset(samples))
        if not self.d.ctl.weights_cover(pending.stamp, pending.dofs):
            self._disarm_watchdog()
            timeout = self.d.cfg.daemon.lock_step_timeout
            self._timeout = self.d.loop.call_later(timeout, self._finish)
            return
        self._finish()

    def weights_installed(self) -> None:
        pending = self._pending
        if pending is not None and self.d.ctl.weights_cover(pending.stamp, pending.dofs):
            self._finish()

    def _finish(self) -> None:
        assert self._pending is not None
        arrival = self._pending.arrival
        self._pending = None
        if self._timeout is not None:
            self._timeout.cancel()
            self._timeout = None
        self.d.publish_telemetry(self.d.act(arrival))
        self._arm_watchdog(self.d.cfg.daemon.stale_after * self.d.sample_period)

    def _arm_watchdog(self, delay: float) -> None:
        self._disarm_watchdog()
        due = self.d.loop.time() + delay
        self._watchdog = self.d.loop.call_later(delay, self._on_stale, due)

    def _disarm_watchdog(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None

    def _on_stale(self, due: float) -> None:
        self.d.stale(self.d.loop.time() - due)
        self._arm_watchdog(self.d.sample_period)

    def close(self) -> None:
        self._disarm_watchdog()
        if self._timeout is not None:
            self._timeout.cancel()


async def serve(
    cfg: AppConfig,
    metrics_path: Path | None = None,
    reload: Callable[[], AppConfig] | None = None,
) -> int:
    """Run the daemon until SIGTERM/SIGINT; SIGHUP calls `reload` and applies what it can."""
    behaviour = cfg.behaviour()  # checked by the CLI before: here it cannot fail
    granted, note = apply_realtime(cfg.daemon.realtime)
    (log.info if granted else log.warning)("real-time: %s", note)
    metrics = Metrics(keep=None if metrics_path else RECENT_TICKS, realtime=note)
    loop = asyncio.get_running_loop()
    session = bus.open_session(cfg.zenoh)
    try:
        daemon = Daemon(cfg, behaviour, session, metrics, reload)
        loop.add_signal_handler(signal.SIGTERM, daemon.stopped.set)
        loop.add_signal_handler(signal.SIGINT, daemon.stopped.set)
        loop.add_signal_handler(signal.SIGHUP, daemon.on_sighup)
        learnt = ", ".join(daemon.ctl.learnt) or "nothing"
        log.info("daemon %s up, learning %s", cfg.robot, learnt)
        notify(ready=True, status=f"learning {learnt}; real-time: {note}")
        await daemon.stopped.wait()
        notify(stopping=True)
        daemon.close()
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            loop.remove_signal_handler(sig)
        session.close()
    if metrics_path is not None:
        metrics.dump(metrics_path)
    log.info("daemon down: %s", json.dumps(metrics.summary()))
    return 0
