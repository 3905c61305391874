"""The mountain car against gymnasium, the evaluation, and a short SONQL learning run."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv as GymMountainCar
from gymnasium.utils.env_checker import check_env
from numpy.typing import NDArray

from plant_sim import mountain_car as mc
from sonqld.appconfig import CONFIG_DIR, load
from sonqld.core import SONQLConfig, q_values
from sonqld.core.network import Layers, init_layers, select
from sonqld_bench import mountain_car as bench
from sonqld_bench.evaluation import (
    episode_lengths,
    fixed_starts,
    fresh_starts,
    greedy_lengths,
    greedy_lengths_torch,
)


def test_dynamics_match_gymnasium_step_for_step() -> None:
    rng = np.random.default_rng(0)
    ours = gym.make("sonqld/MountainCar-v0").unwrapped
    reference = GymMountainCar()
    for episode in range(20):
        obs, _ = ours.reset(seed=episode)
        reference.reset(seed=episode)
        reference.state = np.asarray(obs, dtype=np.float64)
        ours._state = np.asarray(obs, dtype=np.float64)  # both from the same float32 start
        for _ in range(200):
            action = rng.integers(0, 3)
            o1, r1, term1, trunc1, _ = ours.step(np.int64(action))
            o2, _r2, term2, _, _ = reference.step(int(action))
            np.testing.assert_array_equal(o1, o2)
            assert term1 == term2
            assert r1 == (1.0 if term1 else -1.0)
            if term1 or trunc1:
                break


def test_env_passes_gymnasium_checker_and_starts_anywhere() -> None:
    env = mc.MountainCarEnv()
    check_env(env, skip_render_check=True)
    starts = np.array([env.reset(seed=s)[0] for s in range(500)])
    assert starts[:, 0].min() < -1.1 and starts[:, 0].max() > 0.4
    assert starts[:, 1].min() < -0.06 and starts[:, 1].max() > 0.06
    with pytest.raises(ValueError, match="action must be 0, 1 or 2"):
        env.step(np.int64(3))


def test_forward_policy_matches_the_paper() -> None:
    lengths = episode_lengths(lambda p, v: np.full(p.shape, 2), *fixed_starts(10_000))
    assert 85.0 < lengths.mean() < 87.0  # the paper: 86


def test_batched_greedy_evaluation_matches_the_single_network_one() -> None:
    cfg = bench.MOUNTAIN_CAR
    layers = init_layers(cfg.layer_sizes, np.random.default_rng(3), n_nets=4)
    p, v = fixed_starts(300)
    batched = greedy_lengths(layers, cfg, np.tile(p, (4, 1)), np.tile(v, (4, 1)))
    actions = cfg.scale_action(cfg.actions())
    for t in range(4):
        net = select(layers, t)
        single = episode_lengths(
            lambda pp, vv, net=net: q_values(
                net, cfg.scale_state(np.stack([pp, vv], 1)), actions
            ).argmax(1),
            p,
            v,
        )
        np.testing.assert_array_equal(batched[t], single)


def test_greedy_kernel_matches_the_torch_evaluation() -> None:
    """The numba kernel against the numpy/torch loop it replaced, on random networks (long
    episodes, many cut at 200) and on networks of 1 and 2 hidden layers; starts fewer than its
    lanes and many more, so that lanes refill and run dry; two actions (forces −1 and 0) as
    well as three, since the kernel is compiled per action count."""
    for hidden, seed, n_actions in (((15, 15), 0, 3), ((8,), 1, 2), ((15, 15, 15), 2, 3)):
        cfg = bench.MOUNTAIN_CAR.model_copy(update={"hidden": hidden, "n_actions": n_actions})
        layers = init_layers(cfg.layer_sizes, np.random.default_rng(seed), n_nets=3)
        for n in (5, 700):
            p, v = fresh_starts((seed, n), 3 * n)
            p, v = p.reshape(3, n), v.reshape(3, n)
            kernel = greedy_lengths(layers, cfg, p, v)
            reference = greedy_lengths_torch(layers, cfg, p, v)
            # they may part only where two actions' Q tie within float32 rounding
            assert (kernel != reference).mean() < 0.002
            assert abs(kernel.mean() - reference.mean()) < 0.2


def test_the_kernels_wide_tanh_is_rational_tanh_bit_for_bit() -> None:
    """`_tanh_block` (LLVM vector instructions) against `rational_tanh` (numba's scalar code)
    on values across the clamp, zeros and tiny ones."""
    import numba

    from sonqld.core.batch_kernel import rational_tanh
    from sonqld_bench.evaluation import TANH_WIDTH, _tanh_block

    @numba.njit
    def wide(x):  # type: ignore[no-untyped-def]
        y = x.copy()
        for i in range(0, y.size, TANH_WIDTH):
            _tanh_block(y, i)
        return y

    @numba.njit
    def scalar(x):  # type: ignore[no-untyped-def]
        y = np.empty_like(x)
        for i in range(x.size):
            y[i] = rational_tanh(x[i])
        return y

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 3, 4000), [0.0, -0.0, 1e-30, -1e-30, 7.9, -7.9, 50, -50]])
    x = np.resize(x, -(-x.size // TANH_WIDTH) * TANH_WIDTH).astype(np.float32)
    np.testing.assert_array_equal(wide(x).view(np.int32), scalar(x).view(np.int32))


def test_the_daemons_mountain_car_learns_with_the_benchmarks_settings() -> None:
    """deploy/config/mountain-car.toml spells out the benchmark's SONQLConfig for a tool that
    drives the car over Zenoh: the two must not drift apart."""
    cfg = load(CONFIG_DIR / "mountain-car.toml")
    assert cfg.sonql(cfg.behaviour(), "force") == bench.MOUNTAIN_CAR


@pytest.mark.parametrize(
    ("config", "dof"), [("mountain-car.toml", "force"), ("uris-yaw.toml", "yaw")]
)
def test_a_spec_names_only_the_settings_off_their_defaults(config: str, dof: str) -> None:
    """A learner refuses a setting it does not know: an older one must still take the spec of
    a daemon that leaves a newer setting at its default. The learner's config from the spec is
    the daemon's all the same."""
    from sonqld.daemon import stream_spec

    cfg = load(CONFIG_DIR / config)
    behaviour = cfg.behaviour()
    sonql = stream_spec(cfg, behaviour, dof).sonql
    assert SONQLConfig.model_validate(sonql) == cfg.sonql(behaviour, dof)
    assert {"state_low", "state_high", "action_low", "action_high", "n_actions"} <= set(sonql)
    decay = cfg.sonql(behaviour, dof).weight_decay
    assert ("weight_decay" in sonql) == (decay != 0.0)  # the car decays; URIS does not


def test_more_actions_than_the_car_has_forces_is_an_error() -> None:
    cfg = bench.MOUNTAIN_CAR.model_copy(update={"n_actions": 5})
    layers = init_layers(cfg.layer_sizes, np.random.default_rng(0), n_nets=1)
    p, v = fixed_starts(10)
    with pytest.raises(ValueError, match="the mountain car has 3 actions, the config 5"):
        greedy_lengths(layers, cfg, p[None], v[None])


def test_fresh_starts_are_seeded_and_differ_from_the_fixed_set() -> None:
    a, b = fresh_starts((0, 4, 1), 1000), fresh_starts((0, 4, 1), 1000)
    np.testing.assert_array_equal(a[0], b[0])
    assert not np.array_equal(fresh_starts((0, 4, 2), 1000)[0], a[0])
    assert not np.array_equal(fixed_starts(1000)[0], a[0])


def test_short_sonql_run_beats_the_random_and_forward_policies() -> None:
    run = bench.train_sonql(
        bench.MOUNTAIN_CAR,
        n_trials=3,
        iterations=4000,
        seed=5,
        eval_every=1000,
        eval_episodes=100,
        final_episodes=1000,
        fresh_episodes=2000,
    )
    random_policy = np.mean(
        bench.fixed_policy_lengths(lambda rng, n: rng.integers(0, 3, n), 1, 0, episodes=1000)
    )
    assert random_policy > 150
    # Forward: 86, random: ≈ 164. One trial's outcome after 4,000 iterations is chaotic in the
    # last bits, which vary with the machine and the step (compiled or torch): in a fresh
    # process 54.9, 67.2, 69.2 (seed 6: 56.2, 69.6, 56.7); so better than forward on
    # average, better than random in every trial. (At 3,000 iterations the benchmark's
    # config, its TD errors clipped, has not got there yet: 86.5, 93.4, 83.3.)
    assert np.mean(run.final_10k) < 80 and max(run.final_10k) < 150
    # the headline: each trial on its own 2,000 fresh starts, its standard error beside it
    assert np.mean(run.final_fresh) < 80 and max(run.final_fresh) < 150
    assert all(0.0 < se < 2.0 for se in run.final_fresh_se)
    summary = run.summary()
    assert summary["mean"] == pytest.approx(np.mean(run.final_fresh))
    assert summary["fixed_10k"]["mean"] == pytest.approx(np.mean(run.final_10k))
    assert summary["fresh_episodes"] == 2000
    assert run.iterations == [1000, 2000, 3000, 4000]
    assert 100 < np.mean(run.db_sizes[-1]) < 470


def test_training_is_reproducible_under_a_seed() -> None:
    def final(seed: int) -> list[float]:
        return bench.train_sonql(
            bench.MOUNTAIN_CAR,
            2,
            iterations=300,
            seed=seed,
            eval_every=300,
            final_episodes=200,
            fresh_episodes=500,
        ).final_fresh

    assert final(1) == final(1)
    assert final(1) != final(2)


def test_one_pool_serves_several_runs_as_their_own_pools_would() -> None:
    """`sonqld bench mountain-car` starts its workers once: a run on them gives what it gives
    alone, its progress counted from 0 again."""
    config, steps = bench.MOUNTAIN_CAR, []
    with bench.start_workers(2) as workers:
        first = bench.train_sonql_parallel(config, 2, 60, 5, 30, workers, fresh_episodes=200)
        second = bench.train_sonql_parallel(
            config, 2, 60, 6, 30, workers, steps.append, fresh_episodes=200
        )
    for run, seed in ((first, 5), (second, 6)):
        alone = bench.train_sonql(config, 2, 60, seed, 30, fresh_episodes=200)
        assert run.final_fresh == alone.final_fresh and run.lengths == alone.lengths
    assert second.fresh_episodes == 200 and sum(steps) == 60


def test_the_benchmark_s_main_process_never_imports_torch() -> None:
    """It only schedules the workers (which import torch, ≈ 1.4 s each) and writes results."""
    probe = (
        "import sys, sonqld.cli, sonqld_bench.run; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'torch'))"
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def pumping_network(cfg: SONQLConfig, gain: float = 200.0) -> Layers:
    """A greedy policy that pushes the way the car moves (right when it stands still): from
    most starts it swings up the left slope into the wall, where the car stops."""
    (w1, b1), (w2, b2), (w3, b3) = init_layers(cfg.layer_sizes, np.random.default_rng(0))
    for w, b in ((w1, b1), (w2, b2), (w3, b3)):
        w[:], b[:] = 0.0, 0.0
    w1[0, 0, 2] = gain  # u0 = sign(a)
    w1[0, 1, 1] = gain  # u1 = sign(v)
    w2[0, 0, :2], b2[0, 0] = gain, -1.5 * gain  # a and v both positive
    w2[0, 1, :2], b2[0, 1] = -gain, -1.5 * gain  # both negative
    w2[0, 2, 0] = 0.1  # a itself: the tie at v = 0 goes to the right
    w3[0, 0, :3] = 1.0, 1.0, 0.1
    return [(w1, b1), (w2, b2), (w3, b3)]


def test_the_kernel_ends_episodes_at_the_wall_with_the_walls_own_length() -> None:
    """Every car that hits the left wall stops in the same state, so the kernel runs that
    episode once per network and ends the others there: their lengths must be those of the
    plain step-by-step loop, on a policy that hits the wall from most starts."""
    cfg = bench.MOUNTAIN_CAR
    net = pumping_network(cfg)
    p, v = fresh_starts((0, 9), 2000)
    actions = cfg.scale_action(cfg.actions())

    def policy(pp: NDArray[np.float64], vv: NDArray[np.float64]) -> NDArray[np.int64]:
        return q_values(net, cfg.scale_state(np.stack([pp, vv], 1)), actions).argmax(1)

    hit = np.zeros(p.size, bool)
    pp, vv = p.copy(), v.copy()
    for _ in range(mc.MAX_STEPS):
        pp, vv, _goal = mc.step_batch(pp, vv, np.asarray(mc.ACTIONS)[policy(pp, vv)])
        hit |= pp == mc.MIN_POSITION
    assert hit.mean() > 0.3
    reference = episode_lengths(policy, p, v)
    assert reference.max() < mc.MAX_STEPS  # the wall's own episode reaches the goal
    np.testing.assert_array_equal(greedy_lengths(net, cfg, p[None], v[None])[0], reference)
