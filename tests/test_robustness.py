"""No single message can crash, stall or take over a process: the checks behind it, unit by unit.

Values, not only types (ranges with a margin, weights bounded by the network), non-finite
numbers never escaping a sweep, and one followed identity per stream (`sonqld.identity`).
"""

from __future__ import annotations

import math
import threading
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
import zenoh
from learning_defaults import dof_config, sonql_config

from schemas import DofMeasurement, LearningSample, Observation, Pose2D, SensorReading, Weights
from sonqld.appconfig import CONFIG_DIR, AppConfig, load
from sonqld.control import Controller, WeightsRejected, check_weights
from sonqld.identity import Follower, feed, token_source, watch
from sonqld.learning import StreamLearner

STILL = DofMeasurement(position=0.0, velocity=0.0)


def reading(seq: int, **change: object) -> SensorReading:
    base = SensorReading(
        seq=seq,
        stamp=0.3 * seq,
        target_visible=True,
        dofs={
            "x": DofMeasurement(position=0.1, velocity=0.0),
            "yaw": DofMeasurement(position=-0.2, velocity=0.1),
        },
        vehicle_velocity={"x": 0.1, "yaw": 0.0},
        applied_setpoints={"x": 0.0, "yaw": 0.1},
        pose=Pose2D(x=0.0, y=0.0, yaw=0.0),
    )
    return base.model_copy(update=change)


@pytest.mark.parametrize(
    "change",
    [
        {"dofs": {"x": DofMeasurement(position=0.0, velocity=1e6), "yaw": STILL}},
        {"vehicle_velocity": {"x": 1e300, "yaw": 0.0}},
        {"applied_setpoints": {"x": 0.0, "yaw": 50.0}},
        {"pose": Pose2D(x=1e9, y=0.0, yaw=0.0)},
    ],
)
def test_a_uris_reading_with_finite_but_absurd_values_is_refused_and_counted(
    change: dict[str, object],
) -> None:
    cfg = load(CONFIG_DIR / "uris-yaw.toml")
    ctl = Controller(cfg, cfg.behaviour())
    assert ctl.accept(reading(0))
    assert not ctl.accept(reading(1, **change))
    assert ctl.rejections["sensors:out_of_range"] == 1


def test_a_reading_older_than_the_last_is_refused_until_the_plant_restarts() -> None:
    cfg = load(CONFIG_DIR / "uris-yaw.toml")
    ctl = Controller(cfg, cfg.behaviour())
    ctl.accept(r := reading(5))
    ctl.sense(r)
    assert not ctl.accept(reading(6, stamp=0.1))
    assert ctl.rejections["sensors:stamp_backwards"] == 1
    ctl.plant_restarted()
    assert ctl.accept(reading(0, stamp=0.0))


def external_config() -> AppConfig:
    dof = {
        "state_names": ["p"],
        "state_low": [0.0],
        "state_high": [10.0],
        "action_low": -1.0,
        "action_high": 1.0,
        "n_actions": 3,
    }
    return AppConfig(
        robot="r1",
        behavior="ext",
        kind="external",
        task={"dofs": {"a": dof}},
        dofs={"a": dof_config()},
    )


@pytest.mark.parametrize(
    ("states", "rewards", "applied", "ok"),
    [
        ([10.5], 0.0, {}, True),  # within the 10 % margin
        ([12.0], 0.0, {}, False),
        ([1.0], 1e6, {}, False),
        ([1.0], 0.0, {"a": 1e9}, False),
        ([math.nan], 0.0, {}, False),
    ],
)
def test_an_observation_beyond_its_dofs_ranges_is_refused(
    states: list[float], rewards: float, applied: dict[str, float], ok: bool
) -> None:
    cfg = external_config()
    behaviour = cfg.behaviour()
    obs = Observation.model_construct(
        seq=1,
        stamp=0.1,
        states={"a": states},
        rewards={"a": rewards},
        terminal=False,
        end_states=None,
        applied=applied,
    )
    assert (behaviour.check(obs) is None) == ok


def test_weights_finite_but_beyond_what_the_network_can_have_learnt_are_refused() -> None:
    cfg = load(CONFIG_DIR / "uris-yaw.toml")
    config = cfg.sonql(cfg.behaviour(), "yaw")  # k = 0.1, γ = 0.9: |k·Q| <= 1
    rng = np.random.default_rng(0)
    hidden = (rng.uniform(-2, 2, (6, 3)), rng.uniform(-2, 2, 6))
    output = (rng.uniform(-0.5, 0.5, (1, 6)), np.zeros(1))

    def weights(h: tuple[np.ndarray, np.ndarray], o: tuple[np.ndarray, np.ndarray]) -> Weights:
        return Weights.from_arrays([h, o], version=1, stamp=0.0, samples_seen=1, db_size=1)

    assert len(check_weights(weights(hidden, output), config)) == 2
    with pytest.raises(WeightsRejected, match=r"\|Q\| may reach"):
        check_weights(weights(hidden, (output[0] * 1e4, output[1])), config)
    with pytest.raises(WeightsRejected, match="hidden weight"):
        check_weights(weights((hidden[0] * 1e4, hidden[1]), output), config)


def test_a_sweep_that_goes_out_of_bounds_is_undone_and_its_samples_dropped() -> None:
    """An absurd step leaves hidden weights past what a daemon takes (or non-finite ones)."""
    config = sonql_config("yaw").model_copy(update={"learning_rate": 1e12})  # explodes
    ln = StreamLearner(config.model_copy(update={"learning_rate": 0.1}), seed=0)
    sample = LearningSample(
        seq=0, stamp=0.0, state=[0.1, 0.0], action=0.1, reward=1.0, next_state=[0.1, 0.0]
    )
    ln.take(sample, "a")
    assert ln.sweep() is not None
    good = [w.clone() for w in ln.sonql.weights]
    ln.sonql.config = config  # from here each step is absurd
    for i in range(1, 4):
        ln.take(sample.model_copy(update={"seq": i, "state": [-0.5 * i / 3, 0.2]}), "a")
        ln.sweep()
    assert ln.diverged >= 1 and ln.dropped >= 1
    assert ln.sonql.sound()
    assert ln.db_size >= 1
    if ln.diverged == 3:  # every absurd sweep undone: the good weights are back, bit for bit
        assert all(bool((w == g).all()) for w, g in zip(ln.sonql.weights, good, strict=True))
    check_weights(ln.weights(), ln.sonql.config)  # publishable: finite, within the bounds


def token(source: str, publisher: str = "samples") -> str:
    """The key of the liveliness token of `source`'s advanced publisher on `publisher`."""
    return f"sonql/r/b/d/{publisher}/@adv/pub/{source}/1/_"


def test_a_follower_keeps_its_source_until_its_tokens_are_gone() -> None:
    f = Follower(need_token=True)
    assert f.admit("daemon-a", 0.0) == (False, False)  # no token yet: history brings it back
    f.up("daemon-a", token("daemon-a"))
    f.up("daemon-a", token("daemon-a", "spec"))  # its samples' and its spec's publishers
    assert f.admit("daemon-a", 0.1) == (True, True)
    assert f.admit("daemon-a", 0.2) == (True, False)
    f.up("forger", token("forger"))
    assert f.admit("forger", 0.3) == (False, False)  # the followed one is alive
    assert f.admit("", 0.4) == (False, False)  # a plain put: no identity
    f.gone("daemon-a", token("daemon-a"))
    assert f.admit("forger", 0.5) == (False, False)  # one of daemon-a's tokens is still up
    f.gone("daemon-a", token("daemon-a", "spec"))
    assert f.admit("", 5.0) == (False, False)  # never a token-less one for samples
    assert f.admit("daemon-b", 5.1) == (False, False)  # its token has not come yet
    f.up("daemon-b", token("daemon-b"))
    assert f.admit("daemon-b", 5.2) == (True, True) and f.switches == 1


def test_a_token_heard_twice_goes_with_its_one_end() -> None:
    """`watch`'s query and its subscriber can both bring a token that is there when it
    starts (7 sessions in 400 on loopback: bench/token_twice.py): its one end must still let
    another be followed."""
    f = Follower(need_token=True)
    for _ in range(2):
        f.up("learner-a", token("learner-a", "weights"))
    f.up("learner-b", token("learner-b", "weights"))
    assert f.admit("learner-a", 0.0) == (True, True)
    f.gone("learner-a", token("learner-a", "weights"))  # killed: one delete
    assert not f.has_token("learner-a")
    assert f.admit("learner-b", 0.1) == (True, True) and f.switches == 1
    f.gone("learner-a", token("learner-a", "weights"))  # a repeat of the end: no harm
    assert f.admit("learner-b", 0.2) == (True, False)


class RacingLiveliness:
    """A session's liveliness API whose query races its subscriber as Zenoh's may: before
    each reply is read, the subscriber hears `during_query` (puts and deletes)."""

    def __init__(self, replies: list[str], during_query: list[tuple[str, bool]]) -> None:
        self.replies, self.during_query = replies, during_query
        self.callback: Any = None

    def liveliness(self) -> RacingLiveliness:
        return self

    def declare_subscriber(self, key: str, callback: Any) -> str:
        self.callback = callback
        return "subscriber"

    def get(self, key: str, timeout: float) -> Any:
        for token, alive in self.during_query:
            self.callback(sample(token, alive))
        for token in self.replies:
            yield SimpleNamespace(ok=sample(token, True))


def sample(token: str, alive: bool) -> Any:
    kind = zenoh.SampleKind.PUT if alive else zenoh.SampleKind.DELETE
    return SimpleNamespace(key_expr=token, kind=kind)


def test_watch_hears_a_token_that_ended_during_its_query_as_gone() -> None:
    """The subscriber heard learner-a's token come and go before the query's reply for it
    was read, and learner-b's put twice (reply and put): a is gone, b alive until its end."""
    a, b = token("learner-a", "weights"), token("learner-b", "weights")
    session = RacingLiveliness(replies=[a, b], during_query=[(a, True), (b, True), (a, False)])
    f = Follower(need_token=True)
    calls: list[tuple[str, str, str, bool]] = []

    def on_token(key: str, source: str, tok: str, alive: bool) -> None:
        calls.append((key, source, tok, alive))
        feed(f)(key, source, tok, alive)

    assert watch(session, "sonql/r/b/d/weights", on_token) == "subscriber"
    assert calls[0] == ("sonql/r/b/d/weights", "learner-a", a, True)
    assert not f.has_token("learner-a") and f.has_token("learner-b")
    session.callback(sample(b, False))  # after the query: as it comes
    assert not f.has_token("learner-b")


def test_a_token_less_source_is_heard_only_while_nobody_with_a_token_is_up() -> None:
    f = Follower(need_token=False, silence=1.0)
    assert f.admit("", 0.0) == (True, True)  # a tool's plain puts
    assert f.admit("other", 0.5) == (False, False)  # no token, and the tool is talking
    assert f.admit("other", 1.6) == (True, True)  # the tool went quiet for 1.1 s
    f.up("plant", token("plant", "sensors"))
    assert f.admit("plant", 1.7) == (True, True)  # a publisher with a token takes over
    assert f.admit("other", 9.0) == (False, False)  # while it lives, no one else
    g = Follower(need_token=False, silence=1.0)
    g.up("plant", token("plant", "sensors"))
    assert g.admit("", 0.0) == (False, False)  # a plant with a token is up: wait for it


def test_a_token_names_its_publishers_session() -> None:
    key = "sonql/r/b/d/weights/@adv/pub/d0b510561145bf534808557c144eaf20/6/_"
    assert token_source(key) == "d0b510561145bf534808557c144eaf20"
    assert token_source("sonql/r/alive/learner") is None


def test_a_reading_far_ahead_of_the_last_is_refused_within_one_plants_life() -> None:
    cfg = load(CONFIG_DIR / "uris-yaw.toml")
    ctl = Controller(cfg, cfg.behaviour())
    ctl.accept(r := reading(5))
    ctl.sense(r)
    assert not ctl.accept(reading(10**9))  # a forged seq would make every real one "replayed"
    assert not ctl.accept(reading(6, stamp=1e12))  # a forged stamp, every real one "backwards"
    assert ctl.rejections["sensors:jump"] == 2
    assert ctl.accept(reading(7))  # the real ones go on
    ctl.plant_restarted()
    assert ctl.accept(reading(10**6, stamp=3e5))  # a new plant counts from where it likes


def test_a_weights_version_far_ahead_is_refused_within_one_learners_life() -> None:
    cfg = load(CONFIG_DIR / "uris-yaw.toml")
    ctl = Controller(cfg, cfg.behaviour())
    net = [(np.zeros((6, 3), np.float32), np.zeros(6, np.float32))]
    net.append((np.zeros((1, 6), np.float32), np.zeros(1, np.float32)))
    assert ctl.install_weights("yaw", net, 3, 0.0)
    assert not ctl.install_weights("yaw", net, 2**62, 0.0)
    assert ctl.rejections["weights/yaw:version_jump"] == 1
    assert ctl.install_weights("yaw", net, 4, 0.0)
    ctl.new_learner("yaw")  # another learner: its versions count afresh, from anywhere
    assert ctl.install_weights("yaw", net, 10**9, 0.0)


def test_a_spec_asking_for_an_absurd_network_is_refused() -> None:
    from sonqld.core import SONQLConfig

    spec = sonql_config("yaw").model_dump() | {"hidden": (2**31,)}
    with pytest.raises(ValueError, match="hidden layer widths must be 1 to 1024"):
        SONQLConfig.model_validate(spec)


def test_a_gate_hands_on_what_it_held_before_what_comes_after_the_token() -> None:
    """The token and the data come on different Zenoh threads: a sample that comes while the
    token's thread is still handing on the held ones waits its turn (a learner would otherwise
    count the held ones as a gap and drop them as replayed)."""
    from sonqld.identity import Gate

    gate = Gate(Follower(need_token=True))
    got: list[str] = []
    handing_on, go_on = threading.Event(), threading.Event()

    def first(new: bool) -> None:  # the token's thread stops inside the first held sample
        got.append("held 0")
        handing_on.set()
        assert go_on.wait(5.0)

    gate.offer("daemon", 0.0, first, lambda: got.append("refused"))
    gate.offer("daemon", 0.1, lambda new: got.append("held 1"), lambda: got.append("refused"))
    up = threading.Thread(target=gate.up, args=("daemon", token("daemon")))
    up.start()
    assert handing_on.wait(5.0)
    gate.offer("daemon", 0.2, lambda new: got.append("live 2"), lambda: got.append("refused"))
    go_on.set()
    up.join(5.0)
    assert got == ["held 0", "held 1", "live 2"]
    gate.offer("daemon", 0.3, lambda new: got.append("live 3"), lambda: got.append("refused"))
    assert got[-1] == "live 3"  # handed on: the next one goes straight through


def test_a_gate_holds_what_outran_its_publishers_token_and_refuses_the_rest() -> None:
    from sonqld.identity import HOLD_S, Gate

    gate = Gate(Follower(need_token=True))
    got: list[tuple[str, bool]] = []
    refused: list[str] = []

    def offer(source: str, what: str, now: float) -> None:
        gate.offer(source, now, lambda new: got.append((what, new)), lambda: refused.append(what))

    offer("daemon", "spec", 0.0)  # before its token: held, not lost
    offer("daemon", "sample 0", 0.1)
    assert got == [] and refused == []
    gate.up("daemon", token("daemon"))
    assert got == [("spec", True), ("sample 0", False)]  # in order, once the token came
    offer("daemon", "sample 1", 0.2)
    offer("forger", "forged", 0.3)  # the followed daemon lives: its verdict waits...
    offer("standby", "standby's", 0.3)  # ...as a standby peer's, whose token is on its way
    assert got[-1] == ("sample 1", False) and refused == []
    gate.up("standby", token("standby"))  # judged as the peer it is: its own refusal
    assert refused == ["standby's"]
    gate.expire(0.3 + HOLD_S + 0.1)  # no token came for the forger
    assert refused == ["standby's", "forged"]
    offer("standby", "standby's again", 6.0)  # with its token: refused at once
    assert refused[-1] == "standby's again"
    gate.gone("daemon", token("daemon"))
    offer("nobody", "unclaimed", 7.0)  # held for a token that never comes...
    offer("nobody", "later", 7.0 + HOLD_S + 0.1)  # ...and refused when it is too old
    assert refused[-1] == "unclaimed" and got[-1] == ("sample 1", False)
