"""The clocked driver's hand-over (a parked tick runs on the thread that brings its reading),
and the CPUs the daemon keeps to.

A fake daemon records which thread sensed, acted and published telemetry; the loop is a
real (not running) asyncio loop, so `_tick` runs on this test's thread as on the loop's.
"""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import pytest

from sonqld.daemon import ClockedDriver

PERIOD_S = 10.0
"""Long enough that a tick's wait (2 s) never runs out before the test's reading comes."""


class FakeDaemon:
    def __init__(self, loop: asyncio.AbstractEventLoop, fail: bool = False) -> None:
        rt = SimpleNamespace(spin=0.001, wait=2.0, rehearse=0.0)
        self.cfg = SimpleNamespace(daemon=SimpleNamespace(realtime=rt, stale_after=3))
        self.sample_period = PERIOD_S
        self.loop = loop
        self.fail = fail
        self.last_valid = time.monotonic()
        self.ticks: list[tuple[float, float]] = []
        self.metrics = SimpleNamespace(tick=lambda start, late: self.ticks.append((start, late)))
        self.acted: list[tuple[int, Any]] = []
        """(thread, reading) per decision."""
        self.telemetry: list[tuple[int, Any]] = []
        self.stale_ticks = 0
        self.rehearsed: list[float] = []
        self.current: Any = None
        """The reading being ticked on (the fake's samples carry nothing else)."""

    def sense(self, reading: Any, arrival: float, source: str) -> dict[str, Any] | None:
        if self.fail:
            raise RuntimeError("sense failed")
        self.last_valid = arrival
        return {"dof": reading}

    def act(self, arrival: float) -> Any:
        self.acted.append((threading.get_ident(), self.current))
        return ("decision", self.current)

    def publish(self, samples: dict[str, Any]) -> None:
        self.current = None

    def publish_telemetry(self, decision: Any) -> None:
        self.telemetry.append((threading.get_ident(), decision))

    def stale(self, lateness: float) -> None:
        self.stale_ticks += 1

    def rehearse(self) -> None:
        self.rehearsed.append(time.monotonic())

    def _threadsafe(self, fn: Any, *args: Any) -> None:
        self.loop.call_soon_threadsafe(fn, *args)


@pytest.fixture
def loop() -> Iterator[asyncio.AbstractEventLoop]:
    loop = asyncio.new_event_loop()
    yield loop
    loop.close()


def started(daemon: FakeDaemon) -> tuple[ClockedDriver, float]:
    driver = ClockedDriver(daemon)  # type: ignore[arg-type]
    return driver, driver.clock.start(time.monotonic())  # the tick wakes now, waits ≤ 2 s


def bring(
    driver: ClockedDriver, daemon: FakeDaemon, reading: str, after_rehearsal: bool = False
) -> threading.Thread:
    """A Zenoh-like thread that delivers `reading` once the tick is parked waiting for it
    (and, with `after_rehearsal`, once the tick has rehearsed)."""

    def deliver() -> None:
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not (
            driver._waiting and (daemon.rehearsed or not after_rehearsal)
        ):
            time.sleep(0.001)
        daemon.current = reading
        driver.arrived(reading, time.monotonic(), "plant")

    thread = threading.Thread(target=deliver)
    thread.start()
    return thread


def drain(loop: asyncio.AbstractEventLoop) -> None:
    loop.run_until_complete(asyncio.sleep(0))


def test_a_parked_tick_runs_on_the_readings_thread_and_telemetry_on_the_loops(
    loop: asyncio.AbstractEventLoop,
) -> None:
    daemon = FakeDaemon(loop)
    driver, expected = started(daemon)
    thread = bring(driver, daemon, "r1")
    driver._tick(expected)
    thread.join()
    assert daemon.acted == [(thread.ident, "r1")]
    assert daemon.telemetry == []  # not before the loop's current callback is done
    drain(loop)
    assert daemon.telemetry == [(threading.get_ident(), ("decision", "r1"))]
    [(_, lateness)] = daemon.ticks
    assert 0.0 <= lateness < 1.0
    driver._late_tick()  # the reading was used: no second tick on it
    assert len(daemon.acted) == 1
    driver.close()


def test_an_error_on_the_readings_thread_is_raised_on_the_loops(
    loop: asyncio.AbstractEventLoop,
) -> None:
    daemon = FakeDaemon(loop, fail=True)
    driver, expected = started(daemon)
    thread = bring(driver, daemon, "r1")
    with pytest.raises(RuntimeError, match="sense failed"):
        driver._tick(expected)
    thread.join()
    assert daemon.acted == []


def test_a_reading_there_before_the_tick_is_ticked_on_by_the_loop(
    loop: asyncio.AbstractEventLoop,
) -> None:
    daemon = FakeDaemon(loop)
    driver, expected = started(daemon)
    daemon.current = "early"
    driver.arrived("early", time.monotonic(), "plant")  # no tick waits: a late tick is queued
    driver._tick(expected)
    assert daemon.acted == [(threading.get_ident(), "early")]
    drain(loop)  # the queued late tick finds it used
    assert len(daemon.acted) == 1
    assert daemon.telemetry == [(threading.get_ident(), ("decision", "early"))]
    driver.close()


def test_a_reading_ticked_on_before_the_tick_woke_is_not_waited_for_again(
    loop: asyncio.AbstractEventLoop,
) -> None:
    """asyncio runs the late tick that Zenoh's thread queued before the tick's own timer, once
    the timer fires late; that tick then neither waits its 2 s nor counts a tick on nothing."""
    daemon = FakeDaemon(loop)
    driver, expected = started(daemon)
    daemon.current = "early"
    driver.arrived("early", time.monotonic(), "plant")
    drain(loop)  # the late tick, first
    assert daemon.acted == [(threading.get_ident(), "early")]
    begin = time.monotonic()
    driver._tick(expected)
    assert time.monotonic() - begin < 1.0
    assert len(daemon.ticks) == 1 and len(daemon.acted) == 1
    assert driver.clock.k == 1  # the next tick is scheduled, a period on
    driver.close()


def test_no_reading_in_the_wait_is_a_tick_on_nothing(loop: asyncio.AbstractEventLoop) -> None:
    daemon = FakeDaemon(loop)
    daemon.cfg.daemon.realtime.wait = 0.02
    driver = ClockedDriver(daemon)  # type: ignore[arg-type]
    expected = driver.clock.start(time.monotonic())
    driver._tick(expected)
    assert daemon.acted == [] and daemon.telemetry == []
    [(_, lateness)] = daemon.ticks
    assert lateness >= 0.0
    driver.close()


def rehearsing(loop: asyncio.AbstractEventLoop) -> tuple[FakeDaemon, ClockedDriver, float]:
    """A tick that wakes now, rehearses 0.1 s later and waits ≤ 2 s past its expected reading."""
    daemon = FakeDaemon(loop)
    daemon.cfg.daemon.realtime.spin = daemon.cfg.daemon.realtime.rehearse = 0.5
    driver = ClockedDriver(daemon)  # type: ignore[arg-type]
    expected = driver.clock.start(time.monotonic() + 0.6)
    return daemon, driver, expected


def test_the_tick_rehearses_shortly_before_its_reading_is_due(
    loop: asyncio.AbstractEventLoop,
) -> None:
    daemon, driver, expected = rehearsing(loop)
    thread = bring(driver, daemon, "r1", after_rehearsal=True)
    driver._tick(expected)
    thread.join()
    (rehearsed,) = daemon.rehearsed
    assert expected - 0.5 <= rehearsed < expected
    assert daemon.acted == [(thread.ident, "r1")]
    driver.close()


def test_a_reading_before_the_rehearsal_is_ticked_on_at_once_without_it(
    loop: asyncio.AbstractEventLoop,
) -> None:
    daemon, driver, expected = rehearsing(loop)
    thread = bring(driver, daemon, "r1")
    driver._tick(expected)
    thread.join()
    assert daemon.rehearsed == []
    assert daemon.acted == [(thread.ident, "r1")]
    driver.close()


def test_a_reading_during_the_rehearsal_is_ticked_on_by_the_loop_right_after(
    loop: asyncio.AbstractEventLoop,
) -> None:
    daemon, driver, expected = rehearsing(loop)
    threads = []

    def rehearse_while_a_reading_comes() -> None:
        daemon.rehearsed.append(time.monotonic())
        daemon.current = "r1"
        thread = threading.Thread(target=driver.arrived, args=("r1", time.monotonic(), "plant"))
        thread.start()
        thread.join()  # it found the window taken: the reading waits in the slot
        threads.append(thread)

    daemon.rehearse = rehearse_while_a_reading_comes  # type: ignore[method-assign]
    driver._tick(expected)
    assert len(daemon.rehearsed) == 1 and len(threads) == 1
    assert daemon.acted == [(threading.get_ident(), "r1")]
    drain(loop)
    assert len(daemon.acted) == 1
    driver.close()


def test_the_daemon_and_the_threads_it_starts_keep_to_the_configured_cpus() -> None:
    """In a child process: the test runner's own CPUs stay as they are."""
    script = """
import os, threading
from sonqld.appconfig import RealtimeConfig
from sonqld.daemon import apply_realtime
cpu = min(os.sched_getaffinity(0))
granted, note = apply_realtime(RealtimeConfig(policy="other", cpus=[cpu]))
seen = []
t = threading.Thread(target=lambda: seen.append(os.sched_getaffinity(0)))
t.start(); t.join()
assert os.sched_getaffinity(0) == {cpu} and seen == [{cpu}], (note, seen)
assert not granted and f"on CPUs [{cpu}]" in note, note
_, note = apply_realtime(RealtimeConfig(policy="other", cpus=[4095]))
assert "CPUs [4095] refused" in note and os.sched_getaffinity(0) == {cpu}, note
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


def test_one_cpu_is_the_one_it_starts_on_and_only_at_real_time_priority() -> None:
    """The default, "one": at normal priority the daemon may run anywhere (as with "any");
    where real-time scheduling is granted (root here, CAP_SYS_NICE on a robot) it and the
    threads it starts keep to the CPU it was on. In a child process: the runner's CPUs stay."""
    script = """
import os, threading
from sonqld.appconfig import RealtimeConfig
from sonqld.daemon import apply_realtime, current_cpu, realtime_permitted
allowed = os.sched_getaffinity(0)
assert RealtimeConfig().cpus == "one"
granted, note = apply_realtime(RealtimeConfig(policy="other"))
assert not granted and os.sched_getaffinity(0) == allowed and "on CPUs" not in note, note
was_on = current_cpu()
assert was_on in allowed, (was_on, allowed)
_, note = apply_realtime(RealtimeConfig(policy="fifo", priority=1, cpus="any"))
assert os.sched_getaffinity(0) == allowed and "on CPUs" not in note, note
permitted = realtime_permitted(RealtimeConfig(policy="fifo", priority=1))
granted, note = apply_realtime(RealtimeConfig(policy="fifo", priority=1, lock_memory=False))
assert permitted == granted, note  # the demo's forecast (`realtime_permitted`) holds
seen = []
t = threading.Thread(target=lambda: seen.append(os.sched_getaffinity(0)))
t.start(); t.join()
if granted:
    (cpu,) = os.sched_getaffinity(0)
    assert cpu in allowed and seen == [{cpu}] and f"on CPUs [{cpu}]" in note, (note, seen)
else:
    assert os.sched_getaffinity(0) == allowed and seen == [allowed], (note, seen)
print("granted" if granted else "refused")
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() in ("granted", "refused")
