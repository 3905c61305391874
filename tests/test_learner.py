"""The learner's per-stream core and the in-process lock-step reference."""

from __future__ import annotations

import threading
import time
from contextlib import ExitStack
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
import zenoh
from learning_defaults import dof_config, sonql_config
from procs import STREAM, Rig, loopback_session, wait_for

from plant_sim.uris.config import Dof, UrisConfig
from plant_sim.uris.node import UrisPlant
from schemas import LearningSample, StreamTopic, Weights, decode, encode, stream_key
from sonqld import bus, episode
from sonqld.appconfig import CONFIG_DIR, AppConfig, load
from sonqld.checkpoint import CheckpointStore
from sonqld.control import check_weights
from sonqld.core import batch_kernel
from sonqld.learner import Learner
from sonqld.learning import StreamLearner, stream_seed


def sample(seq: int, position: float = 0.1) -> LearningSample:
    return LearningSample(
        seq=seq,
        stamp=0.3 * seq,
        state=[position, 0.0],
        action=0.1,
        reward=1.0 if abs(position) <= 0.2 else -1.0,
        next_state=[position, 0.0],
    )


def learner() -> StreamLearner:
    return StreamLearner(sonql_config(Dof.YAW), seed=3)


def test_samples_count_gaps_and_ignore_repeats_and_wrong_sizes() -> None:
    ln = learner()
    assert ln.add(sample(0)) and ln.add(sample(3, 0.9))
    assert not ln.add(sample(3))
    assert not ln.add(sample(4).model_copy(update={"state": [0.0], "next_state": [0.0]}))
    assert (ln.received, ln.missed, ln.stamp) == (2, 2, 0.3 * 3)
    assert ln.db_size == 2


def test_sweeps_fit_the_database_and_weights_are_versioned() -> None:
    ln = learner()
    for i in range(8):
        ln.add(sample(i, -0.8 + 0.2 * i))
    first = ln.sweep()
    for _ in range(50):
        last = ln.sweep()
    assert last < first
    w1, w2 = ln.weights(), ln.weights()
    assert (w1.version, w2.version) == (1, 2)
    assert w2.samples_seen == 8 and w2.db_size == ln.db_size
    assert len(check_weights(w2, ln.sonql.config)) == 2
    stats = ln.stats(12.5)
    assert stats.iterations == 51 and stats.weights_version == 2 and stats.td_loss == last


def test_stream_seeds_differ_per_stream_and_base() -> None:
    a = stream_seed(0, "sonql/r/b/yaw/samples")
    assert a != stream_seed(0, "sonql/r/b/x/samples") and a != stream_seed(
        1, "sonql/r/b/yaw/samples"
    )


def test_lock_step_reference_is_deterministic_and_learns_something() -> None:
    cfg = AppConfig(dofs={Dof.YAW: dof_config(), Dof.X: dof_config("reference")})
    runs = [
        episode.learn(cfg, UrisPlant(UrisConfig()), seed=2, ticks=40, sweeps=1) for _ in range(2)
    ]
    assert runs[0].avg20 == runs[1].avg20
    assert len(runs[0].rewards[Dof.YAW]) == 39  # the first tick has no transition yet
    assert runs[0].db_size[Dof.YAW] > 5


def _digest(payload: dict[str, object]) -> str:
    import hashlib
    import json

    import numpy as np

    h = hashlib.sha256()
    for name in sorted(payload):
        value = payload[name]
        h.update(name.encode())
        h.update(value.tobytes() if isinstance(value, np.ndarray) else json.dumps(value).encode())
    return h.hexdigest()


def test_snapshot_restores_bit_for_bit_and_learning_goes_on_identically(tmp_path: Path) -> None:

    a = learner()
    for i in range(300):
        a.take(sample(i, -0.9 + 0.006 * i), source="pub-a")
        a.sweep()
    a.weights()
    store = CheckpointStore(tmp_path, keep=2)
    store.save({"streams": ["k"], **a.snapshot("s0/")})
    loaded = store.load_latest()
    assert loaded is not None
    b = learner()
    b.restore(loaded.payload, "s0/")
    assert _digest(b.snapshot("s0/")) == _digest(a.snapshot("s0/"))
    for ln in (a, b):  # the random order of the sequential sweep continues too
        ln.take(sample(300, 0.5), source="pub-a")
        ln.sweep()
    assert _digest(b.snapshot("s0/")) == _digest(a.snapshot("s0/"))
    assert b.weights().version == a.weights().version == 2
    c = learner()
    c.restore(loaded.payload, "s0/")
    assert c.feed().source == "pub-a" and c.take(sample(299), "pub-a") == "replayed"


def test_seq_counts_per_source_and_values_beyond_the_ranges_are_refused() -> None:
    ln = learner()
    assert ln.take(sample(5), "a") is None
    assert ln.take(sample(5), "a") == "replayed"
    assert ln.take(sample(8), "a") is None and ln.missed == 2
    assert ln.take(sample(0), "b") is None  # another daemon (the caller let it): a new count
    assert ln.take(sample(1), "b") is None
    assert (ln.received, ln.missed) == (4, 2)
    absurd = sample(2).model_copy(update={"state": [1e30, 0.0]})
    assert ln.take(absurd, "b") == "out_of_range"
    assert ln.take(sample(2).model_copy(update={"reward": 1.5}), "b") == "out_of_range"
    assert ln.take(sample(2).model_copy(update={"reward": 1.05}), "b") is None  # the margin


def test_k_sweeps_per_sample_publish_at_once_then_per_period_and_the_last_samples_go_out(
    tmp_path: Path, stack: ExitStack
) -> None:
    """Ten samples in a burst: the first one's weights at once, the rest's one period later,
    though no sample follows them; never two publications within the period."""
    rig = Rig(stack, tmp_path, learner={"sweeps_per_sample": 2, "publish_period": 0.5})
    key = stream_key(STREAM, StreamTopic.WEIGHTS)
    got: list[tuple[float, Weights]] = []
    lock = threading.Lock()

    def on(s: zenoh.Sample) -> None:
        with lock:
            got.append((time.monotonic(), decode(key, s.payload.to_bytes(), Weights)))

    sub = rig.session.declare_subscriber(key, on)
    stack.callback(sub.undeclare)
    rig.publish_spec()  # what the daemon would publish: the stream's settings
    rig.start("learner")
    pub = bus.stream_publisher(rig.session, stream_key(STREAM, StreamTopic.SAMPLES))
    stack.callback(pub.undeclare)
    for i in range(10):
        pub.put(encode(sample(i)))
    last = sample(9).stamp
    wait_for(lambda: bool(got) and got[-1][1].stamp == last, "the last sample's weights", 10.0)
    time.sleep(1.2)  # two periods more: nothing new to publish, so nothing goes out
    with lock:
        arrivals = [t for t, _ in got]
        versions = [w.version for _, w in got]
        stamps = [w.stamp for _, w in got]
    assert stamps[0] < last and stamps[-1] == last
    assert versions == sorted(set(versions))
    assert all(b - a > 0.4 for a, b in pairwise(arrivals)), arrivals
    assert len(got) <= 3, stamps


def test_a_pool_counts_each_robots_sequence_apart_and_stamps_each_robots_weights() -> None:
    """Shared learning: one database, a feed per robot; seq gaps, replays and n-step folds
    are per robot, and each robot's weights carry its own newest sample's stamp."""
    config = sonql_config(Dof.YAW).model_copy(update={"n_step": 2})
    ln = StreamLearner(config, seed=3)
    assert ln.take(sample(0), "a", "r0") is None and ln.take(sample(0), "b", "r1") is None
    assert ln.take(sample(1), "a", "r0") is None
    assert ln.take(sample(0), "b", "r1") == "replayed"  # r1's count, not r0's
    assert ln.take(sample(5), "b", "r1") is None
    assert (ln.feeds["r0"].missed, ln.feeds["r1"].missed, ln.missed) == (0, 4, 4)
    assert ln.received == 4 and ln.db_size == 1  # r0's 0→1 folded; r1's fold broken by the gap
    assert [t.seq for t in ln.feeds["r1"].folder.pending] == [5]
    w = ln.publication(["r0", "r1"])
    assert (w["r0"].stamp, w["r1"].stamp) == (0.3 * 1, 0.3 * 5)
    assert w["r0"].version == w["r1"].version == 1 and encode(w["r0"]) != encode(
        w["r1"]
    )  # only the stamps differ
    assert w["r0"].layers == w["r1"].layers
    restored = StreamLearner(config, seed=3)
    restored.restore(ln.snapshot("s0/"), "s0/")
    assert {n: f.state() for n, f in restored.feeds.items()} == {
        n: f.state() for n, f in ln.feeds.items()
    }


def test_the_torch_batch_step_a_gpu_learner_runs_learns_and_checkpoints_on_the_cpu(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A CUDA learner cannot use the compiled kernel: it runs the torch batch step. That path,
    on the CPU device, learns the lock-step run as the kernel does (to float rounding),
    publishes checkable weights and restores from its snapshot bit for bit."""
    cfg = load(CONFIG_DIR / "uris-yaw.toml")
    kernel = episode.learn(cfg, UrisPlant(UrisConfig()), seed=4, ticks=120, sweeps=2)
    monkeypatch.setattr(batch_kernel, "supports", lambda weights: False)
    plain = episode.learn(cfg, UrisPlant(UrisConfig()), seed=4, ticks=120, sweeps=2)
    ln = episode.make_learner(cfg, cfg.behaviour(), Dof.YAW)
    assert not ln.sonql.compiled and ln.sonql.device.type == "cpu"
    assert plain.db_size == kernel.db_size
    for (wa, ba), (wb, bb) in zip(plain.layers[Dof.YAW], kernel.layers[Dof.YAW], strict=True):
        assert np.allclose(wa, wb, atol=1e-4) and np.allclose(ba, bb, atol=1e-4)
    for s in plain.samples[Dof.YAW]:
        ln.take(s)
        ln.sweep()
    twin = episode.make_learner(cfg, cfg.behaviour(), Dof.YAW)
    twin.restore(ln.snapshot("s0/"), "s0/")
    assert ln.sweep() == twin.sweep()
    assert encode(ln.weights()) == encode(twin.weights())
    check_weights(ln.weights(), ln.sonql.config)


def test_a_checkpoint_taken_before_the_first_stream_restores_to_a_learner_of_none(
    tmp_path: Path, stack: ExitStack
) -> None:
    """A learner killed before any stream came has checkpointed no learnings: the next one
    must start from that generation (as from none), not fail on it."""
    session = loopback_session(stack)
    first = Learner(AppConfig(), session, store=CheckpointStore(tmp_path, keep=2))
    written = first.checkpoint()
    assert written is not None
    again = Learner(AppConfig(), session, store=CheckpointStore(tmp_path, keep=2))
    again.restore()
    assert again.checkpoint_path == written and not again.streams
