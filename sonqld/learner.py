"""`sonqld learn`: the learner process, a thin Zenoh adapter around `learning.StreamLearner`.

It subscribes to the samples key expression (wildcards serve several DOFs and robots), keeps
one database and network per stream it hears (`pool = "robot"`), or per behaviour and DOF
across the robots that learn it with the same settings (`pool = "fleet"`: shared learning,
the weights going to each of them), and sweeps them in its main thread:
- free-running (default): one sweep per stream round-robin, as fast as the CPU the control
  loop leaves allows; weights at once after a stream's first sweep, then no more often than
  `publish_period`;
- K sweeps per sample (`sweeps_per_sample = K`): exactly K sweeps after each sample, so the
  learning does not depend on the machine's speed or load; weights at once after the first
  sample, then no more often than `publish_period` (0 in `sonqld demo --lock-step`: after every
  sample, which the lock-step daemon waits for).
Zenoh's callbacks only decode and queue. Stats go out every `stats_period`.

Persistence and recovery: every `checkpoint_period`, on SIGTERM and on the admin `checkpoint`
command the whole state (each stream's database, weights, averages, random generator,
counters, weights version and the last sample seq per publisher) goes to a generational
CheckpointStore; a restart resumes from the newest generation that verifies. Samples come
through an advanced subscriber with history and recovery from the daemon's publisher cache,
so what was published while the learner was down arrives on (re)connect; seq dedupes it
against the checkpoint, and a gap the cache could not fill counts as `samples_missed`.
Admin queries (status, checkpoint, pause, resume) and SIGHUP reloads run on the main thread,
between sweeps.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import torch
import zenoh

from schemas import (
    AdminReply,
    AdminRequest,
    DecodeError,
    InvalidKeyError,
    LearningSample,
    StreamId,
    StreamSpec,
    StreamTopic,
    alive_key,
    decode,
    encode,
    parse_stream_key,
    stream_key,
    stream_pattern,
)
from sonqld import admin, bus, identity
from sonqld.appconfig import AppConfig, live_update
from sonqld.checkpoint import CheckpointStore, NoValidCheckpointError
from sonqld.core import LearningSettings, SONQLConfig, sonql
from sonqld.core.returns import NStepFolder
from sonqld.identity import Follower, Gate, source_of
from sonqld.learning import Feed, StreamLearner, pool_key, stream_seed
from sonqld.rejections import Rejections
from sonqld.sdnotify import notify, watchdog_interval

log = logging.getLogger("sonqld.learner")


@dataclass
class _Stream:
    """One robot's stream: where its weights and stats go, and the learning it feeds."""

    sid: StreamId
    learning: _Learning
    weights: zenoh.ext.AdvancedPublisher
    stats: zenoh.Publisher

    @property
    def feed(self) -> str:
        """Its feed into the learning's database: its robot in a pool, else the only one."""
        return self.sid.robot if self.learning.pooled else ""


@dataclass
class _Learning:
    """A database and network that is swept: one stream's, or a fleet's pool."""

    learner: StreamLearner
    pooled: bool
    streams: dict[str, _Stream] = field(default_factory=dict)
    """The streams that feed it (samples key → stream), in the order first heard."""
    last_publish: float | None = None
    """When weights last went out (monotonic); None before the first publication."""
    sweeps: int = 0
    """Sweeps since the last stats."""
    unpublished: bool = False
    """Swept since the weights last went out."""
    paused: bool = False
    """Admin `pause`: samples are still stored, but no sweeps and no weights."""


@dataclass
class _AdminCall:
    """An admin request handed from Zenoh's thread to the main loop, and its replies."""

    request: AdminRequest
    targets: list[tuple[StreamId, str]]
    replies: list[tuple[str, AdminReply]] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)


@dataclass
class Learner:
    """The learner's state; `run` is its main loop."""

    cfg: AppConfig
    session: zenoh.Session
    stop: threading.Event = field(default_factory=threading.Event)
    inbox: deque[tuple[str, str, LearningSample]] = field(default_factory=deque)
    """(key, Zenoh source id, sample) as decoded on Zenoh's thread."""
    spec_inbox: deque[tuple[str, SONQLConfig]] = field(default_factory=deque)
    """(samples key, the stream's config) from the daemons' specs, decoded on Zenoh's thread."""
    specs: dict[str, SONQLConfig] = field(default_factory=dict)
    """Per samples key, the config its daemon last published."""
    waiting: dict[str, deque[tuple[str, LearningSample]]] = field(default_factory=dict)
    """Samples of a stream whose spec has not come yet, (source, sample), oldest first."""
    daemons: dict[str, Gate] = field(default_factory=dict)
    """Per stream (`sonql/R/B/D`), the daemon listened to (`sonqld.identity`)."""
    wake: threading.Event = field(default_factory=threading.Event)
    streams: dict[str, _Stream] = field(default_factory=dict)
    """Per samples key, the stream (several share a learning in a pool)."""
    rejections: Rejections = field(default_factory=lambda: Rejections(log))
    tokens: dict[str, zenoh.LivelinessToken] = field(default_factory=dict)
    store: CheckpointStore | None = None
    checkpoint_path: Path | None = None
    """The last generation written or restored."""
    zenoh_misses: int = 0
    """Samples Zenoh reported lost for good (the publisher's cache had dropped them)."""
    admin_calls: deque[_AdminCall] = field(default_factory=deque)
    reload: Callable[[], AppConfig] | None = None
    """Re-reads the config file (SIGHUP); None when there is no file."""
    reload_due: bool = False
    last_reload: str = ""

    def pattern(self) -> str:
        c = self.cfg
        return c.learner.streams or stream_pattern(
            StreamTopic.SAMPLES, robot=c.robot, behavior=c.behavior
        )

    def daemon(self, key: str) -> Gate:
        """The gate of the daemon that feeds the stream of `key` (its samples or spec: one
        daemon per stream)."""
        stream = key.rsplit("/", 1)[0]
        gate = self.daemons.get(stream)
        if gate is None:  # setdefault: Zenoh's threads and the main one may race here
            gate = self.daemons.setdefault(stream, Gate(Follower(need_token=True)))
        return gate

    def on_token(self, key: str, source: str, token: str, alive: bool) -> None:
        """Zenoh's thread: a daemon's samples or spec publisher appeared or went."""
        gate = self.daemon(key)
        (gate.up if alive else gate.gone)(source, token)

    def _refuser(self, key: str) -> Callable[[], None]:
        return lambda: self.rejections.add(f"{key}:foreign_source")

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: the followed daemon's samples are decoded and queued (deque
        appends are atomic); another's cost a look-up."""
        key = str(sample.key_expr)
        source = source_of(sample)

        def deliver(new: bool) -> None:
            try:
                message = decode(key, sample.payload.to_bytes(), LearningSample)
            except DecodeError as exc:
                self.rejections.add(f"{key}:{exc.reason}", exc.detail)
                return
            self.inbox.append((key, source, message))
            self.wake.set()

        self.daemon(key).offer(source, time.monotonic(), deliver, self._refuser(key))

    def spec_pattern(self) -> str:
        return self.pattern().removesuffix(StreamTopic.SAMPLES) + StreamTopic.SPEC

    def on_spec(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: decode the followed daemon's stream spec and queue it."""
        key = str(sample.key_expr)

        def deliver(new: bool) -> None:
            try:
                spec = decode(key, sample.payload.to_bytes(), StreamSpec)
                config = SONQLConfig.model_validate(spec.sonql)
            except DecodeError as exc:
                self.rejections.add(f"{key}:{exc.reason}", exc.detail)
                return
            except ValueError as exc:  # pydantic's ValidationError: not settings SONQL can run
                self.rejections.add(f"{key}:bad_spec", str(exc).splitlines()[0])
                return
            samples = key.removesuffix(StreamTopic.SPEC) + StreamTopic.SAMPLES
            self.spec_inbox.append((samples, config))
            self.wake.set()

        self.daemon(key).offer(source_of(sample), time.monotonic(), deliver, self._refuser(key))

    def on_miss(self, miss: zenoh.ext.Miss) -> None:
        """Zenoh's thread: samples its recovery could not get back (backlog overflow)."""
        self.zenoh_misses += miss.nb
        log.warning(
            "zenoh lost %d samples from %s for good (backlog overflow)", miss.nb, miss.source
        )

    def learnings(self) -> list[_Learning]:
        """What is swept: each stream's learning once, in the order first heard."""
        return list({id(s.learning): s.learning for s in self.streams.values()}.values())

    def _learning(self, sid: StreamId, key: str, config: SONQLConfig) -> _Learning:
        """A new learning for stream `key`; in a fleet pool, the pool of its behaviour and
        DOF that learns the same settings, if there is one (seeded by the pool, not by
        whichever robot came first)."""
        if self.cfg.learner.pool == "robot":
            return _Learning(self._new_learner(sid, key, config, False), False)
        for learning in self.learnings():
            first = next(iter(learning.streams.values()), None)
            if (
                learning.pooled
                and first is not None
                and (first.sid.behavior, first.sid.dof) == (sid.behavior, sid.dof)
                and same_learning(learning.learner.sonql.config, config)
            ):
                return learning
        return _Learning(self._new_learner(sid, key, config, True), True)

    def _new_learner(
        self, sid: StreamId, key: str, config: SONQLConfig, pooled: bool
    ) -> StreamLearner:
        """A fresh database and network, seeded by its stream, or by its pool (not by
        whichever robot came first)."""
        name = pool_key(sid.behavior, sid.dof) if pooled else key
        make = self.cfg.learner
        return StreamLearner(config, stream_seed(make.seed, name), make.device)

    def _stream(self, key: str, config: SONQLConfig) -> _Stream | None:
        """The stream of samples `key`, built for `config` if it is new; None if this
        learner cannot run it (said and counted)."""
        old = self.streams.get(key)
        if old is not None and same_learning(old.learning.learner.sonql.config, config):
            return old
        try:
            sid, _ = parse_stream_key(key)
        except InvalidKeyError:
            self.rejections.add(f"{key}:unknown_stream")
            return None
        why = unsupported(config, self.cfg.learner.device)
        if why is not None:
            self.rejections.add(f"{key}:unsupported_spec", why)
            return None
        if old is not None:
            log.error("%s: its daemon now learns other settings: starting it afresh", key)
            self.rejections.add(f"{key}:spec_changed")
            del old.learning.streams[key]  # a pool it leaves goes on for the others
            old.learning = self._learning(sid, key, config)
            old.learning.streams[key] = old
            return old
        learning = self._learning(sid, key, config)
        stream = _Stream(
            sid=sid,
            learning=learning,
            weights=bus.latest_publisher(self.session, stream_key(sid, StreamTopic.WEIGHTS)),
            stats=self.session.declare_publisher(stream_key(sid, StreamTopic.LEARNER_STATS)),
        )
        learning.streams[key] = stream
        self.streams[key] = stream
        self._declare_alive(sid.robot)
        log.info(
            "learning %s%s: %s",
            key,
            f" in a pool of {len(learning.streams)}" if learning.pooled else "",
            config.model_dump_json(),
        )
        return stream

    def _take_specs(self) -> None:
        """Streams for the specs that came; the samples that waited for them, in order."""
        while self.spec_inbox:
            key, config = self.spec_inbox.popleft()
            self.specs[key] = config
            held = self.waiting.pop(key, ())
            if self._stream(key, config) is not None:
                self.inbox.extendleft((key, source, sample) for source, sample in reversed(held))
            elif held:
                self.rejections.add(f"{key}:unsupported_spec", f"{len(held)} samples held")

    def _declare_alive(self, robot: str) -> None:
        if robot not in self.tokens:
            self.tokens[robot] = self.session.liveliness().declare_token(
                alive_key(robot, "learner")
            )

    def _publish(self, s: _Learning) -> None:
        """The learning's next weights to each stream it serves."""
        try:
            msgs = s.learner.publication([m.feed for m in s.streams.values()])
        except ValueError as exc:  # unreachable after `sweep`'s guard: never crash on it
            for key in s.streams:
                self.rejections.add(f"{key}:unpublishable", str(exc)[:200])
        else:
            stamp = bus.wall_stamp()
            for m in s.streams.values():
                m.weights.put(encode(msgs[m.feed]), attachment=stamp)
        s.last_publish = time.monotonic()
        s.unpublished = False

    def _publish_if_due(self, s: _Learning) -> None:
        """Publish the first weights at once, later ones `publish_period` apart."""
        period = self.cfg.learner.publish_period
        if s.last_publish is None or time.monotonic() - s.last_publish >= period:
            self._publish(s)

    def _publish_pending(self) -> float:
        """K sweeps per sample: publish what the last samples taught once it is due; returns
        the seconds until the next such publication (inf if nothing waits)."""
        period, due_in = self.cfg.learner.publish_period, math.inf
        for s in self.learnings():
            if s.unpublished:
                self._publish_if_due(s)
            if s.unpublished and s.last_publish is not None:
                due_in = min(due_in, max(0.0, s.last_publish + period - time.monotonic()))
        return due_in

    def _take_in(self) -> None:
        """The samples queued so far (not those that come meanwhile: an overloaded learner
        still gets back to its stats, admin queries and watchdog between batches)."""
        lock_step = self.cfg.learner.sweeps_per_sample
        self._take_specs()
        for _ in range(len(self.inbox)):
            key, source, sample = self.inbox.popleft()
            s = self.streams.get(key)
            if s is None:
                if key not in self.specs:  # its spec is on its way (history): wait for it
                    held = self.waiting.setdefault(key, deque(maxlen=bus.SAMPLE_CACHE))
                    if len(held) == held.maxlen:
                        self.rejections.add(f"{key}:no_spec", "its daemon published no spec")
                    held.append((source, sample))
                else:
                    self.rejections.add(f"{key}:unsupported_spec", f"seq {sample.seq}")
                continue
            learning = s.learning
            why = learning.learner.take(sample, source, s.feed)
            if why is not None:
                self.rejections.add(f"{key}:{why}", f"seq {sample.seq}")
                continue
            if lock_step is not None and not learning.paused:
                for _ in range(lock_step):
                    self._sweep(key, learning)
                learning.sweeps += lock_step
                learning.unpublished = True
                self._publish_if_due(learning)

    def _sweep(self, key: str, s: _Learning) -> None:
        """One sweep; one that went non-finite was undone by the stream: say so, count it."""
        dropped = s.learner.dropped
        if s.learner.sweep() is None:
            self.rejections.add(
                f"{key}:diverged",
                f"a sweep left non-finite weights: undone, {s.learner.dropped - dropped} "
                "samples dropped",
            )

    def _sweep_all(self) -> bool:
        """One sweep per stream with samples; publish what is due. False if nothing to do."""
        worked = False
        for s in self.learnings():
            if s.learner.db_size == 0 or s.paused:
                continue
            self._sweep(next(iter(s.streams)), s)
            s.sweeps += 1
            worked = True
            self._publish_if_due(s)
        return worked

    def _stats(self, elapsed: float) -> None:
        for s in self.learnings():
            msg = encode(s.learner.stats(s.sweeps / elapsed if elapsed > 0 else 0.0))
            for m in s.streams.values():
                m.stats.put(msg)
            s.sweeps = 0

    # -- persistence ----------------------------------------------------------------------

    def checkpoint(self) -> Path | None:
        """Write the whole state as the next generation; None without a store."""
        if self.store is None:
            return None
        learnings = self.learnings()
        payload: dict[str, Any] = {
            "learnings": [{"pooled": s.pooled, "streams": list(s.streams)} for s in learnings]
        }
        for i, s in enumerate(learnings):
            payload |= s.learner.snapshot(f"s{i}/")
        self.checkpoint_path = self.store.save(payload)
        log.debug("checkpoint %s", self.checkpoint_path)
        return self.checkpoint_path

    def restore(self) -> None:
        """Resume from the newest generation that verifies; report the ones skipped."""
        if self.store is None:
            return
        try:
            loaded = self.store.load_latest()
        except NoValidCheckpointError as exc:
            log.error("no usable checkpoint, starting from scratch: %s", exc)
            return
        if loaded is None:
            log.info("no checkpoint in %s: starting from scratch", self.store.directory)
            return
        for bad in loaded.skipped:
            log.error(
                "checkpoint %s is damaged (%s): using an older generation", bad.path, bad.reason
            )
        payload = loaded.payload
        if "learnings" in payload:  # [] when written before the first stream came
            groups = payload["learnings"]
        else:  # before pools: one learning per stream
            groups = [{"pooled": False, "streams": [key]} for key in payload.get("streams", [])]
        pooled = self.cfg.learner.pool == "fleet"
        for i, group in enumerate(groups):
            keys = group["streams"]
            try:
                config = SONQLConfig.model_validate(payload[f"s{i}/meta"]["config"])
            except (KeyError, ValueError) as exc:
                log.error(
                    "checkpoint %s: %s have no usable spec (%s): dropped", loaded.path, keys, exc
                )
                continue
            if group["pooled"] != pooled:
                log.error(
                    "checkpoint %s: %s learnt %s, this learner's pool is %r: starting afresh",
                    loaded.path,
                    keys,
                    "pooled" if group["pooled"] else "per robot",
                    self.cfg.learner.pool,
                )
                continue
            members = [s for s in map(lambda k: self._stream(k, config), keys) if s is not None]
            if not members:
                log.error("checkpoint %s: %s cannot run here: dropped", loaded.path, keys)
                continue
            learning = members[0].learning
            try:
                learning.learner.restore(payload, f"s{i}/")
            except (KeyError, ValueError, RuntimeError, TypeError) as exc:
                log.error(
                    "checkpoint %s: %s do not fit this config (%s): from scratch",
                    loaded.path,
                    keys,
                    exc,
                )
                learning.learner = self._new_learner(members[0].sid, keys[0], config, pooled)
                continue
            ln = learning.learner
            for m in members:
                feed = ln.feeds.get(m.feed)
                if feed is not None and feed.source:  # its daemon's history resumes it
                    follower = Follower(need_token=True, followed=feed.source)
                    self.daemons[stream_key(m.sid, StreamTopic.SAMPLES).rsplit("/", 1)[0]] = Gate(
                        follower
                    )
            log.info(
                "restored %s from %s: %d samples received, db %d, weights v%d",
                keys,
                loaded.path.name,
                ln.received,
                ln.db_size,
                ln.version,
            )
        self.checkpoint_path = loaded.path

    # -- admin and reload (main thread) -----------------------------------------------------

    def admin_streams(self) -> list[StreamId]:
        """The streams heard so far: what admin queries address."""
        return sorted({s.sid for s in self.streams.values()}, key=tuple)

    def on_query(self, query: zenoh.Query) -> None:
        """Zenoh's thread: hand the request to the main loop, wait, reply."""
        key = str(query.key_expr)
        try:
            req = admin.request(query)
        except DecodeError as exc:
            self.rejections.add(f"{key}:{exc.reason}", exc.detail)
            query.reply_err(str(exc).encode())
            return
        if req.command == "epsilon":
            return  # the daemon's: it acts, the learner only learns
        call = _AdminCall(req, admin.targets(query, self.admin_streams(), req.command))
        if not call.targets:
            return
        self.admin_calls.append(call)
        self.wake.set()
        if not call.done.wait(admin.QUERY_TIMEOUT_S):
            query.reply_err(b"learner busy: no answer in time")
            return
        for reply_key, msg in call.replies:
            admin.reply(query, reply_key, msg)

    def _admin(self) -> None:
        while self.admin_calls:
            call = self.admin_calls.popleft()
            command = call.request.command
            message = "learner"
            if command == "checkpoint":
                path = self.checkpoint()
                message = f"checkpoint {path}" if path else "no checkpoint directory configured"
            for sid, key in call.targets:
                s = self.streams.get(stream_key(sid, StreamTopic.SAMPLES))
                if s is not None and command in ("pause", "resume"):  # a pool: all its robots
                    s.learning.paused = command == "pause"
                    log.info(
                        "%s: learning %s (admin)",
                        key,
                        "paused" if s.learning.paused else "resumed",
                    )
                ok = command != "checkpoint" or self.store is not None
                call.replies.append(
                    (key, AdminReply(ok=ok, message=message, status=self._status(sid, s)))
                )
            call.done.set()

    def _status(
        self, sid: StreamId, s: _Stream | None
    ) -> dict[str, bool | int | float | str | None]:
        out: dict[str, bool | int | float | str | None] = {
            "role": "learner",
            "pid": os.getpid(),
            "stream": sid.dof,
            "checkpoint": str(self.checkpoint_path) if self.checkpoint_path else None,
            "zenoh_misses": self.zenoh_misses,
            "rejections": self.rejections.summary(),
            "last_reload": self.last_reload,
        }
        if s is not None:  # the robot's own counts; the database's, a pool's in a fleet
            ln = s.learning.learner
            feed = ln.feeds.get(s.feed) or Feed(NStepFolder(1, 1.0))  # none yet: zeros
            out |= {
                "paused": s.learning.paused,
                "pool": len(s.learning.streams),
                "db_size": ln.db_size,
                "samples_received": feed.received,
                "samples_missed": feed.missed,
                "next_seq": feed.next_seq,
                "weights_version": ln.version,
                "iterations": ln.sonql.iterations,
                "td_loss": ln.td_loss,
            }
        return out

    def _reload(self) -> None:
        """SIGHUP: take over what can change live, say what changed and what needs a restart."""
        self.reload_due = False
        if self.reload is None:
            return
        notify(reloading=True)
        try:
            new = self.reload()
        except ValueError as exc:
            log.error("SIGHUP: config not reloaded: %s", exc)
            notify(ready=True, status=f"reload failed: {exc}")
            return
        self.cfg, applied, ignored = live_update(self.cfg, new)
        self.last_reload = "; ".join(map(str, applied)) or "nothing changed live"
        log.info("SIGHUP: %s", self.last_reload)
        if ignored:
            log.warning("SIGHUP: changed but needs a restart: %s", ", ".join(ignored))
        notify(ready=True, status=f"reloaded: {self.last_reload}")

    def run(self) -> None:
        self._declare_alive(self.cfg.robot)
        free = self.cfg.learner.sweeps_per_sample is None
        last_stats = last_checkpoint = last_ping = time.monotonic()
        ping = watchdog_interval()
        while not self.stop.is_set():
            self._take_in()
            if not (free and self._sweep_all()):
                due_in = self._publish_pending()
                self.wake.wait(timeout=min(self.cfg.learner.stats_period, ping or 1.0, due_in))
                self.wake.clear()
            self._admin()
            if self.reload_due:
                self._reload()
            now = time.monotonic()
            if now - last_stats >= self.cfg.learner.stats_period:
                for gate in list(self.daemons.values()):
                    gate.expire(now)
                self._stats(now - last_stats)
                last_stats = now
            if now - last_checkpoint >= self.cfg.learner.checkpoint_period:
                self.checkpoint()
                last_checkpoint = now
            if ping is not None and now - last_ping >= ping:
                notify(watchdog=True)
                last_ping = now

    def close(self) -> None:
        for token in self.tokens.values():
            token.undeclare()
        if self.rejections.counts:
            log.warning("rejected samples: %s", self.rejections.snapshot())


def warm_kernels(cfg: AppConfig) -> None:
    """`sonql.warm` for the depths of the networks the config's DOFs name (the default's for a
    learner-only config) before the learner announces itself. Streams learn what their
    daemons' specs say: a depth not named here compiles at its first sample."""
    if cfg.learner.device != "cpu":
        return
    settings = [dof.learning for dof in cfg.dofs.values()] or [LearningSettings()]
    for depth in sorted({len(s.hidden) for s in settings if s.update == "batch"}):
        t = time.monotonic()
        sonql.warm(depth)
        log.info("the update for %d hidden layers ready in %.1f s", depth, time.monotonic() - t)


def same_learning(a: SONQLConfig, b: SONQLConfig) -> bool:
    """Whether two specs learn the same: all but ε, which only the daemon acts on."""
    return a.model_copy(update={"epsilon": b.epsilon}) == b


def unsupported(settings: LearningSettings, device: str) -> str | None:
    """Why a stream learning with `settings` cannot run on `device`, or None."""
    if settings.update == "sequential" and torch.device(device).type != "cpu":
        return (
            f"the sequential update runs on the CPU only, this learner's device is {device}: "
            'give the stream update = "batch" or run it on a CPU learner'
        )
    return None


def check_config(cfg: AppConfig) -> str | None:
    """Why the learner cannot start on `cfg` (`field: problem`), or None: a device it cannot
    use, or learnt DOFs of the same file that could not run on it."""
    try:
        dev = torch.device(cfg.learner.device)
    except RuntimeError as exc:
        return f"learner.device: {exc}"
    if dev.type not in ("cpu", "cuda"):
        return f"learner.device: {cfg.learner.device!r} is neither cpu nor cuda[:N]"
    for name, dof in cfg.dofs.items():
        why = unsupported(dof.learning, cfg.learner.device)
        if dof.controller == "sonql" and why is not None:
            return f"dofs.{name}.learning.update: {why}"
    if dev.type == "cuda" and not torch.cuda.is_available():
        return (
            f"learner.device: {cfg.learner.device!r}: no CUDA GPU here (torch {torch.__version__})"
        )
    return None


def checkpoint_dir(cfg: AppConfig) -> Path | None:
    """The configured checkpoint directory, else systemd's StateDirectory, else none."""
    chosen = cfg.learner.checkpoint_dir or os.environ.get("STATE_DIRECTORY", "").split(":")[0]
    return Path(chosen) if chosen else None


def serve(cfg: AppConfig, reload: Callable[[], AppConfig] | None = None) -> int:
    """Run the learner until SIGTERM/SIGINT; SIGHUP calls `reload` and applies what it can."""
    torch.set_num_threads(cfg.learner.threads)
    session = bus.open_session(cfg.zenoh)
    learner = Learner(cfg, session, reload=reload)
    directory = checkpoint_dir(cfg)
    if directory is not None:
        learner.store = CheckpointStore(directory, keep=cfg.learner.checkpoint_keep)

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if signum == signal.SIGHUP:
            learner.reload_due = True
        else:
            learner.stop.set()
        learner.wake.set()

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, on_signal)
    try:
        learner.restore()
        tokens = [
            identity.watch(session, pattern, learner.on_token)
            for pattern in (learner.pattern(), learner.spec_pattern())
        ]
        sub = zenoh.ext.declare_advanced_subscriber(
            session,
            learner.pattern(),
            learner.on_sample,
            history=zenoh.ext.HistoryConfig(
                detect_late_publishers=True, max_samples=bus.SAMPLE_CACHE
            ),
            recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
            subscriber_detection=True,
        )
        miss = sub.sample_miss_listener(learner.on_miss)
        specs = bus.latest_subscriber(session, learner.spec_pattern(), learner.on_spec)
        pattern = learner.pattern()
        queryable = session.declare_queryable(
            pattern.removesuffix(StreamTopic.SAMPLES) + "admin/*"
            if pattern.endswith(StreamTopic.SAMPLES)
            else "sonql/*/*/*/admin/*",
            learner.on_query,
        )
        warm_kernels(cfg)
        mode = cfg.learner.sweeps_per_sample
        log.info(
            "learner up on %s (%s, %s)",
            learner.pattern(),
            "free-running" if mode is None else f"{mode} sweeps per sample",
            cfg.learner.device,
        )
        where = f"checkpoints in {directory}" if directory else "no checkpoints"
        notify(ready=True, status=f"learning {pattern} ({where})")
        learner.run()
        notify(stopping=True)
        learner.checkpoint()
        queryable.undeclare()
        specs.undeclare()
        miss.undeclare()
        for watcher in tokens:
            watcher.undeclare()
        sub.undeclare()
        learner.close()
    finally:
        session.close()
    log.info(
        "learner down: %s",
        {
            k: (s.learning.learner.feed(s.feed).received, s.learning.learner.db_size)
            for k, s in learner.streams.items()
        },
    )
    return 0
