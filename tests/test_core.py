"""The SONQL core: database rule, network parity, update rule, policy, determinism, config."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from schemas import Weights
from sonqld.control import check_weights
from sonqld.core import SONQLConfig, batch_kernel, epsilon_greedy, forward_numpy, q_values
from sonqld.core.database import SampleDatabase
from sonqld.core.network import init_layers, select
from sonqld.core.policy import epsilon_greedy_one
from sonqld.core.sonql import SONQL
from sonqld.core.torch_network import augment, forward_torch, q_all_actions, to_torch

MOUNTAIN_CAR = {
    "state_low": (-1.2, -0.07),
    "state_high": (0.6, 0.07),
    "action_low": -1.0,
    "action_high": 1.0,
    "n_actions": 3,
}


def config(**overrides: object) -> SONQLConfig:
    return SONQLConfig.model_validate({**MOUNTAIN_CAR, **overrides})


keys = st.lists(
    st.tuples(*[st.floats(-1, 1, allow_nan=False, width=32)] * 4), min_size=1, max_size=60
)


@settings(max_examples=60, deadline=None)
@given(samples=keys, density=st.floats(0.05, 1.0))
def test_database_keeps_only_samples_farther_than_tau_from_each_newcomer(
    samples: list[tuple[float, float, float, float]], density: float
) -> None:
    db = SampleDatabase(1, state_dim=2, density=density, capacity=4)
    expected: list[np.ndarray] = []
    for s in samples:
        k = np.asarray(s, np.float32)
        evicted = db.insert(
            state=k[None, :2],
            action=k[None, 2],
            reward=k[None, 3],
            scaled_reward=k[None, 3],
            next_state=k[None, :2],
            terminal=np.zeros(1, bool),
        )
        survivors = [e for e in expected if np.linalg.norm(e - k) >= density]
        assert evicted[0] == len(expected) - len(survivors)
        expected = [*survivors, k]
        stored = db.key[0, db.valid[0]]
        assert db.sizes()[0] == len(expected)
        assert sorted(map(tuple, stored.tolist())) == sorted(
            map(tuple, np.asarray(expected).tolist())
        )


def test_database_size_follows_density_not_capacity() -> None:
    rng = np.random.default_rng(0)
    sizes = {}
    for density in (0.2, 0.4):
        db = SampleDatabase(1, state_dim=2, density=density, capacity=8)
        for _ in range(3000):
            k = rng.uniform(-1, 1, (1, 4)).astype(np.float32)
            db.insert(k[:, :2], k[:, 2], k[:, 3], k[:, 3], k[:, :2], np.zeros(1, bool))
        sizes[density] = int(db.sizes()[0])
    # A 4-D cube of side 2 covered at spacing τ: the count scales roughly as τ⁻⁴.
    assert 8 < sizes[0.2] / sizes[0.4] < 32
    assert db.capacity >= sizes[0.4]


@pytest.mark.parametrize("hidden", [(6,), (15, 15)])
def test_numpy_forward_matches_torch(hidden: tuple[int, ...]) -> None:
    cfg = config(hidden=hidden, n_actions=21)
    layers = init_layers(cfg.layer_sizes, np.random.default_rng(1), n_nets=3)
    states = np.random.default_rng(2).uniform(-1, 1, (3, 50, 2))
    actions = cfg.scale_action(cfg.actions())
    q_np = q_values(layers, states, actions)
    x = torch.tensor(
        np.concatenate(
            [np.repeat(states, actions.size, 1), np.tile(actions, 50)[None, :, None].repeat(3, 0)],
            axis=2,
        ),
        dtype=torch.float32,
    )
    q_torch = forward_torch(to_torch(layers), x).view(3, 50, actions.size).numpy()
    states_1 = torch.tensor(np.concatenate([states, np.ones((3, 50, 1))], 2), dtype=torch.float32)
    q_folded = q_all_actions(augment(layers), states_1, torch.tensor(actions, dtype=torch.float32))
    np.testing.assert_allclose(q_np, q_torch, atol=1e-5)
    np.testing.assert_allclose(q_np, q_folded.numpy(), atol=1e-5)
    single = q_values(select(layers, 1), states[1], actions)
    np.testing.assert_allclose(single, q_np[1], atol=1e-6)


def flat(layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    return np.concatenate([a.ravel() for layer in layers for a in layer])


def filled(
    cfg: SONQLConfig, n_nets: int = 2, n: int = 40, seed: int = 0, compiled: bool | None = None
) -> SONQL:
    agent = SONQL(cfg, n_nets=n_nets, seed=seed, compiled=compiled)
    rng = np.random.default_rng(seed + 100)
    for _ in range(n):
        s = rng.uniform(-1, 1, (n_nets, 2)) * [1.0, 0.07]
        agent.observe(
            s,
            rng.choice(cfg.actions(), n_nets),
            rng.choice([-1.0, 1.0], n_nets),
            np.clip(s * 0.95, [-1.2, -0.07], [0.6, 0.07]),
            rng.random(n_nets) < 0.1,
        )
    return agent


KERNELS = ["numba", "torch"]


def with_kernel(kernel: str) -> bool:
    """SONQL's `compiled` for `kernel`."""
    return kernel == "numba"


@pytest.mark.parametrize("td_clip", [None, 1.0], ids=["squared", "huber"])
@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("hidden", [(6,), (15, 15)])
def test_batch_update_is_one_gradient_step_on_the_summed_td_error(
    hidden: tuple[int, ...], kernel: str, td_clip: float | None
) -> None:
    """Against autograd: ½ Σ (Q − y)², or with `td_clip` κ the Huber loss of threshold κ."""
    cfg = config(hidden=hidden, density=1e-6, learning_rate=1e-3, td_clip=td_clip)
    agent = filled(cfg, compiled=with_kernel(kernel))
    assert agent.compiled == (kernel == "numba")
    params = [t.requires_grad_() for layer in to_torch(agent.online_layers()) for t in layer]
    layers = list(zip(params[::2], params[1::2], strict=True))
    db, n = agent.db, agent.db.used

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a[:, :n])

    def with_action(like: torch.Tensor, a: float) -> torch.Tensor:
        return torch.full_like(like, a)[..., None]

    with torch.no_grad():
        q_next = torch.stack(
            [
                forward_torch(
                    layers, torch.cat([t(db.next_state), with_action(t(db.action), a)], 2)
                )
                for a in cfg.scale_action(cfg.actions()).tolist()
            ],
            -1,
        )
        target = t(db.reward) + cfg.gamma * q_next.max(-1).values * ~t(db.terminal)
    q = forward_torch(layers, torch.cat([t(db.state), t(db.action)[..., None]], 2))
    if td_clip is None:
        loss = 0.5 * ((q - target) ** 2).sum()
    else:
        assert ((q - target).abs() > td_clip).any() and ((q - target).abs() < td_clip).any()
        loss = torch.nn.functional.huber_loss(q, target, reduction="sum", delta=td_clip)
    grads = torch.autograd.grad(loss, params)
    agent.learn()
    after = [torch.as_tensor(a) for layer in agent.online_layers() for a in layer]
    for p, g, a in zip(params, grads, after, strict=True):
        torch.testing.assert_close(a, (p - cfg.learning_rate * g).detach(), atol=1e-6, rtol=1e-5)
    assert agent.updates.tolist() == db.sizes().tolist()


@pytest.mark.parametrize("td_clip", [None, 1.0], ids=["squared", "huber"])
@pytest.mark.parametrize("hidden", [(6,), (15, 15), (40, 9), (70,)])
def test_compiled_batch_step_matches_torch_on_holes_terminals_and_clipped_targets(
    hidden: tuple[int, ...], td_clip: float | None
) -> None:
    """The fused step (numba), the CPU default, against the torch step over many iterations:
    130 samples (two blocks and a partial one) with evictions leaving holes, terminal
    samples, targets clipped by an over-estimating output bias, networks whose weights
    differ; with and without the TD errors clipped in the gradient."""
    cfg = config(
        hidden=hidden,
        density=0.35,
        gamma=0.9,
        clip_targets=True,
        learning_rate=3e-3,
        td_clip=td_clip,
    )
    compiled, plain = (filled(cfg, n_nets=3, n=130, compiled=c) for c in (True, False))
    assert compiled.compiled and not plain.compiled
    assert (~compiled.db.valid[:, : compiled.db.used]).any(), "no holes to skip"
    for agent in (compiled, plain):
        with torch.no_grad():
            agent.weights[-1][:, -1] += 12.0  # Q ≈ 12 > the bound 10: targets get clipped
    for _ in range(50):
        td = [agent.learn() for agent in (compiled, plain)]
        np.testing.assert_allclose(td[0], td[1], rtol=1e-4)
    np.testing.assert_allclose(
        flat(compiled.online_layers()), flat(plain.online_layers()), atol=2e-5
    )
    with pytest.raises(ValueError, match="compiled batch step needs"):
        SONQL(cfg.model_copy(update={"update": "sequential"}), compiled=True)


def test_sequential_and_batch_differ_only_at_second_order_in_alpha() -> None:
    """Both modes move the weights by α·Σ gradients plus O(α²): the gap shrinks like α."""

    def moves(mode: str, alpha: float) -> np.ndarray:
        agent = filled(config(update=mode, density=1e-6, learning_rate=alpha))
        before = agent.online_layers()
        agent.learn()
        after = agent.online_layers()
        return flat(after).astype(np.float64) - flat(before)

    gaps = []
    for alpha in (1e-3, 1e-4):
        batch, sequential = moves("batch", alpha), moves("sequential", alpha)
        gaps.append(np.linalg.norm(batch - sequential) / np.linalg.norm(batch))
    assert gaps[0] < 0.2
    assert gaps[1] < gaps[0] / 4


def test_same_seed_same_learner_bit_for_bit() -> None:
    runs = []
    for _ in range(2):
        agent = filled(config(update="sequential"), seed=7)
        for _ in range(3):
            agent.learn()
        runs.append(flat(agent.online_layers()))
    np.testing.assert_array_equal(runs[0], runs[1])
    other = filled(config(update="sequential"), seed=8)
    other.learn()
    assert not np.array_equal(runs[0], flat(other.online_layers()))


def test_averaged_weights_trail_the_online_ones() -> None:
    agent = filled(config(averaging=0.9))
    start = agent.greedy_layers()
    for _ in range(5):
        agent.learn()
    online, averaged = agent.online_layers(), agent.greedy_layers()
    w0, wo, wa = start[0][0], online[0][0], averaged[0][0]
    assert np.linalg.norm(wa - w0) < np.linalg.norm(wo - w0)
    assert not np.array_equal(wa, w0)


@pytest.mark.parametrize(
    ("update", "compiled"),
    [("batch", True), ("batch", False), ("sequential", False)],
    ids=["batch-numba-step", "batch-torch-step", "sequential"],
)
def test_weight_decay_shrinks_the_hidden_layers_after_the_step(update: str, compiled: bool) -> None:
    """One iteration with λ is the plain iteration, then each hidden weight and bias times
    1 − λ; the output layer is the plain one's."""
    plain, decayed = (
        filled(config(update=update, weight_decay=d), compiled=compiled) for d in (0.0, 1e-3)
    )
    plain.learn()
    decayed.learn()
    factor = np.float32(1.0 - 1e-3)
    *hidden_p, out_p = plain.online_layers()
    *hidden_d, out_d = decayed.online_layers()
    for (wp, bp), (wd, bd) in zip(hidden_p, hidden_d, strict=True):
        np.testing.assert_array_equal(wd, wp * factor)
        np.testing.assert_array_equal(bd, bp * factor)
    for p_arr, d_arr in zip(out_p, out_d, strict=True):
        np.testing.assert_array_equal(d_arr, p_arr)
    with pytest.raises(ValueError, match=r"less than or equal to 0\.01"):
        config(weight_decay=0.5)  # every weight gone in a few iterations


def test_epsilon_greedy_explores_at_rate_epsilon() -> None:
    rng = np.random.default_rng(0)
    q = np.tile(np.array([0.0, 1.0, 0.5]), (20000, 1))
    assert (epsilon_greedy(q, 0.0, rng) == 1).all()
    picks = epsilon_greedy(q, 0.3, rng)
    assert abs((picks != 1).mean() - 0.3 * 2 / 3) < 0.01
    assert set(np.unique(epsilon_greedy(q, 1.0, rng)).tolist()) == {0, 1, 2}


def test_the_one_state_choice_draws_exactly_as_the_batched_one() -> None:
    """The daemon's scalar path must leave every seeded run (parity, tests) unchanged."""
    q_rng = np.random.default_rng(1)
    batched, scalar = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(2000):
        q = q_rng.normal(size=21).astype(np.float32)
        assert epsilon_greedy_one(q, 0.3, scalar)[0] == epsilon_greedy(q[None], 0.3, batched)[0]
    assert scalar.random() == batched.random()


def test_forward_numpy_single_network_shapes() -> None:
    cfg = config(hidden=(6,), n_actions=21)
    layers = select(init_layers(cfg.layer_sizes, np.random.default_rng(0)), 0)
    q = forward_numpy(layers, np.zeros((5, 3), np.float32))
    assert q.shape == (5,)
    assert q_values(layers, np.zeros(2), cfg.scale_action(cfg.actions())).shape == (21,)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"state_high": (0.6,)}, "state_low has 2 entries but state_high has 1"),
        ({"state_low": (1.0, -0.07)}, "state variable 0"),
        ({"action_low": 1.0}, "action_low 1.0 must be below action_high"),
        ({"hidden": (15, 15, 15)}, "hidden"),
        ({"gamma": 1.0}, "gamma"),
        ({"update": "minibatch"}, "update"),
        ({"density": 0.0}, "density"),
        ({"epsilon": 1.5}, "epsilon"),
        ({"learning_rat": 0.1}, "learning_rat"),
        ({"td_clip": 0.0}, "td_clip"),
    ],
)
def test_invalid_configs_name_the_field(overrides: dict[str, object], message: str) -> None:
    with pytest.raises(ValidationError, match=message):
        config(**overrides)


@pytest.mark.parametrize("td_clip", [None, 0.01], ids=["squared", "huber"])
@pytest.mark.parametrize("hidden", [(6,), (15, 15)])
def test_sequential_step_on_one_sample_equals_the_batch_step(
    hidden: tuple[int, ...], td_clip: float | None
) -> None:
    """The compiled per-sample step and the torch full-batch step are the same arithmetic,
    the TD error's clip included."""
    after = {}
    for mode in ("batch", "sequential"):
        cfg = config(update=mode, hidden=hidden, learning_rate=0.05, td_clip=td_clip)
        agent = filled(cfg, n=1, compiled=False)
        squared_error = agent.learn()
        assert td_clip is None or (np.sqrt(squared_error) > td_clip).all(), "nothing clipped"
        after[mode] = flat(agent.online_layers())
    np.testing.assert_allclose(after["sequential"], after["batch"], rtol=1e-5, atol=1e-6)


def test_clipped_targets_keep_q_within_what_a_bounded_reward_allows() -> None:
    """With γ 0.9 and rewards in ±1, |Q| ≤ 10: a clipped learner fed an over-estimating
    network pulls its values back under the bound; an unclipped one keeps them above."""
    base = SONQLConfig(
        state_low=(-1.0,), state_high=(1.0,), action_low=-1.0, action_high=1.0,
        n_actions=3, hidden=(6,), gamma=0.9, epsilon=0.0, density=1e-9, learning_rate=1e-3,
    )  # fmt: skip
    assert base.target_range == (-np.inf, np.inf)
    clipped_cfg = base.model_copy(update={"clip_targets": True})
    assert clipped_cfg.target_range == pytest.approx((-10.0, 10.0))
    peaks = {}
    for name, cfg in (("plain", base), ("clipped", clipped_cfg)):
        agent = SONQL(cfg, seed=0)
        with torch.no_grad():
            agent.weights[-1][:, -1] = 30.0  # output bias: Q ≈ 30 everywhere
        rng = np.random.default_rng(0)
        for _ in range(20):
            s = rng.uniform(-1, 1, (1, 1))
            agent.observe(s, rng.uniform(-1, 1, 1), np.ones(1), s, np.zeros(1, bool))
        for _ in range(3000):
            agent.learn()
        q = q_values(agent.online_layers(), np.linspace(-1, 1, 11)[:, None], [-1.0, 0.0, 1.0])
        peaks[name] = float(np.abs(q).max())
    assert peaks["clipped"] <= 10.5 < peaks["plain"], peaks


def test_compiled_step_refuses_arrays_it_would_misread() -> None:
    agent = filled(config(), compiled=True)
    a = agent._database_arrays()
    c = agent.config
    args = [a["inputs"], a["next_inputs"], a["reward"], a["discount"], a["valid"]]
    for i, bad in ((2, a["reward"].astype(np.float64)), (0, a["inputs"][:, :, :-1].copy())):
        wrong = [*args[:i], bad, *args[i + 1 :]]
        with pytest.raises(ValueError, match="the compiled step needs a C-contiguous"):
            batch_kernel.batch_step(
                agent._numpy_views()[0],
                *wrong,
                agent.db.used,
                agent.scaled_actions_np,
                c.target_range,
                1e-3,
                c.error_bound,
            )


@pytest.mark.parametrize("kernel", KERNELS)
def test_value_scale_k_shrinks_the_hidden_step_by_k_squared(kernel: str) -> None:
    """A network learning k·Q, started from the same weights with its output layer times k,
    moves its output layer k times as far (it stays k times the other's) and its hidden
    layer k² times as far: what keeps the tanh units out of saturation."""
    k = 0.1
    compiled = with_kernel(kernel)
    plain = filled(config(hidden=(6,), learning_rate=0.05), compiled=compiled)
    scaled = filled(config(hidden=(6,), learning_rate=0.05, value_scale=k), compiled=compiled)
    np.testing.assert_array_equal(scaled.db.reward, k * plain.db.reward.astype(np.float32))
    with torch.no_grad():
        scaled.weights[-1].mul_(k)
    before = [[w.clone() for w in agent.weights] for agent in (plain, scaled)]
    td_plain, td_scaled = plain.learn(), scaled.learn()
    np.testing.assert_allclose(td_scaled, k**2 * td_plain, rtol=1e-4)
    (hidden_p, out_p), (hidden_s, out_s) = (
        [(w - w0).numpy() for w, w0 in zip(agent.weights, start, strict=True)]
        for agent, start in zip((plain, scaled), before, strict=True)
    )
    ulps = 4e-7  # a few float32 ulps of weights of order one: the rounding of w - w0
    assert np.abs(hidden_s).max() > 100 * ulps
    np.testing.assert_allclose(out_s, k * out_p, rtol=1e-3, atol=ulps)
    np.testing.assert_allclose(hidden_s, k**2 * hidden_p, rtol=1e-3, atol=ulps)


def test_value_scale_scales_the_target_bound() -> None:
    cfg = config(gamma=0.9, clip_targets=True, value_scale=0.1)
    assert cfg.target_range == pytest.approx((-1.0, 1.0))


def test_mirror_stores_the_mirror_image_unless_it_would_evict_the_sample() -> None:
    cfg = SONQLConfig(
        state_low=(-1.0, -1.0), state_high=(1.0, 1.0), action_low=-0.5, action_high=0.5,
        n_actions=21, hidden=(6,), density=0.4, update="sequential", mirror=True,
    )  # fmt: skip
    agent = SONQL(cfg, seed=0)
    far = agent.observe(
        np.array([[0.8, -0.3]]), np.array([0.25]), np.array([0.0]),
        np.array([[0.7, -0.2]]), np.zeros(1, bool),
    )  # fmt: skip
    db = agent.db
    stored = db.key[0, db.valid[0]]
    np.testing.assert_allclose(
        sorted(map(tuple, stored.tolist())),
        [(-0.8, 0.3, -0.5, 0.0), (0.8, -0.3, 0.5, 0.0)],
        rtol=1e-6,
    )
    np.testing.assert_allclose(sorted(db.next_state[0, db.valid[0], 0]), [-0.7, 0.7], rtol=1e-6)
    assert far[0] == 0
    # Near the centre the mirror image lies within τ: the executed sample replaces it.
    near = agent.observe(
        np.array([[0.05, 0.0]]), np.array([0.025]), np.array([1.0]),
        np.array([[0.0, 0.0]]), np.zeros(1, bool),
    )  # fmt: skip
    assert near[0] == 1
    assert agent.db.sizes()[0] == 3
    np.testing.assert_allclose(db.key[0, db.valid[0]][-1], [0.05, 0.0, 0.05, 1.0], rtol=1e-6)


def test_action_gap_lowers_each_target_by_beta_times_the_greedy_actions_lead() -> None:
    """Advantage learning's target: y − β (maxₐ' Q(s, a') − Q(s, a)), with the weights as they
    are before the step; the TD error the sweep reports is against that target."""
    beta = 0.25
    errors = {}
    for gap in (0.0, beta):
        cfg = config(update="sequential", hidden=(6,), gamma=0.9, action_gap=gap)
        agent = SONQL(cfg, seed=3)
        s, s_next = np.array([[-0.5, 0.01]]), np.array([[-0.45, 0.02]])
        agent.observe(s, np.array([-1.0]), np.array([1.0]), s_next, np.zeros(1, bool))
        layers = agent.online_layers()
        scaled_s = cfg.scale_state(s[0]).astype(np.float32)
        q_here = q_values(layers, scaled_s, agent.scaled_actions_np)
        q_next = q_values(
            layers, cfg.scale_state(s_next[0]).astype(np.float32), agent.scaled_actions_np
        )
        executed = q_here[0]  # action -1.0 is the first of the three
        lead = q_here.max() - executed
        assert lead > 1e-3, "the executed action must not be the greedy one for this check"
        target = 1.0 + 0.9 * q_next.max() - gap * lead
        errors[gap] = (float(agent.learn()[0]), float((executed - target) ** 2))
    for gap, (reported, expected) in errors.items():
        assert reported == pytest.approx(expected, rel=1e-4), gap
    assert errors[beta][0] != pytest.approx(errors[0.0][0], rel=1e-3)


def test_action_gap_needs_the_sequential_update() -> None:
    with pytest.raises(ValidationError, match="action_gap needs update='sequential'"):
        config(update="batch", action_gap=0.25)


@pytest.mark.parametrize("kernel", KERNELS)
def test_an_update_scales_an_output_layer_beyond_the_bound_back_inside_and_no_other(
    kernel: str,
) -> None:
    """An output layer whose |w| + |b| (a bound on |k·Q|) is past `output_bound`, which a
    daemon refuses, goes back inside with the next update, its shape kept; a network inside
    steps exactly as it would have."""
    cfg = config(hidden=(6,), gamma=0.9, value_scale=0.1)
    assert cfg.output_bound == pytest.approx(10.0)
    agent, untouched = (filled(cfg, compiled=with_kernel(kernel)) for _ in range(2))
    with torch.no_grad():
        agent.weights[-1][0] *= 40.0  # network 0 far beyond; network 1 as initialised
    stepped = agent.weights[-1][0].numpy().copy()
    agent.learn()
    untouched.learn()
    out = agent.weights[-1].numpy()
    reach = np.abs(out[0]).sum()
    assert 0.999 * cfg.output_bound < reach <= cfg.output_bound
    assert np.corrcoef(out[0].ravel(), stepped.ravel())[0, 1] > 0.99  # scaled, not reshaped
    np.testing.assert_array_equal(out[1], untouched.weights[-1].numpy()[1])
    layers = select(agent.greedy_layers(), 0)
    msg = Weights.from_arrays(layers, version=1, stamp=0.0, samples_seen=40, db_size=40)
    check_weights(msg, cfg)  # accepted
