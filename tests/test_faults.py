"""Faults with real processes on loopback: kill -9 each process, SIGTERM, SIGHUP, admin.

Scaled time (20× unless said) keeps each test well under a minute; `procs.Rig` bounds every
wait and kills every child on teardown.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from procs import ROBOT, SONQLD, STREAM, Rig, wait_for

from plant_sim.uris.config import UrisConfig
from plant_sim.uris.node import sensor_reading
from plant_sim.uris.sim import UrisSim
from schemas import LearningSample, PlantTopic, StreamTopic, encode, plant_key, stream_key
from sonqld import bus
from sonqld.checkpoint import read_checkpoint


def test_learner_killed_daemon_misses_no_tick_restart_resumes_and_recovers_every_sample(
    tmp_path: Path, stack: ExitStack
) -> None:
    # At 5x the daemon's 1024-sample cache holds about a minute: the learner is down for 3 s
    # plus its restart (Python and torch: 7-16 s on two loaded cores), which at 20x (15 s of
    # cache) overflowed it, so the oldest samples were gone before the learner came back.
    rig = Rig(stack, tmp_path, time_scale=5.0)
    seen = rig.seen
    learner = rig.start("learner")
    rig.start("daemon")
    rig.start("plant", "--seed", "3")
    wait_for(lambda: len(rig.checkpoints()) >= 2, "two checkpoints")
    wait_for(
        lambda: (
            (seen.last("telemetry") or seen.last("samples"))
            and seen.last("telemetry").weights_version > 5
        ),
        "weights in use",
    )
    learner.kill()
    learner.wait(5)
    killed_at = time.monotonic()
    before = seen.last("telemetry").weights_version
    time.sleep(3.0)  # ≈ 50 samples published, plus ≈ 17 per second of restart (backlog: 1024)
    rig.start("learner")
    # its liveliness token comes with the stream, before the restore is logged
    wait_for(lambda: "restored " in rig.log("learner"), "the restore logged")
    restored = rig.log("learner").split("restored ", 1)[1].splitlines()[0]
    assert "from ckpt-" in restored

    def caught_up() -> bool:
        stats, sample = seen.last("stats"), seen.last("samples")
        return (
            stats is not None
            and stats.samples_received >= sample.seq - 3
            and (seen.stats[-1][0] > killed_at + 3.0)
        )

    wait_for(caught_up, "the restarted learner to catch up", 20.0)
    with seen.lock:
        stats = seen.stats[-1][1]
        after = [t for at, t in seen.telemetry if at > killed_at - 0.2]
        stamps = [r.stamp for at, r in seen.readings if at > killed_at - 0.1]
        first_seq = seen.samples[0][1].seq
    # Every sample published (seq 0 up) reached the database, across the kill: none lost.
    assert stats.samples_missed == 0
    assert stats.samples_received >= seen.last("samples").seq - 3 - first_seq
    # The daemon ticked on through the kill, on the last weights, and took the new ones. Its
    # clock acts on the newest reading, so on two busy cores a late tick may skip one; a
    # reading two sample times late is a stale tick, the plant's delay.
    ticks = [t.tick for t in after]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), "a tick was missed"
    acted = {t.stamp for t in after if t.mode != "stale_sensor"}
    assert len(acted & set(stamps)) >= 0.8 * len(stamps), "readings went unused"
    assert "no_weights" not in {t.mode for t in after}
    down = [t for t in after if not t.learner_alive]
    # The last good weights: weights the learner sent just before the kill may land after the
    # version read at the kill, but before its token is seen gone (one link, in order).
    assert down and down[0].weights_version >= before
    last_good = down[0].weights_version
    assert all(t.weights_version == last_good for t in down)
    wait_for(lambda: seen.last("telemetry").weights_version > last_good, "newer weights in use")
    assert "old_version" not in str(seen.last("telemetry").rejections)


def test_plant_killed_daemon_stops_within_two_sample_times_and_resumes(
    tmp_path: Path, stack: ExitStack
) -> None:
    rig = Rig(stack, tmp_path, time_scale=5.0)
    seen = rig.seen
    rig.start("daemon")
    plant = rig.start("plant", "--seed", "1")
    wait_for(lambda: len(seen.samples) > 20, "samples")
    plant.kill()
    plant.wait(5)
    killed = time.monotonic()
    wait_for(lambda: seen.last("telemetry").mode == "stale_sensor", "stale telemetry", 5.0)
    time.sleep(0.5)
    with seen.lock:
        last_reading = seen.readings[-1][0]
        zero = next(
            at for at, c in seen.commands if at > last_reading and not any(c.setpoints.values())
        )
        late_samples = [s for at, s in seen.samples if at > zero]
    period = rig.cfg.sample_time / rig.time_scale
    assert zero - last_reading <= 2 * period + 0.05, (
        f"zero command {zero - last_reading:.3f} s after the last reading"
    )
    assert zero - killed < 2 * period + 0.05
    assert not late_samples, "no samples while blind"
    n = len(seen.samples)
    rig.start("plant", "--seed", "2")  # a new plant: its seq starts at 0 again
    wait_for(lambda: len(seen.samples) > n + 10, "samples again", 3.0)
    assert seen.last("telemetry").mode != "stale_sensor"


def test_daemon_killed_plant_stops_thrusters_after_the_command_ttl(
    tmp_path: Path, stack: ExitStack
) -> None:
    rig = Rig(stack, tmp_path, time_scale=5.0)
    seen = rig.seen
    daemon = rig.start("daemon")
    rig.start("plant", "--seed", "1")
    wait_for(lambda: len(seen.commands) > 20, "commands")
    daemon.kill()
    daemon.wait(5)
    with seen.lock:
        cmd = seen.commands[-1][1]
    expiry = cmd.stamp + cmd.ttl
    wait_for(lambda: seen.last("readings").stamp > expiry + 1.0, "the plant to run past the ttl")
    with seen.lock:
        readings = [r for _, r in seen.readings]
    held = [r for r in readings if cmd.stamp < r.stamp < expiry - 0.05]
    stopped = [r for r in readings if r.stamp > expiry + rig.cfg.sample_time]
    assert any(any(r.applied_setpoints.values()) for r in held), "the last command was held"
    assert stopped and all(not any(r.applied_setpoints.values()) for r in stopped)


def test_sigterm_stops_each_cleanly_within_a_second_with_a_final_checkpoint(
    tmp_path: Path, stack: ExitStack
) -> None:
    rig = Rig(stack, tmp_path, learner={"checkpoint_period": 1000.0})
    learner = rig.start("learner")
    rig.start("daemon")
    rig.start("plant")
    wait_for(lambda: (s := rig.seen.last("stats")) is not None and s.db_size > 0, "learning")
    assert rig.checkpoints() == []
    for role in ("learner", "daemon", "plant"):
        proc = rig.procs[role]
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(5)
        took = time.monotonic() - t0
        assert rc == 0 and took < 1.0, f"{role}: rc {rc} after {took:.2f} s"
    (last,) = rig.checkpoints()
    payload, _ = read_checkpoint(last)
    assert payload["s0/meta"]["feeds"][""]["received"] > 0 and learner.returncode == 0


def test_sighup_reloads_live_fields_and_admin_controls_both_processes(
    tmp_path: Path, stack: ExitStack
) -> None:
    rig = Rig(stack, tmp_path)
    seen = rig.seen
    rig.start("learner")
    daemon = rig.start("daemon")
    rig.start("plant")
    wait_for(lambda: (t := seen.last("telemetry")) is not None and t.weights_version > 0, "weights")

    replies = rig.admin("status")
    roles = sorted(str(r.status["role"]) for r in replies)
    assert roles == ["daemon", "learner"], replies

    # SIGHUP: ε and the reward regions are live; the seed needs a restart and says so.
    data = rig.cfg.model_dump(mode="json")
    data["dofs"]["yaw"]["learning"]["epsilon"] = 0.05
    data["daemon"]["seed"] = 9
    rig.write_config(data)
    daemon.send_signal(signal.SIGHUP)
    wait_for(lambda: seen.last("telemetry").epsilon == 0.05, "ε from the reloaded file")
    log = rig.log("daemon")
    assert "SIGHUP: dofs.yaw.learning.epsilon: 0.3 -> 0.05" in log
    assert "needs a restart: daemon.seed" in log
    (d,) = [r for r in rig.admin("status") if r.status["role"] == "daemon"]
    assert "epsilon" in str(d.status["last_reload"])

    # Admin ε (daemon), pause / resume and checkpoint (learner).
    (eps,) = rig.admin("epsilon", 0.0)
    assert eps.ok and eps.status["epsilon"] == 0.0
    wait_for(lambda: seen.last("telemetry").mode == "greedy", "greedy after ε = 0")
    (paused,) = rig.admin("pause")
    assert paused.status["paused"] is True
    time.sleep(0.5)
    version = seen.last("telemetry").weights_version
    ticks = seen.last("telemetry").tick
    time.sleep(1.5)
    assert seen.last("telemetry").weights_version == version, "no weights while paused"
    assert seen.last("telemetry").tick > ticks + 20, "the daemon keeps acting"
    (resumed,) = rig.admin("resume")
    assert resumed.status["paused"] is False
    wait_for(lambda: seen.last("telemetry").weights_version > version, "weights after resume")
    n = len(rig.checkpoints())
    (ck,) = rig.admin("checkpoint")
    assert ck.ok and "ckpt-" in ck.message
    assert len(rig.checkpoints()) >= min(n + 1, rig.cfg.learner.checkpoint_keep)

    # `sonqld status` lists who is up and both replies.
    out = subprocess.run(
        [*SONQLD, "status", "--connect", rig.endpoint, "--robot", "uris1"],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    for role in ("daemon", "learner", "plant"):
        assert f"sonql/uris1/alive/{role}" in out.stdout
    assert "[daemon]" in out.stdout and "[learner]" in out.stdout


def test_status_cli_says_when_nobody_answers() -> None:
    from sonqld.demo import free_port

    out = subprocess.run(
        [*SONQLD, "status", "--connect", f"tcp/127.0.0.1:{free_port()}", "--timeout", "0.5"],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert out.returncode == 1 and "no process answered" in out.stderr
    assert sys.executable


def test_a_truncated_newest_checkpoint_is_reported_and_the_previous_generation_used(
    tmp_path: Path, stack: ExitStack
) -> None:
    rig = Rig(stack, tmp_path, learner={"checkpoint_period": 1000.0})
    rig.publish_spec()  # what the daemon would publish: the stream's settings
    learner = rig.start("learner")
    pub = bus.stream_publisher(rig.session, stream_key(STREAM, StreamTopic.SAMPLES))
    stack.callback(pub.undeclare)

    def feed(seqs: range) -> None:
        for i in seqs:
            s = LearningSample(
                seq=i,
                stamp=0.3 * i,
                state=[i / 100, 0.0],
                action=0.1,
                reward=1.0,
                next_state=[i / 100, 0.0],
            )
            pub.put(encode(s))
        wait_for(
            lambda: (st := rig.seen.last("stats")) is not None and st.samples_received == seqs.stop,
            f"{seqs.stop} samples in",
        )

    feed(range(0, 40))
    (first,) = rig.admin("checkpoint")
    feed(range(40, 70))
    learner.send_signal(signal.SIGTERM)
    assert learner.wait(5) == 0
    older, newest = rig.checkpoints()[-2:]
    newest.write_bytes(newest.read_bytes()[:-100])  # a torn write, after the fact
    rig.start("learner")
    log = rig.log("learner")
    assert f"checkpoint {newest} is damaged (checksum mismatch" in log
    assert f"from {older.name}: 40 samples received" in log
    # The 30 samples only the lost generation held come back from the publisher's cache.
    feed(range(70, 80))
    assert rig.seen.last("stats").samples_missed == 0
    assert older.name in str(first.message)


def test_a_late_frame_is_acted_on_at_once_not_a_period_later(
    tmp_path: Path, stack: ExitStack
) -> None:
    """The test plays the camera at 1× (0.3 s period): a dozen frames on time lock the
    daemon's clock, then one comes half a period late, long past the tick's wait. Its command
    must follow within a quarter period, not at the next tick (half a period later)."""
    rig = Rig(stack, tmp_path, time_scale=1.0)
    rig.start("daemon")
    sensors = rig.session.declare_publisher(plant_key(ROBOT, PlantTopic.SENSORS))
    stack.callback(sensors.undeclare)
    sim = UrisSim(UrisConfig())
    sim.reset(0)
    period = rig.cfg.sample_time
    start = time.monotonic()

    def send_at(t: float) -> tuple[float, float]:
        time.sleep(max(0.0, t - time.monotonic()))
        reading = sensor_reading(sim.step((0.0, 0.0), 1.0))
        sent = time.monotonic()
        sensors.put(encode(reading))
        return sent, reading.stamp

    for k in range(12):
        send_at(start + k * period)
    sent, stamp = send_at(start + 12.5 * period)

    def answered() -> float | None:
        with rig.seen.lock:
            return next((at for at, c in rig.seen.commands if c.stamp == stamp), None)

    wait_for(lambda: answered() is not None, "the late frame's command", 2.0)
    delay = answered()
    assert delay is not None and delay - sent < period / 4, f"command {delay - sent:.3f} s later"
    with rig.seen.lock:
        stamps = [c.stamp for _, c in rig.seen.commands if c.stamp <= stamp]
    assert len(stamps) == len(set(stamps)) == 13, f"one command per frame: {stamps}"


def test_the_learners_sighup_takes_over_its_live_fields_and_refuses_a_bad_file(
    tmp_path: Path, stack: ExitStack
) -> None:
    rig = Rig(stack, tmp_path, learner={"stats_period": 0.2})
    rig.publish_spec()
    learner = rig.start("learner")
    wait_for(lambda: rig.seen.last("stats") is not None, "the learner's stats")
    data = rig.cfg.model_dump(mode="json")
    data["learner"]["publish_period"] = 0.5
    data["learner"]["stats_period"] = 0.5
    data["learner"]["seed"] = 9
    data["dofs"]["yaw"]["learning"]["gamma"] = 0.5  # the daemon's: not the learner's business
    rig.write_config(data)
    learner.send_signal(signal.SIGHUP)
    wait_for(lambda: "SIGHUP:" in rig.log("learner"), "the reload's log line")
    log = rig.log("learner")
    assert "learner.publish_period: 0.1 -> 0.5" in log and "learner.stats_period: 0.2 -> 0.5" in log
    restart = [line for line in log.splitlines() if "needs a restart" in line]
    assert restart and restart[-1].endswith("needs a restart: learner.seed")  # not dofs.*
    (status,) = [r for r in rig.admin("status") if r.status["role"] == "learner"]
    assert "learner.publish_period: 0.1 -> 0.5" in str(status.status["last_reload"])
    # Stats now every 0.5 s instead of 0.2 s: the new period is in force.
    with rig.seen.lock:
        before = len(rig.seen.stats)
    time.sleep(2.0)
    with rig.seen.lock:
        assert 2 <= len(rig.seen.stats) - before <= 6
    rig.config_file.write_text("[learner\n")  # a broken file: refused whole, the process goes on
    learner.send_signal(signal.SIGHUP)
    wait_for(lambda: "config not reloaded" in rig.log("learner"), "the refusal")
    assert learner.poll() is None
    (status,) = [r for r in rig.admin("status") if r.status["role"] == "learner"]
    assert "learner.publish_period: 0.1 -> 0.5" in str(status.status["last_reload"])
