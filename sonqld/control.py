"""The daemon's tick logic, pure: readings in, samples, commands and telemetry out. No I/O.

A tick is two halves so that a deterministic lock-step run can wait between them for the
weights trained on the tick's sample (`sonqld.daemon` does the waiting, never this class):
- `sense(reading)`: phases 1-2 of the paper for every learnt DOF: the state, the reward of the
  transition that ended here, and the learning sample (s, executed a, r, s') to publish;
- `act(lateness)`: phase 4: the behaviours' set-points by priority (the wall and lost-target
  guards over the learnt or held DOF controllers), the velocity command and one telemetry
  message per learnt DOF.
`stale(...)` replaces both when no valid reading came for too long: zero velocity, no sample,
and the next sample only from the next two consecutive valid readings.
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

import numpy as np
from numpy.typing import NDArray

from plant_sim.uris.camera import Detection
from plant_sim.uris.config import ControllerConfig, Dof, UrisConfig
from plant_sim.uris.pd import PdController, PdGains
from plant_sim.uris.task import reward, state
from schemas import LearningSample, SensorReading, Telemetry, VelocityCommand, Weights
from sonqld.appconfig import AppConfig
from sonqld.core import Layers, q_values
from sonqld.core.config import SONQLConfig
from sonqld.core.policy import epsilon_greedy_one, run_start_probability

AVERAGE_WINDOW = 20
MAX_WEIGHT = 1e6
"""Largest |weight| accepted: beyond it float32 Q values overflow to inf and argmax is noise."""


class WeightsRejected(ValueError):
    """Weights that must not be used; `reason` is a short name for the rejection counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


def check_weights(msg: Weights, config: SONQLConfig) -> Layers:
    """The layers of `msg` if they fit the network `config` describes.

    Finiteness needs no check here: `schemas.decode` refuses NaN and inf in any number.
    """
    layers = msg.to_arrays()
    sizes = config.layer_sizes
    want = [(out, inp) for inp, out in itertools.pairwise(sizes)]
    got = [w.shape for w, _ in layers]
    if got != want:
        raise WeightsRejected("shape", f"layers {got}, the config wants {want}")
    biggest = max(float(np.abs(a).max(initial=0.0)) for layer in layers for a in layer)
    if biggest > MAX_WEIGHT:
        raise WeightsRejected("too_large", f"|weight| {biggest:.3g} > {MAX_WEIGHT:g}")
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
    state: tuple[float, float] | None = None
    """The state of the current reading, once sensed; the s of the next sample."""
    seen: bool = False
    """Whether the target was visible in that reading."""
    learn_lost: bool = True
    """Publish samples that start or end with the target unseen (`DofConfig.learn_lost`)."""
    reward: float | None = None
    rewards: deque[float] = field(default_factory=lambda: deque(maxlen=AVERAGE_WINDOW))
    proposed: float | None = None
    executed: float | None = None
    held: int = 0
    """Ticks the current random action has still to be held."""


@dataclass(frozen=True)
class Decision:
    """What one tick sends: the command and, per learnt DOF, its telemetry.

    The telemetry is built on first use, so that the daemon sends the command before paying
    for it (pydantic models: ≈ 0.1 ms a tick, off the reading-to-command path). Nothing it
    reads changes between the tick and that use: the loop's thread does both.
    """

    command: VelocityCommand
    build_telemetry: Callable[[], dict[Dof, Telemetry]] = field(repr=False)

    @cached_property
    def telemetry(self) -> dict[Dof, Telemetry]:
        return self.build_telemetry()


class Controller:
    """All behaviours of one robot for one tick at a time; see the module docstring."""

    def __init__(self, cfg: AppConfig, seed: int | None = None) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.daemon.seed if seed is None else seed)
        self.learnt: dict[Dof, _Learnt] = {}
        for dof in cfg.learnt():
            sc = cfg.dof(dof).sonql(dof)
            self.learnt[dof] = _Learnt(
                config=sc,
                epsilon=sc.epsilon,
                hold=cfg.dof(dof).explore_hold,
                learn_lost=cfg.dof(dof).learn_lost,
                actions=sc.actions(),
                scaled_actions=sc.scale_action(sc.actions()),
            )
        limits = ControllerConfig(
            surge_limit=cfg.dof(Dof.X).limit(Dof.X), yaw_limit=cfg.dof(Dof.YAW).limit(Dof.YAW)
        )
        self._pd = PdController(
            UrisConfig(state=cfg.state, controller=limits),
            {d: PdGains(kp=cfg.dof(d).kp(d), kd=0.0) for d in Dof},
            n_actions=cfg.dof(Dof.X).n_actions,
        )
        self.tick = 0
        self.command_seq = 0
        self.rejections: Counter[str] = Counter()
        self.learner_alive = False
        self.detection: Detection | None = None
        self.reading: SensorReading | None = None
        self.last_seq = -1
        self.stale_reason = ""

    # -- weights -------------------------------------------------------------------------

    def install_weights(self, dof: Dof, layers: Layers, version: int, stamp: float) -> bool:
        """Swap in already checked weights if they are newer; False (and counted) if not."""
        slot = self.learnt.get(dof)
        if slot is None:
            self.rejections[f"weights/{dof.value}:not_learnt"] += 1
            return False
        if version <= slot.floor:
            self.rejections[f"weights/{dof.value}:old_version"] += 1
            return False
        slot.layers, slot.version, slot.floor, slot.weights_stamp = layers, version, version, stamp
        return True

    def learner_gone(self) -> None:
        """Keep the last weights, but take the next learner's versions whatever they are."""
        for slot in self.learnt.values():
            slot.floor = 0

    def weights_cover(self, stamp: float, dofs: Iterable[Dof]) -> bool:
        """Each of `dofs` acts on weights trained on the sample stamped `stamp` or later."""
        return all(self.learnt[d].weights_stamp >= stamp for d in dofs)

    # -- the tick ------------------------------------------------------------------------

    def accept(self, reading: SensorReading) -> bool:
        """Whether `reading` is new and complete; repeats (same seq) are ignored silently."""
        if reading.seq <= self.last_seq:
            return False
        if any(d.value not in reading.dofs for d in Dof):
            self.rejections["sensors:missing_dof"] += 1
            return False
        return True

    def sense(self, reading: SensorReading) -> dict[Dof, LearningSample]:
        """Phases 1-2: new states and rewards; the finished transition of each learnt DOF.

        A DOF with `learn_lost` off gets no sample for a transition with the target unseen
        at either end (its reward still counts in the average).
        """
        self.last_seq, self.reading, self.stale_reason = reading.seq, reading, ""
        det = Detection(
            visible=reading.target_visible,
            position=(reading.dofs[Dof.X.value].position, reading.dofs[Dof.YAW.value].position),
            velocity=(reading.dofs[Dof.X.value].velocity, reading.dofs[Dof.YAW.value].velocity),
        )
        self.detection = det
        samples: dict[Dof, LearningSample] = {}
        for dof, slot in self.learnt.items():
            ego = reading.vehicle_velocity.get(dof.value)
            s_next = state(det, dof, self.cfg.state, ego)
            r = reward(det.position[dof.axis], det.visible, self.cfg.reward)
            if slot.state is not None and slot.executed is not None:
                slot.reward = r
                slot.rewards.append(r)
                if slot.learn_lost or (slot.seen and det.visible):
                    # What the plant says it ran is what was executed (saturation, time-outs).
                    executed = reading.applied_setpoints.get(dof.value, slot.executed)
                    samples[dof] = LearningSample(
                        seq=slot.seq,
                        stamp=reading.stamp,
                        state=list(slot.state),
                        action=executed,
                        reward=r,
                        next_state=list(s_next),
                    )
                    slot.seq += 1
            slot.state, slot.seen = s_next, det.visible
        return samples

    def act(self, lateness: float) -> Decision:
        """Phase 4 on the last sensed reading: propose, arbitrate, command, report."""
        assert self.reading is not None and self.detection is not None, "act before sense"
        proposed = {dof: self._propose(dof) for dof in Dof}
        executed = dict(proposed)
        overrides = self._wall_guard(executed) | self._lost_guard(executed)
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
        """No valid reading for too long: stop, forget the transition, say why."""
        self.stale_reason = reason
        for slot in self.learnt.values():
            slot.state = slot.proposed = slot.executed = None
        tick = self.tick
        return Decision(
            self._command(dict.fromkeys(Dof, 0.0), stamp),
            lambda: {
                dof: self._telemetry(slot, tick, lateness, "stale_sensor", reason, stamp)
                for dof, slot in self.learnt.items()
            },
        )

    # -- behaviours ----------------------------------------------------------------------

    def _propose(self, dof: Dof) -> float:
        assert self.detection is not None
        slot = self.learnt.get(dof)
        mode = self.cfg.dof(dof).controller
        if slot is None:
            return 0.0 if mode == "zero" else self._pd.act(dof, self.detection)
        if slot.layers is None:  # nothing learnt yet: explore
            return float(slot.actions[self.rng.integers(slot.actions.size)])
        if slot.held > 0 and slot.epsilon > 0.0 and slot.proposed is not None:
            slot.held -= 1
            return slot.proposed
        assert slot.state is not None
        s = slot.config.scale_state(np.asarray(slot.state))
        q = q_values(slot.layers, s, slot.scaled_actions)
        start = run_start_probability(slot.epsilon, slot.hold)
        choice, random = epsilon_greedy_one(q, start, self.rng)
        slot.held = slot.hold - 1 if random else 0
        return float(slot.actions[choice])

    def _wall_guard(self, setpoints: dict[Dof, float]) -> dict[Dof, str]:
        """Near the tank wall and facing it, no forward surge; why, per DOF it overrode."""
        wall, pose = self.cfg.wall, self.reading.pose if self.reading else None
        if not wall.enabled or pose is None or setpoints[Dof.X] <= 0.0:
            return {}
        r = math.hypot(pose.x, pose.y)
        facing_out = math.cos(pose.yaw - math.atan2(pose.y, pose.x)) > 0.0
        if r < wall.tank_radius - wall.margin or not facing_out:
            return {}
        setpoints[Dof.X] = 0.0
        return {Dof.X: "wall guard: stopped surging towards the tank wall"}

    def _lost_guard(self, setpoints: dict[Dof, float]) -> dict[Dof, str]:
        """Target lost: no surge and, with `search`, a full-rate turn towards the side it
        was last seen on; why, per DOF it overrode."""
        assert self.detection is not None
        lost, det = self.cfg.lost, self.detection
        if not lost.enabled or det.visible:
            return {}
        why: dict[Dof, str] = {}
        if setpoints[Dof.X] != 0.0:
            setpoints[Dof.X] = 0.0
            why[Dof.X] = "target lost: stopped surging until it is seen again"
        if lost.search:
            turn = math.copysign(self.cfg.dof(Dof.YAW).limit(Dof.YAW), det.position[Dof.YAW.axis])
            if setpoints[Dof.YAW] != turn:
                setpoints[Dof.YAW] = turn
                why[Dof.YAW] = "target lost: turning towards the side it was last seen on"
        return why

    def _mode(self, dof: Dof, slot: _Learnt, overrides: dict[Dof, str]) -> tuple[str, str]:
        if dof in overrides:
            return "override", overrides[dof]
        if slot.layers is None:
            return "no_weights", "no weights from a learner yet: random actions"
        mode = "learning" if slot.epsilon > 0 else "greedy"
        if not self.learner_alive:
            return mode, f"no learner alive: acting on the last good weights v{slot.version}"
        return mode, f"weights v{slot.version}"

    # -- messages ------------------------------------------------------------------------

    def _command(self, setpoints: dict[Dof, float], stamp: float) -> VelocityCommand:
        """The command, every set-point clamped to its DOF's configured limit."""
        limits = {d: self.cfg.dof(d).limit(d) for d in setpoints}
        cmd = VelocityCommand(
            seq=self.command_seq,
            stamp=stamp,
            setpoints={d.value: min(max(v, -limits[d]), limits[d]) for d, v in setpoints.items()},
            ttl=self.cfg.daemon.command_ttl * self.cfg.sample_time,
            source=self.cfg.behavior,
        )
        self.command_seq += 1
        self.tick += 1
        return cmd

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
            avg_reward_20=float(np.mean(slot.rewards)) if slot.rewards else None,
            epsilon=slot.epsilon,
            weights_version=slot.version,
            lateness=lateness,
            mode=mode,
            reason=reason,
            rejections=dict(self.rejections),
            learner_alive=self.learner_alive,
        )
