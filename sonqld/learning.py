"""The learner's per-stream state, pure: samples in, sweeps, versioned weights out. No I/O.

`sonqld.learner` runs one `StreamLearner` per samples stream it hears, or one per behaviour
and DOF for a fleet that pools its experience (each robot one `Feed` into it); `sonqld.episode`
runs the same object in-process for benchmarks and as the reference a Zenoh lock-step run must
reproduce bit for bit.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections import deque
from typing import Any

import numpy as np
import torch

from schemas import LearnerStats, LearningSample, Weights
from sonqld.core.config import SONQLConfig
from sonqld.core.database import SampleDatabase
from sonqld.core.network import select
from sonqld.core.returns import NStepFolder, Transition
from sonqld.core.sonql import SONQL


def stream_seed(base: int, key: str) -> int:
    """A seed per stream that does not depend on the order streams are first heard."""
    return base * 1_000_003 + zlib.crc32(key.encode())


def pool_key(behavior: str, dof: str) -> str:
    """What a fleet's pool is seeded by (`stream_seed`): its samples' key, any robot."""
    return f"sonql/*/{behavior}/{dof}/samples"


class GoodState:
    """A copy of a SONQL learner's weights and database as the last good sweep left them."""

    def __init__(self) -> None:
        self.weights: list[torch.Tensor] = []
        self.average: list[torch.Tensor] = []
        self.updates: np.ndarray = np.zeros(0, np.int64)
        self.iterations = 0
        self.db: dict[str, np.ndarray] = {}
        self.used = 0
        self.changes = -1
        """`db.changes` when the database was copied (copied again only when it changed)."""

    def keep(self, q: SONQL) -> None:
        self.weights = [w.clone() for w in q.weights]
        self.average = [a.clone() for a in q.average]
        self.updates, self.iterations = q.updates.copy(), q.iterations
        if q.db.changes != self.changes:
            self.db = {name: getattr(q.db, name).copy() for name in SampleDatabase.ARRAYS}
            self.used, self.changes = q.db.used, q.db.changes

    def restore(self, q: SONQL) -> None:
        """Put the copy back (copies of it: learning goes on in place)."""
        q.weights = [w.clone() for w in self.weights]
        q.average = [a.clone() for a in self.average]
        q.updates, q.iterations = self.updates.copy(), self.iterations
        db = q.db
        for name in SampleDatabase.ARRAYS:
            setattr(db, name, self.db[name].copy())
        db.used = self.used
        db.changes += 1  # the cached views of the stored samples are stale


@dataclasses.dataclass
class Feed:
    """One robot's samples into a database: its sequence count, n-step fold and latest stamp.
    A stream has one; a pooled database one per robot, so seq gaps, replays and n-step
    returns never mix two robots."""

    folder: NStepFolder
    source: str | None = None
    """The publisher (Zenoh source id) `next_seq` counts for; None before the first sample."""
    next_seq: int | None = None
    received: int = 0
    missed: int = 0
    stamp: float = 0.0

    def state(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "next_seq": self.next_seq,
            "received": self.received,
            "missed": self.missed,
            "stamp": self.stamp,
            "pending": [dataclasses.asdict(t) for t in self.folder.pending],
        }

    def load(self, meta: dict[str, Any]) -> None:
        self.source, self.next_seq = meta["source"], meta["next_seq"]
        self.received, self.missed = int(meta["received"]), int(meta["missed"])
        self.stamp = float(meta["stamp"])
        pending = [
            Transition(**t | {"state": tuple(t["state"]), "next_state": tuple(t["next_state"])})
            for t in meta.get("pending", [])
        ]  # the newest n - 1: a checkpoint taken with a longer n_step may hold more
        self.folder.pending = deque(pending[len(pending) - self.folder.n + 1 :])


class StreamLearner:
    """The sample database and network of one (robot, behaviour, DOF) stream, or of one
    (behaviour, DOF) that several robots feed (`feed`: the robot's name)."""

    def __init__(self, config: SONQLConfig, seed: int, device: str = "cpu") -> None:
        self.sonql = SONQL(config, n_nets=1, seed=seed, device=torch.device(device))
        self.feeds: dict[str, Feed] = {}
        self.version = 0
        self.td_loss: float | None = None
        self.diverged = 0
        """Sweeps undone because they left a non-finite number."""
        self.dropped = 0
        """Samples dropped with them."""
        self._good = GoodState()
        self._good.keep(self.sonql)  # the random start: good until a sweep says otherwise
        self._fresh = 0
        """Samples stored since the last good sweep."""

    def feed(self, name: str = "") -> Feed:
        """The feed called `name`, new if it is the first sample from it."""
        feed = self.feeds.get(name)
        if feed is None:
            config = self.sonql.config
            feed = self.feeds[name] = Feed(NStepFolder(config.n_step, config.gamma))
        return feed

    @property
    def received(self) -> int:
        return sum(f.received for f in self.feeds.values())

    @property
    def missed(self) -> int:
        return sum(f.missed for f in self.feeds.values())

    @property
    def stamp(self) -> float:
        return max((f.stamp for f in self.feeds.values()), default=0.0)

    def add(self, sample: LearningSample) -> bool:
        """Store one sample; False (ignored) if `take` refused it."""
        return self.take(sample) is None

    def take(self, sample: LearningSample, source: str = "", feed: str = "") -> str | None:
        """Store `sample` from `source` into `feed`; None, or why it was dropped.

        Sequence numbers count per feed and source: a repeat or an older one is `replayed`
        (history re-delivers what a checkpoint already holds), a gap adds to `missed`. Which
        source may feed the stream is the caller's to decide (`sonqld.identity.Follower`):
        another one starts a new count (a restarted daemon's `seq` starts again at 0). Values
        beyond the stream's ranges (`SONQLConfig.ranges`) are `out_of_range`. With
        n-step returns the sample is folded with the ones before it of the same feed
        (`returns`); a gap or a new source ends the fold.
        """
        config = self.sonql.config
        if len(sample.state) != config.state_dim:
            return "state_size"
        ranges = config.ranges()
        if ranges.out_of_range(sample.state, sample.action, sample.reward, sample.next_state):
            return "out_of_range"
        f = self.feed(feed)
        folded: list[Transition] = []
        if source != f.source:
            f.source, f.next_seq = source, None
            folded += f.folder.flush()
        if f.next_seq is not None and sample.seq < f.next_seq:
            return "replayed"
        if f.next_seq is not None and sample.seq > f.next_seq:
            f.missed += sample.seq - f.next_seq
            folded += f.folder.flush()
        f.next_seq = sample.seq + 1
        f.received += 1
        f.stamp = max(f.stamp, sample.stamp)
        folded += f.folder.push(
            Transition(
                tuple(sample.state),
                sample.action,
                sample.reward,
                tuple(sample.next_state),
                sample.terminal,
                sample.seq,
            )
        )
        self._fresh += len(folded)
        for t in folded:
            self.sonql.observe(
                np.asarray([t.state]),
                np.asarray([t.action]),
                np.asarray([t.reward]),
                np.asarray([t.next_state]),
                np.asarray([t.terminal]),
                seq=np.asarray([t.seq]),
                steps=np.asarray([t.steps]),
            )
        return None

    @property
    def db_size(self) -> int:
        return int(self.sonql.db.sizes()[0])

    def sweep(self) -> float | None:
        """One learning iteration over the whole database; the mean squared TD error.

        A sweep that leaves a non-finite loss, or weights no daemon would take (`SONQL.sound`),
        is undone: the network and the database go back to the last good sweep's, the samples
        taken since are dropped (`dropped`, `diverged`), and None is returned. Nothing
        non-finite or out of bounds is ever published or checkpointed.
        """
        loss = float(self.sonql.learn()[0])
        if math.isfinite(loss) and self.sonql.sound():
            self.td_loss = loss
            self._good.keep(self.sonql)
            self._fresh = 0
            return loss
        self._good.restore(self.sonql)
        self.diverged += 1
        self.dropped += self._fresh
        self._fresh = 0
        return None

    def weights(self) -> Weights:
        """The greedy network as the next version of the stream's weights."""
        return self.publication([""])[""]

    def publication(self, feeds: list[str]) -> dict[str, Weights]:
        """The greedy network as the next version, once per feed: each stamped with its own
        feed's newest sample (what a lock-step daemon waits for), the version shared."""
        self.version += 1
        layers = select(self.sonql.greedy_layers(), 0)
        received, size = self.received, self.db_size
        return {
            name: Weights.from_arrays(
                layers,
                version=self.version,
                stamp=self.feeds[name].stamp if name in self.feeds else self.stamp,
                samples_seen=received,
                db_size=size,
            )
            for name in feeds
        }

    def stats(self, sweeps_per_s: float) -> LearnerStats:
        return LearnerStats(
            stamp=self.stamp,
            td_loss=self.td_loss,
            sweeps_per_s=sweeps_per_s,
            db_size=self.db_size,
            samples_received=self.received,
            samples_missed=self.missed,
            weights_version=self.version,
            iterations=self.sonql.iterations,
        )

    def snapshot(self, prefix: str) -> dict[str, Any]:
        """Everything a restart needs, bit for bit, as checkpoint entries named `prefix`*."""
        q, db = self.sonql, self.sonql.db
        out: dict[str, Any] = {f"{prefix}db/{n}": getattr(db, n).copy() for n in db.ARRAYS}
        # Copies: on the CPU `.numpy()` shares the live tensors, which learning changes in place.
        out |= {f"{prefix}w/{i}": w.detach().cpu().numpy().copy() for i, w in enumerate(q.weights)}
        out |= {
            f"{prefix}avg/{i}": a.detach().cpu().numpy().copy() for i, a in enumerate(q.average)
        }
        out[f"{prefix}updates"] = q.updates
        out[f"{prefix}meta"] = {
            "config": q.config.model_dump(mode="json"),
            "used": db.used,
            "iterations": q.iterations,
            "rng": q.rng.bit_generator.state,
            "feeds": {name: f.state() for name, f in self.feeds.items()},
            "version": self.version,
            "td_loss": self.td_loss,
            "epsilon": q.config.epsilon,
        }
        return out

    def restore(self, payload: dict[str, Any], prefix: str) -> None:
        """Load a `snapshot` into this freshly built learner (before any sweep); the caller
        follows each feed's checkpointed publisher (`source`) first, so its history resumes
        the stream."""
        q, db = self.sonql, self.sonql.db
        meta = payload[f"{prefix}meta"]
        for name in SampleDatabase.ARRAYS:
            if name == "steps" and f"{prefix}db/steps" not in payload:  # before n-step returns
                db.steps = np.ones_like(payload[f"{prefix}db/seq"])
                continue
            setattr(db, name, payload[f"{prefix}db/{name}"])
        db.used = int(meta["used"])
        q.weights = [
            torch.from_numpy(payload[f"{prefix}w/{i}"]).to(q.device) for i in range(len(q.weights))
        ]
        q.average = [
            torch.from_numpy(payload[f"{prefix}avg/{i}"]).to(q.device)
            for i in range(len(q.average))
        ]
        q.updates = payload[f"{prefix}updates"]
        q.iterations = int(meta["iterations"])
        q.rng.bit_generator.state = meta["rng"]
        feeds = meta.get("feeds") or {"": meta}  # before pooling: one feed, its fields in meta
        for name, state in feeds.items():
            self.feed(name).load(state)
        self.version, self.td_loss = int(meta["version"]), meta["td_loss"]
        self._good.keep(self.sonql)
