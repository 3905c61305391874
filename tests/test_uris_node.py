"""The plant node over real Zenoh on loopback: readings, commands, TTL, bad input, SIGTERM.

The node runs as `python -m plant_sim.cli uris ...` in a subprocess listening on a free
loopback port, multicast scouting off; the test connects a peer session to it. Every wait is
bounded and the subprocess is killed in a `finally`.
"""

from __future__ import annotations

import contextlib
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import msgpack
import pytest
import zenoh

from plant_sim.uris.node import sensor_reading
from plant_sim.uris.sim import UrisSim
from schemas import (
    GroundTruth,
    PlantTopic,
    SensorReading,
    VelocityCommand,
    alive_key,
    decode,
    encode,
    plant_key,
)
from sonqld.demo import free_port

ROBOT = "testbot"
WAIT_S = 10.0


@dataclass
class Plant:
    """A running node and a session connected to it."""

    proc: subprocess.Popen[bytes]
    session: zenoh.Session
    readings: queue.Queue[bytes] = field(default_factory=queue.Queue)
    truths: queue.Queue[bytes] = field(default_factory=queue.Queue)
    seq: int = 0

    def next_reading(self) -> SensorReading:
        payload = self.readings.get(timeout=WAIT_S)
        return decode("sensors", payload, SensorReading)

    def latest_reading(self) -> SensorReading:
        """Drain what has arrived and return the newest (waiting for one if none)."""
        newest = self.readings.get(timeout=WAIT_S)
        while not self.readings.empty():
            newest = self.readings.get_nowait()
        return decode("sensors", newest, SensorReading)

    def send(self, stamp: float, x: float, yaw: float, ttl: float) -> None:
        self.seq += 1
        cmd = VelocityCommand(
            seq=self.seq, stamp=stamp, setpoints={"x": x, "yaw": yaw}, ttl=ttl, source="test"
        )
        self.session.put(plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND), encode(cmd))

    def stop(self) -> tuple[int, float, str]:
        """SIGTERM; returns (exit code, seconds to exit, stderr)."""
        start = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=5.0)
        return self.proc.returncode, time.monotonic() - start, err.decode()


@pytest.fixture
def plant(request: pytest.FixtureRequest) -> Iterator[Plant]:
    """The node listens and the test connects, or (param starts with "--connect") the reverse."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    node_connects = request.param[:1] == ["--connect"]
    args = [sys.executable, "-m", "plant_sim.cli", "uris", "--robot", ROBOT, "--seed", "4"]
    if node_connects:
        args += ["--connect", endpoint, *request.param[1:]]
    else:
        args += ["--listen", endpoint, *request.param]
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    side = "listen" if node_connects else "connect"
    conf.insert_json5(f"{side}/endpoints", f'["{endpoint}"]')
    conf.insert_json5("connect/timeout_ms", "10000")
    with contextlib.ExitStack() as cleanup:
        if node_connects:
            session = zenoh.open(conf)
            cleanup.callback(session.close)
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        cleanup.callback(kill, proc)
        if not node_connects:
            session = zenoh.open(conf)
            cleanup.callback(session.close)
        p = Plant(proc, session)
        for key, into in ((PlantTopic.SENSORS, p.readings), (PlantTopic.GROUND_TRUTH, p.truths)):
            sub = session.declare_subscriber(
                plant_key(ROBOT, key), lambda s, q=into: q.put(s.payload.to_bytes())
            )
            cleanup.callback(sub.undeclare)
        yield p


def kill(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=5.0)


def plant_alive(session: zenoh.Session) -> bool:
    replies = session.liveliness().get(alive_key(ROBOT, "plant"), timeout=2.0)
    return any(r.ok is not None for r in replies)


@pytest.mark.parametrize("plant", [["--time-scale", "20"]], indirect=True)
def test_plant_publishes_obeys_and_stops_after_ttl(plant: Plant) -> None:
    first = plant.next_reading()
    assert set(first.dofs) == {"x", "yaw"}
    truth = decode("truth", plant.truths.get(timeout=WAIT_S), GroundTruth)
    assert truth.tank_radius == pytest.approx(2.25)
    assert plant_alive(plant.session)

    # Garbage and a wrong schema on the command key: rejected, counted, no crash.
    key = plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND)
    plant.session.put(key, b"\xc1 not msgpack")
    plant.session.put(key, msgpack.packb({"schema": "uris.ground_truth", "schema_version": "1.0"}))

    # Drive: surge forward, turn left, for about 2 simulated seconds (a short TTL each time).
    deadline = time.monotonic() + WAIT_S
    reading = plant.latest_reading()
    driving_since = None
    while time.monotonic() < deadline:
        plant.send(reading.stamp, 0.25, 0.3, ttl=0.9)
        reading = plant.next_reading()
        if reading.applied_setpoints == {"x": 0.25, "yaw": 0.3}:
            driving_since = driving_since or reading.stamp
            if reading.stamp - driving_since >= 2.0:
                break
    assert driving_since is not None, "the plant never applied the command"
    assert reading.vehicle_velocity["x"] > 0.1
    assert reading.vehicle_velocity["yaw"] > 0.2

    # Silence: after the TTL the set-points are zero and the vehicle coasts down.
    stopped_at = reading.stamp
    while reading.stamp < stopped_at + 0.9 + 0.3:
        reading = plant.next_reading()
    assert reading.applied_setpoints == {"x": 0.0, "yaw": 0.0}
    coasting = reading.vehicle_velocity
    while reading.stamp < stopped_at + 4.0:
        reading = plant.next_reading()
    assert 0.0 <= reading.vehicle_velocity["x"] < coasting["x"]
    assert abs(reading.vehicle_velocity["yaw"]) < 0.05

    code, took, err = plant.stop()
    assert code == 0, err
    assert took < 1.0
    assert "not_msgpack" in err and "wrong_schema" in err
    assert not plant_alive(plant.session)


@pytest.mark.parametrize("plant", [["--lock-step"]], indirect=True)
def test_lock_step_over_zenoh_matches_the_simulator_bit_for_bit(plant: Plant) -> None:
    reference = UrisSim()
    expected = [encode(sensor_reading(reference.reset(4)))]
    cmds = [(0.3, 0.2), (0.0, -0.5), (-0.1, 0.1), (0.2, 0.0)] * 3
    got = [plant.readings.get(timeout=WAIT_S)]
    for x, yaw in cmds:
        plant.send(decode("sensors", got[-1], SensorReading).stamp, x, yaw, ttl=10.0)
        payload = got[-1]
        while payload == got[-1]:  # skip the idle re-sends of the previous reading
            payload = plant.readings.get(timeout=WAIT_S)
        got.append(payload)
        expected.append(encode(sensor_reading(reference.step((x, yaw), ttl=10.0))))
    assert got == expected
    code, took, err = plant.stop()
    assert code == 0, err
    assert took < 1.0


@pytest.mark.parametrize("plant", [["--connect", "--time-scale", "20"]], indirect=True)
def test_plant_can_connect_to_a_listening_peer(plant: Plant) -> None:
    assert plant.next_reading().seq >= 0
    assert plant_alive(plant.session)
    code, took, err = plant.stop()
    assert code == 0, err
    assert took < 1.0


def test_round_trips_time_each_reading_once_by_its_first_answer(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    from plant_sim import round_trip

    now = [10.0]
    monkeypatch.setattr(round_trip.time, "monotonic", lambda: now[0])
    trips = round_trip.RoundTrips()
    trips.sent(0.3)
    trips.answered(0.3, 10.002)
    trips.answered(0.3, 10.004)  # a second command for the same reading is not a round trip
    trips.answered(0.6, 10.005)  # nor one for a reading never sent
    assert list(trips.seconds) == [pytest.approx(0.002)]
    for k in range(round_trip.KEEP_STAMPS + 1):
        trips.sent(float(k))
    trips.answered(0.0, 11.0)  # forgotten: older than the newest KEEP_STAMPS unanswered
    trips.answered(float(round_trip.KEEP_STAMPS), 10.5)
    assert list(trips.seconds) == [pytest.approx(0.002), pytest.approx(0.5)]


def test_round_trips_take_sends_and_answers_from_two_threads_at_once() -> None:
    """The plant's loop sends while Zenoh's thread answers: neither may break the other."""
    import threading

    from plant_sim import round_trip

    trips = round_trip.RoundTrips()
    stop = threading.Event()
    errors: list[BaseException] = []

    def answer() -> None:
        k = 0
        while not stop.is_set():
            try:
                trips.answered(float(k % 5000), time.monotonic())
            except BaseException as exc:  # whatever it is, the test reports it
                errors.append(exc)
                return
            k += 7

    thread = threading.Thread(target=answer)
    thread.start()
    try:
        for k in range(200_000):
            trips.sent(float(k % 5000))
    finally:
        stop.set()
        thread.join()
    assert errors == [] and len(trips.seconds) > 0
    assert len(trips._put) <= round_trip.KEEP_STAMPS
