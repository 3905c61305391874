"""Configuration of one SONQL learner: spaces, network, database and update rule.

Every range here doubles as a scaling: states, actions and rewards are mapped linearly to
[-1, 1] before they reach the network or the database, so that one density parameter τ means
the same thing on every variable (the paper's "normalised variables").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Self

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

MAX_HIDDEN_UNITS = 1024
"""Widest hidden layer a stream may ask for: SONQL's networks have tens of units; a spec
asking for millions would exhaust a learner's memory."""
MAX_HIDDEN_WEIGHT = 1e3
"""Largest |weight| of a hidden layer a learnt network has: beyond it a tanh unit is a step
(the learnt ones stay below 10). A daemon refuses weights beyond it (`control.check_weights`)."""
OUTPUT_BOUND_FACTOR = 10.0
"""How far beyond the reward's own bound on |k·Q| (`SONQLConfig.q_bound`) an output layer may
reach (`SONQLConfig.output_bound`)."""
RANGE_MARGIN = 0.1
"""Share of a range's span a sample's values may lie beyond it: real sensors overshoot a
little (noise, a velocity estimated from clipped positions); further is a broken peer."""


def within(values: Sequence[float], lows: Sequence[float], highs: Sequence[float]) -> bool:
    """Whether each value lies in its [low, high] widened by RANGE_MARGIN of the span on both
    sides (a NaN never does)."""
    return inside(values, *widened(lows, highs))


def widened(
    lows: Sequence[float], highs: Sequence[float]
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Each [low, high] widened by RANGE_MARGIN of its span on both sides: the bounds `within`
    checks, for a caller that checks many values against the same ranges (`inside`)."""
    spans = [hi - lo for lo, hi in zip(lows, highs, strict=True)]
    return (
        tuple(lo - RANGE_MARGIN * w for lo, w in zip(lows, spans, strict=True)),
        tuple(hi + RANGE_MARGIN * w for hi, w in zip(highs, spans, strict=True)),
    )


def inside(values: Sequence[float], lows: Sequence[float], highs: Sequence[float]) -> bool:
    """Whether each value lies in its [low, high] (a NaN never does)."""
    return all(lo <= x <= hi for x, lo, hi in zip(values, lows, highs, strict=False))


Bounds = tuple[tuple[float, ...], tuple[float, ...]]


@dataclass(frozen=True, slots=True)
class Ranges:
    """A stream's ranges widened once (`SONQLConfig.ranges`): what `out_of_range` checks, for
    a caller that checks every sample against the same ranges (the control tick)."""

    state: Bounds
    action: Bounds
    reward: Bounds

    def out_of_range(
        self,
        state: Sequence[float] = (),
        action: float | None = None,
        reward: float | None = None,
        next_state: Sequence[float] = (),
    ) -> bool:
        """Whether any given value lies beyond its widened range (or is NaN)."""
        return not (
            inside(state, *self.state)
            and inside(next_state, *self.state)
            and (action is None or inside((action,), *self.action))
            and (reward is None or inside((reward,), *self.reward))
        )


class LearningSettings(BaseModel):
    """How one stream learns: network, discount, exploration, database and update rule.

    What a behaviour's DOF does not fix: a config file's `[dofs.NAME.learning]` table. With
    the DOF's spaces (`SONQLConfig`) it is everything a learner needs.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    hidden: tuple[int, ...] = Field(
        default=(15, 15), min_length=1, max_length=2, description="tanh hidden-layer widths"
    )
    gamma: float = Field(default=0.95, ge=0.0, lt=1.0, description="discount factor")
    epsilon: float = Field(default=0.3, ge=0.0, le=1.0, description="exploration probability")
    density: float = Field(
        default=0.075, gt=0.0, description="τ: a new sample evicts stored ones closer than this"
    )
    update: Literal["batch", "sequential"] = Field(
        default="batch",
        description="sequential: the paper's one step per stored sample; batch: one full step",
    )
    learning_rate: float = Field(
        default=2e-4,
        gt=0.0,
        description="α on the summed squared TD error; the same α is the same step in both modes",
    )
    averaging: float = Field(
        default=0.0,
        ge=0.0,
        lt=1.0,
        description="Polyak averaging of the greedy network: 0 acts on the raw weights",
    )
    clip_targets: bool = Field(
        default=False,
        description="clip each TD target to the range a bounded reward allows, "
        "[reward_low, reward_high] / (1 - γ): a target outside it is extrapolation error of "
        "the max over actions, and feeding it back makes Q and the weights grow without bound",
    )
    value_scale: float = Field(
        default=1.0,
        gt=0.0,
        le=1.0,
        description="k: the network learns k·Q (rewards are stored times k), not Q. The greedy "
        "policy is the same function of Q; with the same per-sample α the output weights are k "
        "times smaller, so the hidden layer's steps shrink by k² and its tanh units stop "
        "saturating under large Q values (|Q| up to 1/(1 - γ))",
    )
    mirror: bool = Field(
        default=False,
        description="also store each sample's mirror image (-s, -a, r, -s') on the normalised "
        "variables: for a task whose dynamics and reward are symmetric about the state's centre "
        "(URIS yaw), so that the fitted Q and its greedy policy are symmetric too (the same turn, "
        "mirrored, for a target on either side)",
    )
    action_gap: float = Field(
        default=0.0,
        ge=0.0,
        lt=1.0,
        description="β of advantage learning (Baird 1999; Bellemare et al. 2016): each target "
        "is lowered by β (maxₐ' Q(s, a') − Q(s, a)), so that the actions the greedy one beats "
        "lose value and the gap between them grows; an approximation error then changes the "
        "greedy action less often. 0: the paper's Q-learning target. Sequential update only",
    )
    n_step: int = Field(
        default=1,
        ge=1,
        le=10,
        description="n: learn from n-step transitions (s_t, a_t, Σᵢ γⁱ r_t+i, s_t+n), folded from "
        "consecutive executed ones, with the target's discount γⁿ (uncorrected n-step "
        "Q-learning, as in Rainbow: Hessel et al. 2018). A reward reaches the states n ticks "
        "before it in one back-up, and each target leans on the network's estimate γⁿ⁻¹ less. "
        "A break (a missed or skipped transition, a terminal one) ends the fold early. 1: the "
        "paper's one-step target. Folded per stream (`sonqld.learning.StreamLearner`)",
    )
    td_clip: float | None = Field(
        default=None,
        gt=0.0,
        description="κ: each TD error enters the gradient clipped to ±κ (the Huber loss's "
        "gradient), so that a few samples far off their targets cannot swing the whole fit; "
        "None: the paper's squared error",
    )

    weight_decay: float = Field(
        default=0.0,
        ge=0.0,
        le=1e-2,
        description="λ: after each learning iteration the hidden layers' weights and biases "
        "shrink by this share (decoupled weight decay: Loshchilov & Hutter 2019), so that "
        "what the samples do not hold drifts back towards zero instead of growing a few units "
        "into steps that move the greedy policy late in learning. Beside the step α it is, to "
        "first order, an L2 penalty of λ/(2α) on the hidden layers, whatever the sweep rate "
        "(a free-running learner's or the benchmark's one sweep a sample). The output layer stays "
        "inside `output_bound` instead. 0: none (the paper's)",
    )

    @model_validator(mode="after")
    def _settings_are_consistent(self) -> Self:
        if self.action_gap > 0.0 and self.update != "sequential":
            raise ValueError("action_gap needs update='sequential' (the batch step has no gap)")
        if any(not 1 <= width <= MAX_HIDDEN_UNITS for width in self.hidden):
            raise ValueError(
                f"hidden layer widths must be 1 to {MAX_HIDDEN_UNITS}, got {list(self.hidden)}"
            )
        return self


class SONQLConfig(LearningSettings):
    """All SONQL hyper-parameters for one behaviour and one degree of freedom: the spaces
    (ranges double as scalings to [-1, 1]) and the learning settings."""

    state_low: tuple[float, ...] = Field(
        min_length=1, description="lower end of each state variable"
    )
    state_high: tuple[float, ...] = Field(
        min_length=1, description="upper end of each state variable"
    )
    action_low: float = Field(description="lowest action (e.g. a velocity set-point)")
    action_high: float = Field(description="highest action")
    n_actions: int = Field(ge=2, le=1001, description="discretisation of the action range")
    reward_low: float = -1.0
    reward_high: float = 1.0

    @model_validator(mode="after")
    def _ranges_are_consistent(self) -> Self:
        if len(self.state_low) != len(self.state_high):
            raise ValueError(
                f"state_low has {len(self.state_low)} entries but state_high has "
                f"{len(self.state_high)}: give one (low, high) pair per state variable"
            )
        for i, (lo, hi) in enumerate(zip(self.state_low, self.state_high, strict=True)):
            if not lo < hi:
                raise ValueError(
                    f"state variable {i}: state_low {lo} must be below state_high {hi}"
                )
        if not self.action_low < self.action_high:
            raise ValueError(
                f"action_low {self.action_low} must be below action_high {self.action_high}"
            )
        if not self.reward_low < self.reward_high:
            raise ValueError(
                f"reward_low {self.reward_low} must be below reward_high {self.reward_high}"
            )
        return self

    def ranges(self) -> Ranges:
        """The ranges widened by RANGE_MARGIN of their spans: finite but absurd values from a
        buggy or hostile peer stop at their `out_of_range`, before the scalings and the
        network."""
        return Ranges(
            widened(self.state_low, self.state_high),
            widened((self.action_low,), (self.action_high,)),
            widened((self.reward_low,), (self.reward_high,)),
        )

    @property
    def q_bound(self) -> float:
        """|k·Q| a bounded reward allows: value_scale · max |reward| / (1 - γ)."""
        reward = max(abs(self.reward_low), abs(self.reward_high))
        return self.value_scale * reward / (1.0 - self.gamma)

    @property
    def output_bound(self) -> float:
        """The largest |w| + |b| of the output layer, a bound on |k·Q| (tanh units, inputs in
        [-1, 1]), that a learnt network may have: OUTPUT_BOUND_FACTOR × `q_bound`. A daemon
        refuses weights beyond it (`control.check_weights`); SONQL keeps its own inside."""
        return OUTPUT_BOUND_FACTOR * self.q_bound

    @property
    def target_range(self) -> tuple[float, float]:
        """The range TD targets (of k·Q) are clipped to: all reals unless `clip_targets`."""
        if not self.clip_targets:
            return (-np.inf, np.inf)
        bound = self.value_scale / (1.0 - self.gamma)
        return (bound * self.reward_low, bound * self.reward_high)

    @property
    def error_bound(self) -> float:
        """The bound TD errors are clipped to in the gradient: infinite unless `td_clip`."""
        return np.inf if self.td_clip is None else self.td_clip

    @property
    def state_dim(self) -> int:
        return len(self.state_low)

    @property
    def layer_sizes(self) -> tuple[int, ...]:
        """Input (state ‖ action), hidden layers, one Q output."""
        return (self.state_dim + 1, *self.hidden, 1)

    def actions(self) -> NDArray[np.float64]:
        """The discretised action set, in the caller's units."""
        return np.linspace(self.action_low, self.action_high, self.n_actions)

    def scale_state(self, state: NDArray[np.floating]) -> NDArray[np.float64]:
        lo, hi = np.asarray(self.state_low), np.asarray(self.state_high)
        return _to_unit(np.asarray(state, dtype=np.float64), lo, hi)

    def scale_one_state(self, state: Sequence[float]) -> list[float]:
        """`scale_state` of one state in Python floats, the same arithmetic (each value taken
        as a float64 first, as there): a control tick scales one state, and numpy's calls cost
        more than the sums."""
        return [
            2.0 * (float(x) - lo) / (hi - lo) - 1.0
            for x, lo, hi in zip(state, self.state_low, self.state_high, strict=True)
        ]

    def scale_action(self, action: NDArray[np.floating] | float) -> NDArray[np.float64]:
        return _to_unit(np.asarray(action, dtype=np.float64), self.action_low, self.action_high)

    def scale_reward(self, reward: NDArray[np.floating] | float) -> NDArray[np.float64]:
        return _to_unit(np.asarray(reward, dtype=np.float64), self.reward_low, self.reward_high)

    def return_weight(self, steps: NDArray[np.integer]) -> NDArray[np.float64]:
        """Σᵢ₌₀ᵏ⁻¹ γⁱ for k = `steps`: a k-step return of rewards r lies within r times it."""
        k = np.asarray(steps, dtype=np.float64)
        return np.asarray((1.0 - self.gamma**k) / (1.0 - self.gamma), dtype=np.float64)


def _to_unit(
    x: NDArray[np.float64], lo: NDArray[np.float64] | float, hi: NDArray[np.float64] | float
) -> NDArray[np.float64]:
    return 2.0 * (x - lo) / (np.asarray(hi) - lo) - 1.0
