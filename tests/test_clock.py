"""The daemon's tick clock, driven with made-up arrival times (no sleeping, no real clock)."""

from __future__ import annotations

import pytest

from sonqld.clock import TickClock

PERIOD = 0.015  # 0.3 s at 20×


def test_ticks_are_expected_a_period_apart_from_the_first_reading() -> None:
    clock = TickClock(PERIOD, spin=0.002, wait=0.005)
    assert not clock.started
    assert clock.start(10.0) == 10.0 and clock.started
    assert clock.wake(10.0) == pytest.approx(9.998) and clock.limit(10.0) == pytest.approx(10.005)
    assert clock.advance(10.001) == pytest.approx(10.0 + PERIOD)
    assert clock.advance(10.016) == pytest.approx(10.0 + 2 * PERIOD)
    assert clock.missed == 0


def test_the_wait_never_takes_more_than_half_a_period() -> None:
    assert TickClock(0.006, spin=0.002, wait=0.005).wait == pytest.approx(0.001)
    assert TickClock(0.006, spin=0.004, wait=0.005).wait == 0.0


def test_jitter_moves_the_phase_a_little_a_new_phase_quickly() -> None:
    clock = TickClock(PERIOD, spin=0.002, wait=0.005)
    clock.start(0.0)
    clock.follow(PERIOD + 0.0016)  # a frame 1.6 ms late, inside the wait: gain 1/16
    assert clock.t0 == pytest.approx(0.0001) and clock.phase_jumps == 0
    clock.follow(2 * PERIOD - 0.004)  # 4 ms early, before the spin: another phase, gain 1/4
    assert clock.t0 == pytest.approx(0.0001 - 0.0041 / 4) and clock.phase_jumps == 1


def test_phase_converges_onto_a_plant_with_another_phase() -> None:
    clock = TickClock(PERIOD, spin=0.002, wait=0.005)
    clock.start(0.0)
    offset = 0.006  # the plant's frames come 6 ms after the expected arrivals
    for k in range(1, 200):
        clock.follow(k * PERIOD + offset)
    error = (clock.t0 - offset + PERIOD / 2) % PERIOD - PERIOD / 2
    assert abs(error) < 1e-4


def test_an_overrun_skips_whole_periods_instead_of_bursting() -> None:
    clock = TickClock(PERIOD, spin=0.002, wait=0.005)
    clock.start(0.0)
    nxt = clock.advance(3.5 * PERIOD)  # a tick that ran 3.5 periods
    assert nxt == pytest.approx(4 * PERIOD) and clock.missed == 3 and clock.k == 4
    assert nxt + clock.wait > 3.5 * PERIOD


def test_a_clock_needs_a_positive_period() -> None:
    with pytest.raises(ValueError, match="positive"):
        TickClock(0.0, spin=0.0, wait=0.0)
