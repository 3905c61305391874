"""The benchmark's reference points: the paper's tabular Q-learning and the task's optimum."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from plant_sim import mountain_car as mc
from sonqld_bench import evaluation, optimum, qlearning

FIXED_10K = evaluation.fixed_starts(10_000)


def _forward(p: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.int64]:
    return np.full(p.shape, 2, dtype=np.int64)


FORWARD_10K = evaluation.episode_lengths(_forward, *FIXED_10K)
"""Always-forward on the 10k fixed starts (85.17 on average; the paper's 86): the floor."""


def test_qlearning_is_deterministic_under_a_seed() -> None:
    a = qlearning.run_qlearning(7, iterations=200_000, eval_every=50_000, eval_episodes=100)
    b = qlearning.run_qlearning(7, iterations=200_000, eval_every=50_000, eval_episodes=100)
    c = qlearning.run_qlearning(8, iterations=200_000, eval_every=50_000, eval_episodes=100)
    np.testing.assert_array_equal(a.table, b.table)
    assert a.curve_lengths == b.curve_lengths
    assert a.curve_iterations == [50_000, 100_000, 150_000, 200_000]
    assert a.final_length_10k == b.final_length_10k
    assert not np.array_equal(a.table, c.table)


def test_evaluation_pauses_do_not_change_the_learning() -> None:
    a = qlearning.run_qlearning(3, iterations=100_000, eval_every=100_000, eval_episodes=10)
    b = qlearning.run_qlearning(3, iterations=100_000, eval_every=30_000, eval_episodes=10)
    np.testing.assert_array_equal(a.table, b.table)


def test_short_qlearning_beats_the_forward_policy() -> None:
    # The optimistic random table makes the first 2-3e6 iterations explore (≈100 steps at 1e6).
    r = qlearning.run_qlearning(0, iterations=4_000_000, eval_every=2_000_000)
    assert r.table.shape == (qlearning.POSITION_BINS, qlearning.VELOCITY_BINS, 3)
    assert r.final_length_10k < FORWARD_10K.mean() - 5.0
    assert len(r.curve_lengths) == 2


def test_greedy_table_policy_reads_the_right_cell() -> None:
    table = np.zeros((qlearning.POSITION_BINS, qlearning.VELOCITY_BINS, 3))
    table[0, 0, 2] = 1.0  # the corner cell prefers forward, everything else reverse (ties)
    table[-1, -1, 1] = 1.0
    policy = qlearning.greedy_table_policy(table)
    p = np.array([mc.MIN_POSITION, mc.MAX_POSITION, 0.0])
    v = np.array([-mc.MAX_SPEED, mc.MAX_SPEED, 0.0])
    np.testing.assert_array_equal(policy(p, v), [2, 1, 0])


def test_table_kernel_runs_the_episodes_of_the_numpy_loop() -> None:
    """`table_lengths` against `episode_lengths` with the table's greedy policy: a random table
    (long episodes, many cut at 200) and one after 1e6 iterations of learning."""
    rng = np.random.default_rng(5)
    random_table = rng.uniform(-1.0, 1.0, (qlearning.POSITION_BINS, qlearning.VELOCITY_BINS, 3))
    learnt = qlearning.run_qlearning(1, iterations=1_000_000, eval_every=1_000_000).table
    p, v = mc.random_starts(rng, 3000)
    for table in (random_table, learnt):
        reference = evaluation.episode_lengths(qlearning.greedy_table_policy(table), p, v)
        # the same episodes; numpy's own vector cos (AVX-512 CPUs) may part in a last bit
        assert (qlearning.table_lengths(table, p, v) != reference).mean() < 0.001
    assert (reference < mc.MAX_STEPS).mean() > 0.5  # most of the learnt episodes reach the goal


@pytest.fixture(scope="module")
def small_optimum() -> optimum.OptimumResult:
    """A coarser cascade than the default (801² nodes, 1000² cells): seconds, not a minute."""
    return optimum.compute_optimum(
        sizes=(101, 201, 401, 801), lookahead=1, lb_cells=1000, large_starts=1000
    )


def test_scalar_step_is_the_plant_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    p, v = mc.random_starts(rng, 5000)
    p = np.concatenate([p, np.full(50, mc.MIN_POSITION), rng.uniform(-1.2, -1.1, 50)])
    v = np.concatenate([v, np.zeros(50), np.full(50, -mc.MAX_SPEED)])
    for a in range(3):
        p2, v2, _ = mc.step_batch(p, v, np.full(p.size, mc.ACTIONS[a]))
        scalar = np.array([optimum._step(x, y, a) for x, y in zip(p, v, strict=True)])
        np.testing.assert_array_equal(scalar[:, 0], p2)
        np.testing.assert_array_equal(scalar[:, 1], v2)


def test_lower_bound_brackets_the_policy(small_optimum: optimum.OptimumResult) -> None:
    r = small_optimum
    assert r.lower_bound_10k < r.mean_length_10k < FORWARD_10K.mean() - 30.0
    # the cascade converges: each refinement changes the average less than the one before
    changes = np.abs(np.diff([mean for _, mean in r.convergence]))
    assert np.all(np.diff(changes) < 0) and changes[-1] < 0.1


def test_optimum_never_exceeds_forward_per_start(small_optimum: optimum.OptimumResult) -> None:
    assert np.all(small_optimum.lengths_10k <= FORWARD_10K)
    assert np.all(small_optimum.lower_bounds_10k <= small_optimum.lengths_10k)


def test_search_matches_unpruned_exhaustive_search() -> None:
    """Short starts: the pruned search equals breadth-first search over all sequences."""
    no_pruning = np.zeros((1, 1), np.uint8)
    lb = optimum._cell_lower_bound(300, 300)
    rng = np.random.default_rng(11)
    p, v = rng.uniform(0.2, 0.5, 200), rng.uniform(-0.07, 0.07, 200)
    short = optimum._lower_bounds(lb, p, v) <= 9
    for x, y in zip(p[short][:20], v[short][:20], strict=True):
        exhaustive = optimum.min_steps(x, y, 11, no_pruning, max_frontier=10**6)
        assert optimum.min_steps(x, y, 11, lb) == exhaustive
        assert exhaustive <= 11


def test_policy_is_proven_minimal_on_a_handful_of_starts(
    small_optimum: optimum.OptimumResult,
) -> None:
    p, v = FIXED_10K
    proven = 0
    for k in range(12):
        length = int(small_optimum.lengths_10k[k])
        found = optimum.min_steps(p[k], v[k], length - 1, small_optimum.lb_table)
        assert found != 0 and (found < 0 or found <= length)  # never beyond the policy's
        proven += found == length
    assert proven >= 8


def test_optimum_beats_qlearning(small_optimum: optimum.OptimumResult) -> None:
    q = qlearning.run_qlearning(0, iterations=10_000_000, eval_every=10_000_000)
    assert small_optimum.mean_length_10k < q.final_length_10k - 1.0
    policy = optimum.optimum_policy(small_optimum.values, small_optimum.lookahead)
    lengths = evaluation.episode_lengths(policy, *FIXED_10K)
    np.testing.assert_array_equal(lengths, small_optimum.lengths_10k)


def test_the_quick_optimum_skips_the_large_evaluation() -> None:
    result = optimum.compute_optimum(sizes=(101,), lookahead=1, lb_cells=200, large_starts=0)
    assert result.mean_length_100k is None and result.lower_bound_100k is None
    assert result.std_error is None
    assert result.lower_bound_10k <= result.mean_length_10k < 60


def test_the_quick_optimum_scores_only_its_finest_grid() -> None:
    every = optimum.compute_optimum(sizes=(51, 101), lookahead=1, lb_cells=200, large_starts=0)
    finest = optimum.compute_optimum(
        sizes=(51, 101), lookahead=1, lb_cells=200, large_starts=0, every_grid=False
    )
    assert [n for n, _ in every.convergence] == [51, 101]
    assert finest.convergence == every.convergence[-1:]
    assert finest.mean_length_10k == every.mean_length_10k


def test_a_lower_bound_computed_apart_gives_the_same_result() -> None:
    whole = optimum.compute_optimum(sizes=(101,), lookahead=1, lb_cells=200, large_starts=500)
    upper = optimum.compute_optimum(sizes=(101,), lookahead=1, lb_cells=0, large_starts=500)
    assert upper.lower_bound_10k == upper.lower_bound_100k == 1.0  # the trivial bound meanwhile
    joined = upper.with_lower_bound(optimum.lower_bound_table(200))
    for name in ("mean_length_10k", "mean_length_100k", "lower_bound_10k", "lower_bound_100k"):
        assert getattr(joined, name) == getattr(whole, name), name
    assert joined.lb_cells == 200
    np.testing.assert_array_equal(joined.lb_table, whole.lb_table)
    assert 1.0 < joined.lower_bound_10k <= joined.mean_length_10k
