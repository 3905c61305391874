"""`sonqld run`: the asyncio control daemon, a thin Zenoh adapter around `control.Controller`.

In real and scaled time the daemon ticks once per period on its own clock: reading k is
expected at t0 + k · period (period = sample_time / time_scale), the phase t0 following the
plant's readings. The loop sleeps (`loop.call_at`) until `spin` before the expected arrival,
so Zenoh's callbacks are served meanwhile, then blocks on an event (the GIL released, so
Zenoh's thread can decode) until the reading is there, at most `wait` past its expected
arrival: the tick starts within tens of µs of the reading at SCHED_FIFO, on time even when
the plant's frame is late. A reading is decoded on Zenoh's thread into a latest-value slot
(no hand-over per reading); the tick senses the newest one, publishes the learning samples,
acts and publishes the command, then the telemetry. A tick with no new reading does nothing;
two sample times without one is stale.
In lock-step the readings drive the ticks (one per reading), and each tick waits between its
halves for the weights trained on its sample, with a time-out (tests, benchmarks). Nothing
on the real-time path waits on the learner, the disk or the dashboard: weights are decoded
and checked on Zenoh's thread and swapped in by the loop between ticks. From the first
reading on, two sample times without a valid reading give a zero-velocity command and
`stale_sensor` telemetry (on the clock's ticks when clocked, on a timer in lock-step).

Admin queries (`.../admin/status`, `.../admin/epsilon`) are answered from the loop's thread;
SIGHUP re-reads the config file and takes over ε and the reward regions (appconfig.LIVE_FIELDS).
Bad input on any subscribed key is counted per key and reason (sonqld.rejections) and shows
in every telemetry message.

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
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import zenoh

from schemas import (
    AdminReply,
    DecodeError,
    StreamId,
    StreamSpec,
    StreamTopic,
    Weights,
    admin_pattern,
    alive_key,
    decode,
    encode,
    stream_key,
)
from sonqld import admin, bus
from sonqld.appconfig import AppConfig, RealtimeConfig, live_update
from sonqld.contract import Behaviour
from sonqld.control import Controller, Decision, WeightsRejected, check_weights
from sonqld.core import Layers
from sonqld.rejections import Rejections
from sonqld.sdnotify import notify, watchdog_interval

log = logging.getLogger("sonqld.daemon")

_POLICIES = {"fifo": "SCHED_FIFO", "rr": "SCHED_RR"}
_MCL_CURRENT_FUTURE = 3


def apply_realtime(rt: RealtimeConfig) -> tuple[bool, str]:
    """Real-time scheduling for this thread and those it starts; (granted, what happened)."""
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
    """What the stream of `dof` learns, for the learners (`schemas.StreamSpec`)."""
    spec = behaviour.dofs[dof]
    return StreamSpec(
        kind=cfg.kind or cfg.behavior,
        sample_time=cfg.sample_time,
        state_names=list(spec.state_names),
        action_unit=spec.action_unit,
        sonql=cfg.sonql(behaviour, dof).model_dump(mode="json"),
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
    """The loop-side state: a Controller, its publishers and the tick in progress."""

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
        self.ctl = Controller(cfg, behaviour)
        self.metrics = metrics
        self.rejections = Rejections(log, self.ctl.rejections)
        self.reload = reload
        """Re-reads the config file (SIGHUP); None when there is no file."""
        self.last_reload = ""
        self.stopped = asyncio.Event()
        robot = cfg.robot
        self.streams = {d: StreamId(robot, cfg.behavior, d) for d in self.ctl.learnt}
        self._cmd = session.declare_publisher(behaviour.command_key)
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
        self._pending: _PendingTick | None = None
        self._pending_timer: asyncio.TimerHandle | None = None
        self._watchdog: asyncio.TimerHandle | None = None
        self._published: dict[str, float] = {}
        """Per DOF: when the weights swapped in since the last tick were published."""
        self._stale_since: float | None = None
        self._sample_period = cfg.sample_time / cfg.daemon.time_scale
        self._clocked = not cfg.daemon.lock_step
        """Ticks on the daemon's own clock (real/scaled time), not on each reading."""
        self._latest: tuple[Any, float, str] | None = None
        """Newest decoded reading (reading, arrival, source): written by Zenoh's thread."""
        self._used: tuple[Any, float, str] | None = None
        self._arrived = threading.Event()
        """Set by Zenoh's thread after each new reading: ends the tick's wait for it."""
        self._waiting = False
        """A tick is waiting for its reading (read by Zenoh's thread)."""
        rt = cfg.daemon.realtime
        self._wait = min(rt.wait, max(self._sample_period / 2 - rt.spin, 0.0))
        """Wall s past the expected arrival a tick waits: the loop stays free half a period."""
        self._t0: float | None = None
        self._k = 0
        self.phase_jumps = 0
        """Readings outside their tick's wait: each moved the clock by a quarter of its error."""
        self._tick_timer: asyncio.TimerHandle | None = None
        self._last_valid = 0.0
        """Arrival of the last reading a tick used (the clock's stale test)."""
        self.missed_deadlines = 0
        """Deadlines skipped because a tick ran past the next one."""
        self._watchdog_ping = watchdog_interval()
        self._last_ping = 0.0
        self._declared: list[Any] = []
        """Zenoh entities to undeclare on close."""
        readings = behaviour.reading_key
        self._declared.append(
            session.declare_subscriber(readings, self._reading_callback(readings, behaviour))
        )
        for d, s in self.streams.items():
            key = stream_key(s, StreamTopic.WEIGHTS)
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
            arrival = time.monotonic()
            info = sample.source_info
            source = str(info.source_id) if info is not None and info.source_id else ""
            try:
                reading = decode(key, sample.payload.to_bytes(), reading_type)
            except DecodeError as exc:
                self._threadsafe(self._reject, f"{topic}:{exc.reason}")
                return
            if self._clocked:
                self._latest = (reading, arrival, source)  # one reference swap: atomic
                self._arrived.set()
                if self._t0 is None:
                    self._threadsafe(self._start_clock, arrival)
                elif not self._waiting:  # outside its tick's wait: tick on it as soon as possible
                    self._threadsafe(self._late_tick)
                return
            self._threadsafe(self.on_reading, reading, arrival, source)

        return callback

    def _weights_callback(self, dof: str) -> Callable[[zenoh.Sample], None]:
        key = stream_key(self.streams[dof], StreamTopic.WEIGHTS)
        config = self.ctl.learnt[dof].config

        def callback(sample: zenoh.Sample) -> None:
            age = bus.stamp_age(sample)
            try:
                msg = decode(key, sample.payload.to_bytes(), Weights)
                layers = check_weights(msg, config)
            except (DecodeError, WeightsRejected) as exc:
                self._threadsafe(self._reject, f"weights/{dof}:{exc.reason}")
                return
            published = time.monotonic() - (age or 0.0)
            self._threadsafe(self.on_weights, dof, layers, msg.version, msg.stamp, published)

        return callback

    def _learner_callback(self, sample: zenoh.Sample) -> None:
        self._threadsafe(self._set_learner_alive, sample.kind == zenoh.SampleKind.PUT)

    def _threadsafe(self, fn: Callable[..., object], *args: object) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: shutting down
            self.loop.call_soon_threadsafe(fn, *args)

    # -- the loop's thread ----------------------------------------------------------------

    def _reject(self, reason: str) -> None:
        self.rejections.add(reason)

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
            self._threadsafe(self._reject, f"{key}:{exc.reason}")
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
            "stale": self._stale_since is not None,
            "samples_published": slot.seq,
            "rejections": self.rejections.summary(),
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
        merged, applied, ignored = live_update(self.cfg, new, self.ctl.behaviour.live_settings)
        self.ctl.reconfigure(merged, applied)
        self.cfg = merged
        self.last_reload = "; ".join(map(str, applied)) or "nothing changed live"
        log.info("SIGHUP: %s", self.last_reload)
        if ignored:
            log.warning("SIGHUP: changed but needs a restart: %s", ", ".join(ignored))
        notify(ready=True, status=f"reloaded: {self.last_reload}")

    def on_weights(
        self, dof: str, layers: Layers, version: int, stamp: float, published: float
    ) -> None:
        if not self.ctl.install_weights(dof, layers, version, stamp):
            return
        self._published.setdefault(dof, published)
        pending = self._pending
        if pending is not None and self.ctl.weights_cover(pending.stamp, pending.dofs):
            self._finish()

    def on_reading(self, reading: Any, arrival: float, source: str = "") -> None:
        if self._stale_since is not None:
            self.ctl.plant_restarted()  # the plant was gone: a restarted one counts from 0 again
        elif reading.seq < self.ctl.last_seq:
            self._reject(f"{self.ctl.reading_topic}:replayed")
            return
        if self._pending is not None or not self.ctl.accept(reading):
            return
        start = time.monotonic()
        self._last_valid = arrival
        if self._stale_since is not None:
            log.info("sensor readings back after %.2f s", start - self._stale_since)
            self._stale_since = None
        samples = self.ctl.sense(reading)
        if self._clocked:  # command first: the samples are not on the latency path
            self._pending = _PendingTick(arrival, reading.stamp, frozenset(samples))
            self._finish()
            for dof, s in samples.items():
                self._samples[dof].put(encode(s))
            return
        for dof, s in samples.items():
            self._samples[dof].put(encode(s))
        self.metrics.tick(start, start - arrival)
        pending = self._pending = _PendingTick(arrival, reading.stamp, frozenset(samples))
        if self.cfg.daemon.lock_step and not self.ctl.weights_cover(pending.stamp, pending.dofs):
            self._disarm_watchdog()
            self._pending_timer = self.loop.call_later(
                self.cfg.daemon.lock_step_timeout, self._finish
            )
            return
        self._finish()

    def _finish(self) -> None:
        """Second half of a tick: act, command, then telemetry (off the critical path)."""
        assert self._pending is not None
        arrival = self._pending.arrival
        self._pending = None
        if self._pending_timer is not None:
            self._pending_timer.cancel()
            self._pending_timer = None
        decision = self.ctl.act(time.monotonic() - arrival)
        self._send(decision)
        now = time.monotonic()
        self.metrics.latency.append(now - arrival)
        for published in self._published.values():
            self.metrics.weights_delay.append(now - published)
        self._published.clear()
        self._publish_telemetry(decision)
        if not self._clocked:
            self._arm_watchdog(self.cfg.daemon.stale_after * self._sample_period)

    def _send(self, decision: Decision) -> None:
        self._cmd.put(encode(decision.command))

    def _publish_telemetry(self, decision: Decision) -> None:
        for dof, t in decision.telemetry.items():
            self._telemetry[dof].put(encode(t))
        now = time.monotonic()
        if self._watchdog_ping is not None and now - self._last_ping >= self._watchdog_ping:
            notify(watchdog=True)
            self._last_ping = now

    # -- the clock (real and scaled time) ------------------------------------------------

    def _start_clock(self, arrival: float) -> None:
        """First reading: it is reading 0, the next ones are expected a period apart."""
        if self._t0 is not None:
            return
        self._t0 = arrival
        self._last_valid = arrival
        self._k = 0
        self._schedule(self._t0)

    def _schedule(self, expected: float) -> None:
        wake = expected - self.cfg.daemon.realtime.spin
        self._tick_timer = self.loop.call_at(wake, self._clock_tick, expected)

    def _clock_tick(self, expected: float) -> None:
        """Wait for the reading expected now, tick on the newest one, schedule the next tick."""
        limit = expected + self._wait
        self._waiting = True
        while (latest := self._latest) is None or latest is self._used:
            remaining = limit - time.monotonic()
            if remaining <= 0:
                break
            self._arrived.wait(remaining)
            self._arrived.clear()
        self._waiting = False
        latest = self._latest  # one that came as the wait ended got no late tick: use it now
        start = time.monotonic()
        assert self._t0 is not None
        period = self._sample_period
        if latest is not None and latest is not self._used:
            self._tick_on(latest, start, expected - self.cfg.daemon.realtime.spin)
        else:
            self.metrics.tick(start, start - limit)
        if start - self._last_valid >= self.cfg.daemon.stale_after * period:
            self._on_stale(expected, rearm=False)
        self._k += 1
        nxt = self._t0 + self._k * period
        now = time.monotonic()
        if nxt + self._wait <= now:  # the tick overran whole periods: skip them, never burst
            skipped = int((now - nxt - self._wait) // period) + 1
            self.missed_deadlines += skipped
            self._k += skipped
            nxt = self._t0 + self._k * period
        self._schedule(nxt)

    def _late_tick(self) -> None:
        """A reading that came while no tick waited (late, or early): use it now."""
        latest = self._latest
        if latest is not None and latest is not self._used:
            self._tick_on(latest, time.monotonic(), -math.inf)

    def _tick_on(self, latest: tuple[Any, float, str], start: float, waited_from: float) -> None:
        """Tick on `latest`; lateness from its arrival, or from when the wait began if later."""
        self._used = latest
        self.metrics.tick(start, start - max(latest[1], waited_from))
        self._follow_phase(latest[1])
        self.on_reading(*latest)

    def _follow_phase(self, arrival: float) -> None:
        """Keep the expected arrivals on the readings' actual ones.

        Plant and daemon count the same period, so only the phase is unknown, and it drifts
        only between machines or with the plant's jitter. The clock follows each arrival's
        distance to the nearest expected one with gain 1/16 (one jittery frame moves it
        little), 1/4 when the reading fell outside its tick's wait (a new plant, another phase).
        """
        assert self._t0 is not None
        period, spin = self._sample_period, self.cfg.daemon.realtime.spin
        error = arrival - self._t0
        error -= round(error / period) * period
        if -spin <= error <= self._wait:
            self._t0 += error / 16.0
        else:
            self._t0 += error / 4.0
            self.phase_jumps += 1

    def _arm_watchdog(self, delay: float) -> None:
        self._disarm_watchdog()
        self._watchdog = self.loop.call_later(delay, self._on_stale, self.loop.time() + delay)

    def _disarm_watchdog(self) -> None:
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None

    def _on_stale(self, due: float, rearm: bool = True) -> None:
        """No valid reading for `stale_after` sample times: stop the robot, say why."""
        now = time.monotonic()
        waited = self.cfg.daemon.stale_after * self.cfg.sample_time
        reason = f"no valid sensor reading for {waited:.2f} s (sim): zero velocity, no samples"
        if self._stale_since is None:
            self._stale_since = now
            log.warning("%s", reason)
        last = self.ctl.reading
        decision = self.ctl.stale(last.stamp if last else 0.0, self.loop.time() - due, reason)
        self._send(decision)
        self._publish_telemetry(decision)
        self.metrics.stale_ticks += 1
        if rearm:
            self._arm_watchdog(self._sample_period)

    def close(self) -> None:
        self._disarm_watchdog()
        if self._tick_timer is not None:
            self._tick_timer.cancel()
        publishers = [self._cmd, *self._specs.values(), *self._samples.values()]
        for d in [*self._declared, *publishers, *self._telemetry.values()]:
            d.undeclare()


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
