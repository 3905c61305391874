"""The daemon's tick logic, pure: readings in, samples, commands and telemetry out. No I/O.

A tick is two halves so that a deterministic lock-step run can wait between them for the
weights trained on the tick's sample (`sonqld.daemon` does the waiting, never this class):
- `sense(reading)`: phases 1-2 of the paper for every learnt DOF: the state, the reward of the
  transition that ended here, and the learning sample (s, executed a, r, s') to publish;
- `act(lateness)`: phase 4: the behaviours' set-points by priority (the wall and lost-target
  guards over the learnt or held DOF controllers), the velocity command and one telemetry
  message per learnt DOF.
`stale(...)` replaces both when no valid reading came for too long: zero set-points, no
sample, and the next sample only from the next two consecutive valid readings.
The behaviour (`sonqld.contract.Behaviour`) turns readings into states and rewards and
set-points into the plant's command; this class knows no plant.
Weights are validated by `check_weights` (any thread) and swapped in by `install_weights`
(the loop's thread, between ticks).
"""

from __future__ import annotations

import itertools
import math
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from schemas import LearningSample, Telemetry, Weights, WireMessage
from sonqld.appconfig import AppConfig, Change
from sonqld.contract import Behaviour
from sonqld.core import Layers
from sonqld.core.config import MAX_HIDDEN_WEIGHT, Ranges, SONQLConfig
from sonqld.core.network import ActionInputs
from sonqld.core.policy import epsilon_greedy_one, run_start_probability

AVERAGE_WINDOW = 20
MAX_TELEMETRY_REASONS = 60
"""Rejection reasons a telemetry message lists (its map holds at most 64); more are pooled."""
MAX_READING_JUMP = 100
"""Readings (seq, and stamps in sample times) one reading may skip ahead of the last: more
than `stale_after` sample times without a reading is stale, and a new count starts then."""
MAX_VERSION_JUMP = 10_000
"""Weights versions one publication may skip within one learner's life (≈ 17 min at 10/s):
a learner publishes each version in turn, so a larger jump is a forgery that would otherwise
hold off all its real, older-numbered weights."""


def capped(counts: Counter[str]) -> dict[str, int]:
    """`counts` with at most MAX_TELEMETRY_REASONS entries: the rarest pooled in one."""
    if len(counts) <= MAX_TELEMETRY_REASONS:
        return dict(counts)
    top = counts.most_common(MAX_TELEMETRY_REASONS - 1)
    return dict(top) | {"other:overflow": counts.total() - sum(n for _, n in top)}


class WeightsRejected(ValueError):
    """Weights that must not be used; `reason` is a short name for the rejection counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def check_weights(msg: Weights, config: SONQLConfig) -> Layers:
    """The layers of `msg` if they fit the network `config` describes, with magnitudes a
    learnt network can have.

    The bound comes from the network: its inputs are scaled to [-1, 1] and its hidden units
    are tanh, so the output layer's |weights| + |bias| bound |Q| itself, and a network whose
    bound is beyond `SONQLConfig.output_bound` (10 times what the reward allows) has not
    learnt that reward (SONQL keeps its own inside it); a hidden weight beyond
    MAX_HIDDEN_WEIGHT turns its tanh unit into a step (the learnt ones stay below 10).
    Finiteness needs no check here: `schemas.decode` refuses NaN and inf in any number.
    """
    layers = msg.to_arrays()
    sizes = config.layer_sizes
    want = [(out, inp) for inp, out in itertools.pairwise(sizes)]
    got = [w.shape for w, _ in layers]
    if got != want:
        raise WeightsRejected("shape", f"layers {got}, the config wants {want}")
    hidden = max(float(np.abs(a).max(initial=0.0)) for layer in layers[:-1] for a in layer)
    if hidden > MAX_HIDDEN_WEIGHT:
        raise WeightsRejected("too_large", f"|hidden weight| {hidden:.3g} > {MAX_HIDDEN_WEIGHT:g}")
    w, b = layers[-1]
    reach = float(np.abs(w).sum() + np.abs(b).sum())
    limit = config.output_bound
    if not reach <= limit:
        raise WeightsRejected("too_large", f"|Q| may reach {reach:.3g} > {limit:.3g}")
    return layers


@dataclass
class _Learnt:
    """One learnt DOF: its network, its transition in progress and its recent rewards."""

    config: SONQLConfig
    epsilon: float
    hold: int
    """Ticks each random action is held for (`DofConfig.explore_hold`)."""
    actions: NDArray[np.float64]
    scaled_actions: NDArray[np.float64]
    layers: Layers | None = None
    version: int = 0
    floor: int = 0
    """Versions up to this are old; reset when the learner goes (its successor counts anew)."""
    weights_stamp: float = -math.inf
    seq: int = 0
    state: tuple[float, ...] | None = None
    """The state of the current reading, once sensed; the s of the next sample."""
    reward: float | None = None
    rewards: deque[float] = field(default_factory=lambda: deque(maxlen=AVERAGE_WINDOW))
    proposed: float | None = None
    executed: float | None = None
    held: int = 0
    """Ticks the current random action has still to be held."""
    exploring: bool = False
    """Whether the last proposal was a random action."""
    tick_proposed: int = -1
    """The tick of the last proposal."""
    inputs: ActionInputs = field(init=False)
    """The network's inputs for every action, the state written per tick."""
    ranges: Ranges = field(init=False)
    """`config.ranges()`, widened once: the tick checks every reading against them."""

    def __post_init__(self) -> None:
        self.inputs = ActionInputs(self.scaled_actions, self.config.state_dim)
        self.ranges = self.config.ranges()

    def sample(
        self,
        stamp: float,
        action: float,
        reward: float,
        next_state: tuple[float, ...],
        terminal: bool,
    ) -> LearningSample:
        """The transition from the current state, numbered `seq` (the caller counts it)."""
        assert self.state is not None
        return LearningSample(
            seq=self.seq,
            stamp=stamp,
            state=list(self.state),
            action=action,
            reward=reward,
            next_state=list(next_state),
            terminal=terminal,
        )


@dataclass(frozen=True)
class Decision:
    """What one tick sends: the command and, per learnt DOF, its telemetry.

    The telemetry is built on first use, so that the daemon sends the command before paying
    for it (pydantic models: ≈ 0.1 ms a tick, off the reading-to-command path). Nothing it
    reads changes between the tick and that use: the loop's thread does both.
    """

    command: WireMessage
    build_telemetry: Callable[[], dict[str, Telemetry]] = field(repr=False)

    @cached_property
    def telemetry(self) -> dict[str, Telemetry]:
        return self.build_telemetry()


class Controller:
    """All behaviours of one robot for one tick at a time; see the module docstring."""

    def __init__(
        self,
        cfg: AppConfig,
        behaviour: Behaviour,
        seed: int | None = None,
        refused: Callable[[], dict[str, int]] = dict,
    ) -> None:
        """`refused`: the counts of what the caller rejected before this saw it (they go out
        with this controller's own in every telemetry message)."""
        self.cfg = cfg
        self._refused = refused
        self.behaviour = behaviour
        self.rng = np.random.default_rng(cfg.daemon.seed if seed is None else seed)
        self._rehearsal_rng = np.random.default_rng(0)
        """The rehearsal's draws: the tick's own stream (`rng`) stays as it would be."""
        self.learnt: dict[str, _Learnt] = {}
        for dof in cfg.learnt(behaviour):
            sc = cfg.sonql(behaviour, dof)
            self.learnt[dof] = _Learnt(
                config=sc,
                epsilon=sc.epsilon,
                hold=cfg.dof(dof).explore_hold,
                actions=sc.actions(),
                scaled_actions=sc.scale_action(sc.actions()),
            )
        self.exclusive_exploration = bool(getattr(behaviour, "exclusive_exploration", False))
        """A behaviour may ask that at most one learnt DOF explores at a time: a random
        action on one DOF would make the other's samples of that tick noise."""
        self.reading_topic = behaviour.reading_key.rsplit("/", 1)[-1]
        """The reading key's last chunk, the prefix of its rejection counters (`sensors`)."""
        self.tick = 0
        self.command_seq = 0
        self.rejections: Counter[str] = Counter()
        self.learner_alive = False
        self.reading: Any = None
        """The last reading sensed (the behaviour's `reading_type`)."""
        self.last_seq = -1
        self.last_stamp = -math.inf
        """The newest reading's stamp: a plant's time does not run backwards."""
        self.stale_reason = ""

    # -- weights -------------------------------------------------------------------------

    def install_weights(self, dof: str, layers: Layers, version: int, stamp: float) -> bool:
        """Swap in already checked weights if they are newer; False (and counted) if not."""
        slot = self.learnt.get(dof)
        if slot is None:
            self.rejections[f"weights/{dof}:not_learnt"] += 1
            return False
        if version <= slot.floor:
            self.rejections[f"weights/{dof}:old_version"] += 1
            return False
        if slot.floor > 0 and version - slot.floor > MAX_VERSION_JUMP:
            self.rejections[f"weights/{dof}:version_jump"] += 1
            return False
        slot.layers, slot.version, slot.floor, slot.weights_stamp = layers, version, version, stamp
        return True

    def rejection_counts(self) -> dict[str, int]:
        """Everything refused so far, by `key:reason`: this controller's and the caller's."""
        return capped(self.rejections + Counter(self._refused()))

    def set_learner_alive(self, alive: bool) -> None:
        """Whether a learner's token is up (telemetry says so; the weights stay)."""
        self.learner_alive = alive

    def new_learner(self, dof: str) -> None:
        """The weights of `dof` now come from another learner: keep the last ones, but take
        its versions whatever they are (a restored learner continues its own)."""
        self.learnt[dof].floor = 0

    # -- settings ------------------------------------------------------------------------

    def set_epsilon(self, dof: str, epsilon: float) -> float:
        """Explore with probability `epsilon` on `dof` from the next tick; the old value."""
        slot = self.learnt[dof]
        old, slot.epsilon = slot.epsilon, epsilon
        return old

    def reconfigure(self, cfg: AppConfig, changes: Iterable[Change]) -> None:
        """Take over a reloaded config's live `changes` (`appconfig.live_update`)."""
        self.cfg = cfg
        paths = {c.path for c in changes}
        for dof in self.learnt:
            if f"dofs.{dof}.learning.epsilon" in paths:
                self.set_epsilon(dof, cfg.dof(dof).learning.epsilon)
        if any(p.startswith("task.") for p in paths):
            self.behaviour.reconfigure(self.behaviour.Settings.model_validate(cfg.task))

    def plant_restarted(self) -> None:
        """Another plant, or the readings were stale: a restarted plant counts its readings
        and its time from 0 again."""
        self.last_seq, self.last_stamp = -1, -math.inf

    def weights_cover(self, stamp: float, dofs: Iterable[str]) -> bool:
        """Each of `dofs` acts on weights trained on the sample stamped `stamp` or later."""
        return all(self.learnt[d].weights_stamp >= stamp for d in dofs)

    # -- the tick ------------------------------------------------------------------------

    def accept(self, reading: Any) -> bool:
        """Whether `reading` is new and usable; repeats (same seq) are ignored silently."""
        if reading.seq <= self.last_seq:
            return False
        if reading.stamp < self.last_stamp:
            self.rejections[f"{self.reading_topic}:stamp_backwards"] += 1
            return False
        if self.last_seq >= 0 and (
            reading.seq - self.last_seq > MAX_READING_JUMP
            or reading.stamp - self.last_stamp > MAX_READING_JUMP * self.cfg.sample_time
        ):  # within one plant's life; after stale or a new plant anything starts a count
            self.rejections[f"{self.reading_topic}:jump"] += 1
            return False
        why = self.behaviour.check(reading)
        if why is not None:
            self.rejections[f"{self.reading_topic}:{why}"] += 1
            return False
        return True

    def sense(self, reading: Any) -> dict[str, LearningSample] | None:
        """Phases 1-2: new states and rewards; the finished transition of each learnt DOF.

        A transition the behaviour says not to learn gets no sample (its reward still counts
        in the average); what the plant says it executed is the sample's action.
        """
        sensed = self.behaviour.sense(reading, list(self.learnt))
        for dof, now in sensed.items():  # a behaviour's bug must not reach the network
            ranges = self.learnt[dof].ranges
            if ranges.out_of_range(now.state, None, now.reward, now.end_state or ()):
                self.rejections[f"{self.reading_topic}:out_of_range"] += 1
                return None
        self.last_seq, self.last_stamp = reading.seq, reading.stamp
        self.reading, self.stale_reason = reading, ""
        samples: dict[str, LearningSample] = {}
        for dof, slot in self.learnt.items():
            now = sensed[dof]
            if slot.state is not None and slot.executed is not None:
                slot.reward = now.reward
                slot.rewards.append(now.reward)
                if now.learn:
                    executed = slot.executed if now.executed is None else now.executed
                    end = now.state if now.end_state is None else now.end_state
                    samples[dof] = slot.sample(
                        reading.stamp, executed, now.reward, end, now.terminal
                    )
                    slot.seq += 1
            slot.state = now.state
        return samples

    def rehearse(self, reading: Any) -> None:
        """The tick's pure work on `reading`, nothing kept (`Daemon.rehearse`): the behaviour's
        check; per learnt DOF the range check and the sample a tick builds, and the Q-values
        and ε-greedy choice in the current state (with draws of the rehearsal's own); the
        command of the safe set-points. What it cannot rehearse is the behaviour's `sense`,
        `reference` and `guard`, which may keep state."""
        self.behaviour.check(reading)
        for slot in self.learnt.values():
            if slot.state is None:
                continue
            reward = 0.0 if slot.reward is None else slot.reward
            slot.ranges.out_of_range(slot.state, None, reward, ())
            action = float(slot.actions[0]) if slot.executed is None else slot.executed
            slot.sample(0.0, action, reward, slot.state, False)
            if slot.layers is not None:
                q = slot.inputs.q_values(slot.layers, slot.config.scale_one_state(slot.state))
                start = run_start_probability(slot.epsilon, slot.hold)
                epsilon_greedy_one(q, start, self._rehearsal_rng)
        self._clamped_command(self._safe_setpoints(), 0.0)

    def act(self, lateness: float) -> Decision:
        """Phase 4 on the last sensed reading: propose, arbitrate, command, report."""
        assert self.reading is not None, "act before sense"
        proposed = {dof: self._propose(dof) for dof in self.behaviour.dofs}
        executed = dict(proposed)
        overrides = self.behaviour.guard(executed)
        for dof, slot in self.learnt.items():
            slot.proposed, slot.executed = proposed[dof], executed[dof]
        tick, stamp = self.tick, self.reading.stamp
        modes = {dof: self._mode(dof, slot, overrides) for dof, slot in self.learnt.items()}
        return Decision(
            self._command(executed, stamp),
            lambda: {
                dof: self._telemetry(slot, tick, lateness, *modes[dof], stamp)
                for dof, slot in self.learnt.items()
            },
        )

    def stale(self, stamp: float, lateness: float, reason: str) -> Decision:
        """No valid reading for too long: every DOF's safe action, forget the transition, say
        why."""
        self.stale_reason = reason
        self.behaviour.forget()
        for slot in self.learnt.values():
            slot.state = slot.proposed = slot.executed = None
        tick = self.tick
        return Decision(
            self._command(self._safe_setpoints(), stamp),
            lambda: {
                dof: self._telemetry(slot, tick, lateness, "stale_sensor", reason, stamp)
                for dof, slot in self.learnt.items()
            },
        )

    # -- behaviours ----------------------------------------------------------------------

    def _propose(self, dof: str) -> float:
        slot = self.learnt.get(dof)
        if slot is None:
            zero = self.cfg.dof(dof).controller == "zero"
            return 0.0 if zero else self.behaviour.reference(dof)
        slot.tick_proposed = self.tick
        if slot.layers is None:  # nothing learnt yet: explore
            slot.exploring = True
            return float(slot.actions[self.rng.integers(slot.actions.size)])
        if slot.held > 0 and slot.epsilon > 0.0 and slot.proposed is not None:
            slot.held -= 1
            slot.exploring = True
            return slot.proposed
        assert slot.state is not None
        q = slot.inputs.q_values(slot.layers, slot.config.scale_one_state(slot.state))
        if not math.isfinite(q.sum()):  # unreachable with checked weights: never act on it
            self.rejections[f"weights/{dof}:non_finite_q"] += 1
            slot.exploring = False
            return self.behaviour.dofs[dof].safe_action
        start = run_start_probability(slot.epsilon, slot.hold)
        choice, random = epsilon_greedy_one(q, start, self.rng)
        if random and self.exclusive_exploration and self._another_explores(dof):
            choice, random = int(np.argmax(q)), False  # the same draws: the stream is unchanged
        slot.held = slot.hold - 1 if random else 0
        slot.exploring = random
        return float(slot.actions[choice])

    def _another_explores(self, dof: str) -> bool:
        """Whether another learnt DOF acts randomly this tick: proposed so already, or in a
        held run it will go on with (DOFs are proposed in order, once each per tick)."""
        return any(
            s.exploring if s.tick_proposed == self.tick else (s.held > 0 and s.epsilon > 0.0)
            for d, s in self.learnt.items()
            if d != dof
        )

    def _mode(self, dof: str, slot: _Learnt, overrides: dict[str, str]) -> tuple[str, str]:
        if dof in overrides:
            return "override", overrides[dof]
        if slot.layers is None:
            return "no_weights", "no weights from a learner yet: random actions"
        mode = "learning" if slot.epsilon > 0 else "greedy"
        if not self.learner_alive:
            return mode, f"no learner alive: acting on the last good weights v{slot.version}"
        return mode, f"weights v{slot.version}"

    # -- messages ------------------------------------------------------------------------

    def _safe_setpoints(self) -> dict[str, float]:
        return {d: s.safe_action for d, s in self.behaviour.dofs.items()}

    def _command(self, setpoints: dict[str, float], stamp: float) -> WireMessage:
        """The command `_clamped_command` builds, counted as sent."""
        cmd = self._clamped_command(setpoints, stamp)
        self.command_seq += 1
        self.tick += 1
        return cmd

    def _clamped_command(self, setpoints: dict[str, float], stamp: float) -> WireMessage:
        """The next command, every set-point clamped to its DOF's action range (a non-finite
        one, a behaviour's bug, counted and replaced by the safe action)."""
        specs = self.behaviour.dofs
        if not all(math.isfinite(v) for v in setpoints.values()):  # a behaviour's bug
            self.rejections["command:non_finite"] += 1
            setpoints = {
                d: v if math.isfinite(v) else specs[d].safe_action for d, v in setpoints.items()
            }
        return self.behaviour.command(
            {
                str(d): min(max(v, specs[d].action_low), specs[d].action_high)
                for d, v in setpoints.items()
            },
            self.command_seq,
            stamp,
            self.cfg.daemon.command_ttl * self.cfg.sample_time,
        )

    def _telemetry(
        self,
        slot: _Learnt,
        tick: int,
        lateness: float,
        mode: str,
        reason: str,
        stamp: float,
    ) -> Telemetry:
        return Telemetry(
            tick=tick,
            stamp=stamp,
            state=list(slot.state) if slot.state is not None else [],
            proposed_action=slot.proposed,
            executed_action=slot.executed,
            reward=slot.reward,
            avg_reward_20=math.fsum(slot.rewards) / len(slot.rewards) if slot.rewards else None,
            epsilon=slot.epsilon,
            weights_version=slot.version,
            lateness=lateness,
            mode=mode,
            reason=reason,
            rejections=self.rejection_counts(),
            learner_alive=self.learner_alive,
        )
