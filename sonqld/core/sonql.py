"""Semi-online neural Q-learning: the database, the network and its update, with no I/O.

One `SONQL` object holds `n_nets` independent learners that advance in lock-step (benchmark
trials side by side; the robot uses one). Per control step the caller `observe`s the executed
transition (phases 1-2 of the paper: assemble the sample, update the database) and calls
`learn` for one learning iteration (phase 3: back-propagate over *every* stored sample).
Proposing the next action (phase 4) uses `greedy_layers()` with the numpy forward pass.

Update modes, both on the summed squared TD error ½ Σᵢ (Q(sᵢ, aᵢ) − yᵢ)², with
yᵢ = rᵢ + γᵏ · maxₐ' Q(s'ᵢ, a') (just rᵢ for a terminal transition; k = 1 but for a sample
folding k transitions, `returns`):
- `sequential` (the paper): the samples in random order, one gradient step of α per sample,
  each target taken with the weights as they are at that moment.
- `batch`: one step of α on the whole sum, all targets from the same weights. To first order
  in α it is the same move (the sum of the per-sample gradients); it is one vectorised
  operation instead of one per sample.
With `td_clip` κ, each error enters the gradient clipped to ±κ (the Huber loss) in both modes.
With `action_gap` β (sequential only) each target is advantage learning's,
yᵢ − β (maxₐ Q(sᵢ, a) − Q(sᵢ, aᵢ)).
With `value_scale` k the network fits k·Q (the rewards are stored times k); with `mirror` the
database holds each sample's mirror image too. Both act in `observe`, before any update mode.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from numba import njit
from numpy.typing import NDArray

from sonqld.core import batch_kernel
from sonqld.core.config import MAX_HIDDEN_WEIGHT, SONQLConfig
from sonqld.core.database import SampleDatabase
from sonqld.core.identity import same_objects
from sonqld.core.network import Layers, init_layers, q_values
from sonqld.core.sequential import sequential_sweep
from sonqld.core.torch_network import (
    augment,
    forward_augmented,
    q_all_actions,
    unaugment,
    unaugment_arrays,
    unaugment_views,
)


class SONQL:
    """`n_nets` SONQL learners sharing one configuration, each with its own seed stream.

    The weights are kept augmented (see `torch_network.augment`): one batched matmul per layer.
    """

    def __init__(
        self,
        config: SONQLConfig,
        n_nets: int = 1,
        seed: int = 0,
        device: torch.device | str = "cpu",
        compiled: bool | None = None,
    ) -> None:
        """`compiled`: run the batch step fused, in numba (`batch_kernel`); None chooses it
        wherever it runs (the CPU), False keeps the torch step (a GPU's)."""
        self.config = config
        self.n_nets = n_nets
        self.device = torch.device(device)
        self.rng = np.random.default_rng(seed)
        self.db = SampleDatabase(n_nets, config.state_dim, config.density)
        self.weights = augment(init_layers(config.layer_sizes, self.rng, n_nets), self.device)
        self.average = [torch.zeros_like(w) for w in self.weights]
        """Exponential moving average of the weights since the first iteration (zero-started)."""
        self.scaled_actions = torch.tensor(
            config.scale_action(config.actions()), dtype=torch.float32, device=self.device
        )
        self.scaled_actions_np = self.scaled_actions.cpu().numpy()
        self._scaling, self._scaling_of = _scaling(config), config
        """`observe`'s scaling constants, and the config they are of (rebuilt if it is replaced)."""
        can_compile = (
            compiled is not False
            and config.update == "batch"
            and batch_kernel.supports(self.weights)
        )
        if compiled and not can_compile:
            raise ValueError("the compiled batch step needs update='batch' and the CPU")
        self.compiled = can_compile if compiled is None else compiled
        self._arrays: dict[str, NDArray[Any]] = {}
        self._arrays_key: tuple[int, ...] | None = None
        """`_database_key()` when `_arrays` were last current."""
        self._views_of: tuple[torch.Tensor, ...] = ()
        self._views: tuple[tuple[NDArray[np.float32], ...], ...] = ((), ())
        self._online_of: tuple[NDArray[np.float32], ...] = ()
        self._online: tuple[Layers, Layers] = ([], [])
        """`q_values`' layers: views of the weights `_online_of`, unaugmented, and C-contiguous
        copies of them, the operands `online_layers` gives the forward pass."""
        self.iterations = 0
        self.updates = np.zeros(n_nets, np.int64)
        """Per learner: samples back-propagated so far (the paper's "NN updates")."""

    def observe(
        self,
        state: NDArray[np.floating],
        action: NDArray[np.floating],
        reward: NDArray[np.floating],
        next_state: NDArray[np.floating],
        terminal: NDArray[np.bool_],
        seq: NDArray[np.int64] | None = None,
        steps: NDArray[np.int64] | None = None,
    ) -> NDArray[np.int64]:
        """Store one transition per learner (raw units); returns samples evicted.

        `steps` (default 1) says how many executed transitions each folds (`returns`): its
        reward is then their discounted sum, and its distance key uses the sum's mean per
        discounted step, so that τ means the same for every fold. With `mirror`, its mirror
        image goes in first, so that where the two lie closer than τ (near the centre) the
        transition as given is the one kept.
        """
        c = self.config
        n = self.n_nets
        k = np.ones(n, np.int64) if steps is None else np.asarray(steps, np.int64)
        x, u, r, x_next = (np.asarray(v, np.float64) for v in (state, action, reward, next_state))
        if x.shape != (n, c.state_dim) or x_next.shape != x.shape:
            raise ValueError(
                f"states and next states must be ({n}, {c.state_dim}), "
                f"got {x.shape} and {x_next.shape}"
            )
        if u.shape != (n,) or r.shape != (n,) or k.shape != (n,):
            raise ValueError(
                f"actions, rewards and steps must be ({n},), got {u.shape}, {r.shape}, {k.shape}"
            )
        if (k < 1).any():
            raise ValueError(f"a sample folds at least one transition, got steps {k.tolist()}")
        if self._scaling_of is not c:
            self._scaling, self._scaling_of = _scaling(c), c
        s, a, s_next, stored_reward, key_reward = _scaled_sample(x, u, r, x_next, k, self._scaling)
        done = np.asarray(terminal, bool)
        evicted = np.zeros(n, np.int64)
        if c.mirror:
            evicted += self._insert(-s, -a, stored_reward, key_reward, -s_next, done, seq, k)
        return evicted + self._insert(s, a, stored_reward, key_reward, s_next, done, seq, k)

    def learn(self) -> NDArray[np.float64]:
        """One learning iteration over every stored sample; returns the mean squared TD error."""
        n = self.db.used
        if n == 0:
            return np.zeros(self.n_nets)
        if self.config.update == "batch":
            td, valid = self._batch_update(n)
        else:
            td, valid = self._sequential_sweep(n)
        sizes, mean_squared = _td_summary(td, valid)
        self.updates += sizes
        self.iterations += 1
        self._bound_output()
        self._decay_hidden()
        self._update_average()
        return mean_squared

    def sound(self) -> bool:
        """Whether every weight, and its average, is a finite number a daemon accepts: no
        hidden one beyond MAX_HIDDEN_WEIGHT (each update keeps the output layer inside
        `output_bound`). A NaN fails both checks."""
        last = len(self.weights) - 1
        return all(
            bool(torch.isfinite(t).all())
            if i == last
            else float(t.abs().max()) <= MAX_HIDDEN_WEIGHT
            for ts in (self.weights, self.average)
            for i, t in enumerate(ts)
        )

    def greedy_layers(self) -> Layers:
        """The weights the greedy policy should act on (Polyak-averaged when configured).

        The average is bias-corrected, as Adam's moments are: it weighs only the weights that
        learning produced, never the random initial ones.
        """
        beta = self.config.averaging
        if beta == 0.0 or self.iterations == 0:
            return unaugment(self.weights)
        correction = 1.0 - beta**self.iterations
        return unaugment([w / correction for w in self.average])

    def online_layers(self) -> Layers:
        """The weights as the last update left them."""
        if self.device.type != "cpu":
            return unaugment(self.weights)
        return unaugment_arrays(self._numpy_views()[0])

    def q_values(self, scaled_state: NDArray[np.floating]) -> NDArray[np.float32]:
        """Q(s, a) of every action under the online weights, one state a learner (T, S) →
        (T, A): `network.q_values(self.online_layers(), ...)`'s float32 values, the layers
        copied into arrays kept between calls (built anew, they cost a third of acting's time
        in the benchmark's loop). The arrays are refreshed on the next call: not for keeping."""
        if self.device.type != "cpu":
            return q_values(self.online_layers(), scaled_state, self.scaled_actions_np)
        views = self._numpy_views()[0]
        if not same_objects(self._online_of, views):
            unaugmented = unaugment_views(views)
            self._online = (unaugmented, [(w.copy(), b.copy()) for w, b in unaugmented])
            self._online_of = views
        for (w_from, b_from), (w, b) in zip(*self._online, strict=True):
            np.copyto(w, w_from)
            np.copyto(b, b_from)
        return q_values(self._online[1], scaled_state, self.scaled_actions_np)

    def _database_key(self) -> tuple[int, ...]:
        db = self.db
        arrays = (db.state, db.action, db.reward, db.next_state, db.terminal, db.steps, db.valid)
        return (id(db), db.changes, *map(id, arrays))

    def _database_arrays(self) -> dict[str, NDArray[Any]]:
        """The stored samples as the updates read them, each (T, capacity, ...): network inputs
        [s, a, 1], target inputs [s', 1], reward, discount (γ^steps, 0 where terminal) and
        validity; the samples are the prefix [:, :db.used], nothing valid lies beyond it.

        Built when the database is new, grown or replaced; `observe` then writes each new
        sample's slot (rebuilding them every iteration cost a third of the compiled step).
        Code that writes the database's arrays in place without `insert` must bump
        `db.changes`.
        """
        if self._arrays_key != self._database_key():
            db, t, capacity = self.db, self.n_nets, self.db.capacity
            ones = np.ones((t, capacity, 1), np.float32)
            self._arrays = {
                "inputs": np.concatenate([db.state, db.action[:, :, None], ones], axis=2),
                "next_inputs": np.concatenate([db.next_state, ones], axis=2),
                "reward": db.reward,
                "discount": _discounts(db.terminal, db.steps, self.config.gamma),
                "valid": db.valid,
            }
            self._arrays_key = self._database_key()
        return self._arrays

    def _insert(self, *sample: Any) -> NDArray[np.int64]:
        """`db.insert`, writing the new samples into `_database_arrays` where they are current."""
        current = self._arrays_key == self._database_key()
        evicted = self.db.insert(*sample)
        if current and self._arrays["valid"] is self.db.valid:  # not grown
            db, a = self.db, self._arrays
            _write_inputs(
                db.slots,
                (db.state, db.action, db.next_state, db.terminal, db.steps),
                (a["inputs"], a["next_inputs"], a["discount"]),
                self.config.gamma,
            )
            self._arrays_key = self._database_key()
        return evicted

    def _database_tensors(self, n: int) -> dict[str, torch.Tensor]:
        """The prefix [:, :n] of `_database_arrays` as tensors on the learner's device."""
        return {
            name: torch.as_tensor(np.ascontiguousarray(a[:, :n]), device=self.device)
            for name, a in self._database_arrays().items()
        }

    def _batch_update(self, n: int) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """One batch step, compiled or in torch; returns the TD errors (T, n) and validity."""
        if self.compiled:
            a, c = self._database_arrays(), self.config
            arrays = (a["inputs"], a["next_inputs"], a["reward"], a["discount"], a["valid"])
            bounds = (c.target_range, c.learning_rate, c.error_bound)
            weights = self._numpy_views()[0]
            td = batch_kernel.batch_step(weights, *arrays, n, self.scaled_actions_np, *bounds)
            return td, a["valid"][:, :n]
        batch = self._database_tensors(n)
        td_t = self._step(
            batch["inputs"],
            batch["next_inputs"],
            batch["reward"],
            batch["discount"],
            batch["valid"],
        )
        return td_t.cpu().numpy(), batch["valid"].cpu().numpy()

    def _sequential_sweep(self, n: int) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
        """Each learner visits its own samples in its own random order, one step per sample.

        Returns the TD errors (T, n) and the validity mask. numpy only: at ≈ 50 samples the
        sweep itself takes tens of µs, so a torch call or a conversion would be the cost.
        """
        if self.device.type != "cpu":
            raise ValueError("the sequential update runs on the CPU; use update='batch' on a GPU")
        a = self._database_arrays()
        valid = a["valid"][:, :n]
        keys = self.rng.random((self.n_nets, n)) + ~valid  # invalid slots sort last
        td = np.zeros((self.n_nets, n), np.float32)
        sequential_sweep(
            tuple(w.numpy() for w in self.weights),
            a["inputs"],
            a["next_inputs"],
            a["reward"],
            a["discount"],
            np.argsort(keys, axis=1),
            valid.sum(axis=1).astype(np.int64),
            self.scaled_actions_np,
            self.config.learning_rate,
            td,
            parallel=self.n_nets > 1,
            target_range=self.config.target_range,
            error_bound=self.config.error_bound,
            action_gap=self.config.action_gap,
        )
        return td, valid

    def _step(
        self,
        inputs: torch.Tensor,
        next_inputs: torch.Tensor,
        reward: torch.Tensor,
        discount: torch.Tensor,
        mask: torch.Tensor,
    ) -> torch.Tensor:
        """One gradient step of α on ½ Σ (Q − y)² over the samples where `mask` is set
        (each error clipped to `error_bound` in the gradient).

        `inputs` (T, N, S + 2) are [s, a, 1] and `next_inputs` (T, N, S + 1) are [s', 1].
        Back-propagation is written out: tanh layers, linear output.
        Returns the TD errors (Q − y) before the step.
        """
        c = self.config
        with torch.no_grad():
            best_next = q_all_actions(self.weights, next_inputs, self.scaled_actions).amax(dim=2)
            target = (reward + best_next * discount).clamp_(*c.target_range)
            activations = forward_augmented(self.weights, inputs)
            td = activations.pop()[..., 0] - target
            error = td if c.td_clip is None else td.clamp(-c.td_clip, c.td_clip)
            delta = (error * mask).unsqueeze(2)
            for i in range(len(self.weights) - 1, -1, -1):
                w, h_in = self.weights[i], activations[i]
                grad = torch.bmm(h_in.transpose(1, 2), delta)
                if i > 0:
                    delta = torch.bmm(delta, w.transpose(1, 2)).mul_(1.0 - h_in * h_in)
                w.sub_(grad, alpha=c.learning_rate)
        return td

    def _bound_output(self) -> None:
        """Scale each network's output layer back to |w| + |b| ≤ `config.output_bound` where
        an update took it beyond: its daemon would refuse such weights (`check_weights`), and
        many updates on a few samples (a free-running learner's first seconds) can get there.
        Scaled a hair inside (1e-5), so that float32 rounding cannot leave it a hair beyond;
        inside the bound, as learning is once it settles, it changes nothing."""
        bound = np.float32(self.config.output_bound * (1.0 - 1e-5))
        if self.device.type != "cpu":
            with torch.no_grad():
                out = self.weights[-1]
                reach = out.abs().sum(dim=(1, 2), keepdim=True)
                out.mul_(torch.clamp(float(bound) / reach, max=1.0))  # inside: times 1 exactly
            return
        out_np = self._numpy_views()[0][-1]
        if _surely_within(out_np, float(bound)):
            return
        reach_np = np.abs(out_np).sum(axis=(1, 2))
        beyond = reach_np > bound
        if beyond.any():
            out_np[beyond] *= (bound / reach_np[beyond])[:, None, None]

    def _decay_hidden(self) -> None:
        """Shrink the hidden layers by `weight_decay` (each weight times 1 − λ)."""
        decay = self.config.weight_decay
        if decay == 0.0:
            return
        factor = np.float32(1.0 - decay)
        if self.device.type != "cpu":
            with torch.no_grad():
                for w in self.weights[:-1]:
                    w.mul_(float(factor))
            return
        for w_np in self._numpy_views()[0][:-1]:
            w_np *= factor

    def _update_average(self) -> None:
        beta = self.config.averaging
        if beta == 0.0:
            return
        if self.device.type != "cpu":
            with torch.no_grad():
                for average, w in zip(self.average, self.weights, strict=True):
                    average.lerp_(w, 1.0 - beta)
            return
        weight_views, average_views = self._numpy_views()
        _lerp(average_views, weight_views, np.float32(1.0 - beta))

    def _numpy_views(self) -> tuple[tuple[NDArray[np.float32], ...], ...]:
        """The CPU weights and their average as numpy views, built again only when a list
        or a tensor in it is replaced (as `learning` does on a restore): building them costs
        more than averaging a few hundred weights."""
        tensors = (*self.weights, *self.average)
        if not same_objects(self._views_of, tensors):
            views = tuple(t.numpy() for t in tensors)
            self._views = (views[: len(self.weights)], views[len(self.weights) :])
            self._views_of = tensors
        return self._views


@njit(cache=True, fastmath={"contract"})
def _lerp(averages, weights, weight):  # type: ignore[no-untyped-def]
    """torch's `average.lerp_(w, weight)` on the CPU, bit for bit (one rounding of the product
    and the sum, a fused multiply-add where the CPU has one), without its per-call cost."""
    small = abs(weight) < 0.5
    for k in range(len(averages)):
        average, w = averages[k].reshape(-1), weights[k].reshape(-1)
        for i in range(average.size):
            if small:
                average[i] = average[i] + weight * (w[i] - average[i])
            else:
                average[i] = w[i] + (weight - np.float32(1.0)) * (w[i] - average[i])


def warm(hidden_layers: int) -> None:
    """Compile every numba function a CPU learner's samples go through (observe, the batch
    step, the average), for networks of `hidden_layers` hidden layers, or load them from
    numba's cache: the first compile on a machine takes ≈ 25 s, and a learner spends it
    before it announces itself (a lock-step daemon waits only seconds for weights)."""
    config = SONQLConfig(
        state_low=(-1.0,),
        state_high=(1.0,),
        action_low=-1.0,
        action_high=1.0,
        n_actions=2,
        hidden=(2,) * hidden_layers,
    )
    agent = SONQL(config)
    for x in (-0.5, 0.5):  # the second insert writes the update's inputs in place
        one = np.full((1, 1), x)
        ints = np.zeros(1, np.int64), np.ones(1, np.int64)
        agent.observe(one, np.zeros(1), np.ones(1), one, np.zeros(1, bool), *ints)
        agent.learn()


def _scaling(config: SONQLConfig) -> tuple[Any, ...]:
    """`_scaled_sample`'s constants from a config: bounds, value scale, γ."""
    return (
        np.asarray(config.state_low, np.float64),
        np.asarray(config.state_high, np.float64),
        *(float(x) for x in (config.action_low, config.action_high)),
        *(float(x) for x in (config.reward_low, config.reward_high)),
        float(config.value_scale),
        float(config.gamma),
    )


@njit(cache=True)
def _scaled_sample(state, action, reward, next_state, steps, scaling):  # type: ignore[no-untyped-def]
    """`observe`'s scaling in one call, the arithmetic of `SONQLConfig.scale_*` and
    `return_weight` in float64, each result rounded once to float32: the scaled state, action
    and next state, the stored reward (times `value_scale`) and the distance key's reward."""
    low, high, a_low, a_high, r_low, r_high, value_scale, gamma = scaling
    n, width = state.shape
    s = np.empty((n, width), np.float32)
    s_next = np.empty((n, width), np.float32)
    a = np.empty(n, np.float32)
    stored = np.empty(n, np.float32)
    key = np.empty(n, np.float32)
    for t in range(n):
        for j in range(width):
            span = high[j] - low[j]
            s[t, j] = 2.0 * (state[t, j] - low[j]) / span - 1.0
            s_next[t, j] = 2.0 * (next_state[t, j] - low[j]) / span - 1.0
        a[t] = 2.0 * (action[t] - a_low) / (a_high - a_low) - 1.0
        stored[t] = reward[t] * value_scale
        weight = (1.0 - gamma ** np.float64(steps[t])) / (1.0 - gamma)
        key[t] = 2.0 * (reward[t] / weight - r_low) / (r_high - r_low) - 1.0
    return s, a, s_next, stored, key


@njit(cache=True, inline="always")
def _discount(terminal, steps, gamma):  # type: ignore[no-untyped-def]
    """A sample's discount on its target: γ^steps (a fold of `steps` transitions), 0 where
    it ends the episode; in float64, rounded once to float32 where it is stored."""
    return 0.0 if terminal else gamma ** np.float64(steps)


@njit(cache=True)
def _discounts(terminal, steps, gamma):  # type: ignore[no-untyped-def]
    """`_discount` of every slot of the database's arrays (T, capacity), as float32."""
    out = np.empty(terminal.shape, np.float32)
    for t in range(terminal.shape[0]):
        for n in range(terminal.shape[1]):
            out[t, n] = _discount(terminal[t, n], steps[t, n], gamma)
    return out


@njit(cache=True)
def _write_inputs(slot, stored, inputs, gamma):  # type: ignore[no-untyped-def]
    """The update's arrays (`_database_arrays`) at each row's newly written slot: [s, a] into
    the inputs, s' into the target inputs, and the discount (γ^steps, 0 where terminal)."""
    state, action, next_state, terminal, steps = stored
    inputs, next_inputs, discount = inputs
    width = state.shape[2]
    for t in range(slot.size):
        n = slot[t]
        inputs[t, n, :width] = state[t, n]
        inputs[t, n, width] = action[t, n]
        next_inputs[t, n, :width] = next_state[t, n]
        discount[t, n] = _discount(terminal[t, n], steps[t, n], gamma)


@njit(cache=True)
def _surely_within(out, bound):  # type: ignore[no-untyped-def]
    """Whether every network's Σ |w| + |b| (out: (T, in + 1, 1)) lies so far below `bound`
    that its float32 sum (`_bound_output`'s, whatever its order) does too: summed in float64,
    with room for float32's rounding of n terms, n · 2⁻²³ relative. One call where numpy's
    reduction, comparison and test cost four; False sends the caller to that exact check."""
    n_nets, n_in, n_out = out.shape
    room = 1.0 + n_in * n_out * 2.0**-23
    for t in range(n_nets):
        reach = 0.0
        for i in range(n_in):
            for o in range(n_out):
                reach += abs(np.float64(out[t, i, o]))
        if not reach * room <= bound:  # NaN: not within
            return False
    return True


@njit(cache=True)
def _td_summary(td, valid):  # type: ignore[no-untyped-def]
    """Per learner: the samples updated (its database's size: nothing valid lies past the
    prefix) and the mean of their squared TD errors (0 for none), summed in float64."""
    n_nets, n = valid.shape
    sizes = np.zeros(n_nets, np.int64)
    mean_squared = np.zeros(n_nets, np.float64)
    for t in range(n_nets):
        total = 0.0
        for k in range(n):
            if valid[t, k]:
                sizes[t] += 1
                total += np.float64(td[t, k]) ** 2
        mean_squared[t] = total / max(sizes[t], 1)
    return sizes, mean_squared
