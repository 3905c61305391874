"""n-step returns: the fold of consecutive transitions, and the γᵏ discount the update uses."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from learning_defaults import sonql_config

from schemas import LearningSample
from sonqld.checkpoint import CheckpointStore
from sonqld.core import SONQLConfig, q_values
from sonqld.core.returns import NStepFolder, Transition
from sonqld.core.sonql import SONQL
from sonqld.learning import StreamLearner

GAMMA = 0.9


def chain(n: int, start: int = 0, terminal_at: int | None = None) -> list[Transition]:
    """n consecutive transitions: state i → i + 1, reward i (distinct, to tell them apart)."""
    return [
        Transition((float(i),), 0.1 * i, float(i), (float(i + 1),), i == terminal_at, seq=i)
        for i in range(start, start + n)
    ]


def test_one_step_is_the_transition_itself() -> None:
    folder = NStepFolder(1, GAMMA)
    for t in chain(4):
        assert folder.push(t) == [t]
    assert folder.flush() == []


def test_consecutive_transitions_fold_into_n_step_ones_oldest_first() -> None:
    folder = NStepFolder(3, GAMMA)
    out = [folder.push(t) for t in chain(5)]
    assert out[0] == out[1] == []
    assert [len(o) for o in out[2:]] == [1, 1, 1]
    first = out[2][0]
    assert (first.state, first.action, first.next_state, first.steps) == ((0.0,), 0.0, (3.0,), 3)
    assert first.reward == pytest.approx(0 + GAMMA * 1 + GAMMA**2 * 2)
    assert out[4][0].state == (2.0,) and out[4][0].next_state == (5.0,)
    assert out[4][0].reward == pytest.approx(2 + GAMMA * 3 + GAMMA**2 * 4)
    assert [t.steps for t in folder.flush()] == [2, 1]  # the pending tail, shorter


def test_a_break_folds_what_is_pending_and_nothing_crosses_it() -> None:
    folder = NStepFolder(3, GAMMA)
    before, after = chain(2), chain(2, start=10)  # state 2 is never seen again: a break
    assert folder.push(before[0]) == [] and folder.push(before[1]) == []
    out = folder.push(after[0])
    assert [(t.state, t.next_state, t.steps) for t in out] == [
        ((0.0,), (2.0,), 2),
        ((1.0,), (2.0,), 1),
    ]
    assert out[0].reward == pytest.approx(0 + GAMMA * 1)
    assert folder.push(after[1]) == []
    assert [t.state for t in folder.pending] == [(10.0,), (11.0,)]


def test_a_terminal_transition_ends_every_pending_fold_as_terminal() -> None:
    folder = NStepFolder(4, GAMMA)
    ts = chain(3, terminal_at=2)
    assert folder.push(ts[0]) == [] and folder.push(ts[1]) == []
    out = folder.push(ts[2])
    assert [(t.state, t.steps, t.terminal) for t in out] == [
        ((0.0,), 3, True),
        ((1.0,), 2, True),
        ((2.0,), 1, True),
    ]
    assert not folder.pending
    nxt = Transition((3.0,), 0.0, 0.0, (4.0,))  # continues the state, but after an end
    assert folder.push(nxt) == [] and list(folder.pending) == [nxt]


def config(**overrides: object) -> SONQLConfig:
    return SONQLConfig.model_validate(
        {
            "state_low": (-1.0, -1.0),
            "state_high": (1.0, 1.0),
            "action_low": -1.0,
            "action_high": 1.0,
            "n_actions": 5,
            "hidden": (6,),
            "gamma": GAMMA,
            **overrides,
        }
    )


@pytest.mark.parametrize(
    ("update", "compiled"),
    [("sequential", None), ("batch", True), ("batch", False)],
    ids=["sequential", "batch-compiled", "batch-torch"],
)
def test_a_sample_folding_k_steps_is_discounted_by_gamma_to_the_k(
    update: str, compiled: bool | None
) -> None:
    """The TD error every update mode reports is against y = r + γᵏ maxₐ' Q(s', a')."""
    for steps in (1, 2, 3):
        cfg = config(update=update, learning_rate=0.01)
        agent = SONQL(cfg, seed=5, compiled=compiled)
        s, s_next = np.array([[0.3, -0.2]]), np.array([[-0.4, 0.1]])
        agent.observe(
            s, np.array([0.5]), np.array([1.0]), s_next, np.zeros(1, bool), steps=np.array([steps])
        )
        layers = agent.online_layers()
        actions = agent.scaled_actions_np
        q_here = q_values(layers, cfg.scale_state(s[0]).astype(np.float32), actions)
        q_next = q_values(layers, cfg.scale_state(s_next[0]).astype(np.float32), actions)
        target = 1.0 + GAMMA**steps * q_next.max()
        expected = float((q_here[3] - target) ** 2)  # action 0.5 is the fourth of five
        assert float(agent.learn()[0]) == pytest.approx(expected, rel=1e-4), steps


def test_the_density_key_takes_a_k_step_return_per_discounted_step() -> None:
    """A return of +1 every step keys as reward +1 whatever k, so τ means the same for each."""
    agent = SONQL(config(n_step=2, value_scale=0.1), seed=0)
    agent.observe(
        np.array([[0.0, 0.0]]),
        np.array([0.0]),
        np.array([1.0 + GAMMA]),
        np.array([[0.1, 0.0]]),
        np.zeros(1, bool),
        steps=np.array([2]),
    )
    db = agent.db
    assert db.key[0, 0, -1] == pytest.approx(1.0)
    assert db.reward[0, 0] == pytest.approx(0.1 * (1.0 + GAMMA))  # stored times k, as given
    assert db.steps[0, 0] == 2


def sample(seq: int, position: float, next_position: float) -> LearningSample:
    return LearningSample(
        seq=seq,
        stamp=0.3 * seq,
        state=[position, 0.0],
        action=0.1,
        reward=1.0,
        next_state=[next_position, 0.0],
    )


def test_the_learner_folds_what_the_daemon_executed_and_breaks_at_skips_and_gaps() -> None:
    ln = StreamLearner(sonql_config("yaw", n_step=2, density=1e-3), seed=3)
    ln.add(sample(0, 0.0, 0.1))
    assert ln.db_size == 0  # waiting for the transition that continues it
    ln.add(sample(1, 0.1, 0.2))
    assert (ln.db_size, int(ln.sonql.db.steps[0, 0])) == (1, 2)
    ln.add(sample(2, 0.5, 0.6))  # the daemon skipped 0.2 → 0.5 (learn_lost): a break
    ln.add(sample(4, 0.6, 0.7))  # seq 3 never came: a gap, though the state continues
    db = ln.sonql.db
    assert db.steps[0, : db.used][db.valid[0, : db.used]].tolist() == [2, 1, 1]
    assert ln.missed == 1 and [t.seq for t in ln.feed().folder.pending] == [4]


def test_a_restored_learner_finishes_the_folds_the_checkpoint_left_pending(
    tmp_path: Path,
) -> None:
    cfg = sonql_config("yaw", n_step=3, density=1e-3)
    a = StreamLearner(cfg, seed=3)
    for i in range(4):
        a.take(sample(i, 0.1 * i, 0.1 * (i + 1)), source="pub")
    pending = list(a.feed().folder.pending)
    assert len(pending) == 2
    store = CheckpointStore(tmp_path, keep=1)
    store.save({"streams": ["k"], **a.snapshot("s0/")})
    loaded = store.load_latest()
    assert loaded is not None
    b = StreamLearner(cfg, seed=3)
    b.restore(loaded.payload, "s0/")
    assert list(b.feed().folder.pending) == pending
    for ln in (a, b):
        ln.take(sample(4, 0.4, 0.5), source="pub")
        ln.sweep()
    for name in ("state", "reward", "next_state", "steps", "valid"):
        np.testing.assert_array_equal(getattr(b.sonql.db, name), getattr(a.sonql.db, name))
    np.testing.assert_array_equal(b.sonql.weights[0].numpy(), a.sonql.weights[0].numpy())
    shorter = StreamLearner(sonql_config("yaw", n_step=2, density=1e-3), seed=3)
    shorter.restore(loaded.payload, "s0/")
    assert list(shorter.feed().folder.pending) == pending[-1:]  # the newest n - 1 of them
