"""Plant, learner and daemon as processes over real Zenoh on loopback.

Every session is a peer with multicast scouting off on a free 127.0.0.1 port; the test's own
session is the hub the processes connect to. Every wait is bounded; every child is killed on
teardown.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from contextlib import ExitStack
from itertools import pairwise
from pathlib import Path

import pytest
import zenoh

from plant_sim.uris.config import Dof, UrisConfig
from plant_sim.uris.node import UrisPlant
from plant_sim.uris.pd import evaluate, hold_still
from schemas import (
    LearningSample,
    PlantTopic,
    StreamId,
    StreamTopic,
    Telemetry,
    VelocityCommand,
    decode,
    encode,
    plant_key,
    stream_key,
)
from sonqld import bus, episode
from sonqld.appconfig import CONFIG_DIR, AppConfig, load
from sonqld.cli import build_parser
from sonqld.daemon import stream_spec
from sonqld.demo import demo_config, free_port

WAIT_S = 30.0
STREAM = StreamId("uris1", "target_following", "yaw")


def spawn(stack: ExitStack, argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    out = stack.enter_context(log.open("wb"))
    proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)

    def kill() -> None:
        if proc.poll() is None:
            proc.kill()
        proc.wait(WAIT_S)

    stack.callback(kill)
    return proc


def wait_for(condition: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def run_demo(argv: list[str], timeout: float) -> subprocess.CompletedProcess[bytes]:
    """`sonqld demo` in its own process group, so that a time-out kills its plant, learner
    and daemon too, not only the demo that started them."""
    with subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
    ) as proc:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def test_three_processes_learn_in_lock_step_exactly_as_the_reference(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    argv = [sys.executable, "-m", "sonqld.cli", "demo", "--dof", "yaw", "--lock-step", "5"]
    argv += ["--sim-minutes", "0.5", "--seed", "0", "--no-dashboard", "--out", str(out)]
    done = run_demo(argv, timeout=180)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    robot = summary["robots"]["uris1"]
    curve = robot["reward_curve"]["yaw"]["avg20"]
    assert len(curve) >= 99
    cfg = AppConfig.model_validate_json((out / "config.json").read_text())
    reference = episode.learn(cfg, UrisPlant(UrisConfig()), seed=0, ticks=len(curve) + 1, sweeps=5)
    assert curve == reference.avg20[Dof.YAW][: len(curve)]  # bit for bit, over the bus
    greedy = robot["evaluation"]["yaw"]["greedy"]
    assert greedy > evaluate(UrisConfig(), 0, 400, hold_still)[Dof.YAW] + 0.3
    rt = summary["run"]["realtime"]["uris1"]
    # Every tick is timed; every learnt sample's weights are timed into use (the config does
    # not learn the transitions with the target unseen, so there are fewer of them).
    learnt = robot["weights_version"]["yaw"]  # trained on the run's last sample
    assert rt["tick_lateness"]["n"] >= 99 and learnt >= 50
    # The daemon runs on a few ticks past the run's end before it is stopped.
    assert learnt - 1 <= rt["weights_publish_to_use"]["n"] <= learnt + 10
    metrics = json.loads((out / "metrics.json").read_text())  # bench/realtime.py reads these
    starts = metrics["tick_start"]
    assert len(starts) == len(metrics["lateness"]) == rt["tick_lateness"]["n"]
    assert all(a < b for a, b in pairwise(starts))
    # The plant times each reading to its command: the daemon's latency and both hops.
    trip = rt["plant_round_trip"]
    assert trip["n"] >= 99 and trip["p50_ms"] > rt["reading_to_command"]["p50_ms"]


def test_lock_step_does_not_wait_for_a_dof_that_skipped_its_sample(tmp_path: Path) -> None:
    """Both DOFs, x learning no transition with the target unseen and yaw all of them: a tick
    waits only for the DOFs that sent a sample (else 5 s, `lock_step_timeout`, per skip)."""
    conf = tmp_path / "both.json"
    data = load(CONFIG_DIR / "uris-both.toml").model_dump()
    task = data["task"]
    task["dofs"][Dof.YAW]["learn_lost"], task["lost"]["search"] = True, False
    conf.write_text(AppConfig.model_validate(data).model_dump_json())
    out = tmp_path / "demo"
    argv = [sys.executable, "-m", "sonqld.cli", "demo", "--config", str(conf), "--dof", "both"]
    argv += ["--lock-step", "3", "--sim-minutes", "0.5", "--seed", "0", "--no-dashboard"]
    argv += ["--out", str(out)]
    done = run_demo(argv, timeout=180)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    robot = summary["robots"]["uris1"]
    versions = robot["weights_version"]  # lock-step: one version per sample learnt
    assert 0 < versions["x"] < versions["yaw"] - 10  # x skips the ticks seed 0 loses the target
    assert summary["run"]["wall_seconds"] < 45  # ≈ 4 s; 11 waits for x would take 55 s
    cfg = AppConfig.model_validate_json((out / "config.json").read_text())
    curves = {d: robot["reward_curve"][d.value]["avg20"] for d in Dof}
    ticks = len(curves[Dof.X]) + 1
    reference = episode.learn(cfg, UrisPlant(UrisConfig()), seed=0, ticks=ticks, sweeps=3)
    for d, curve in curves.items():
        assert curve == reference.avg20[d][: len(curve)]


def test_demo_keeps_the_configs_learner_mode_unless_told_to_lock_step(tmp_path: Path) -> None:
    conf = tmp_path / "yaw.json"  # free-running, as bench/realtime.py asks for it
    data = load(CONFIG_DIR / "uris-yaw.toml", {"learner": {"sweeps_per_sample": None}})
    conf.write_text(data.model_dump_json())
    common = ["demo", "--config", str(conf), "--out", str(tmp_path)]
    scaled = demo_config(build_parser().parse_args(common), "tcp/127.0.0.1:7447")
    assert scaled.learner.sweeps_per_sample is None and not scaled.daemon.lock_step
    stepped = demo_config(build_parser().parse_args([*common, "--lock-step", "4"]), "tcp/x:1")
    assert stepped.learner.sweeps_per_sample == 4 and stepped.daemon.lock_step
    assert stepped.learner.publish_period == 0.0  # the lock-step daemon waits for every sample
    default = demo_config(build_parser().parse_args(["demo", "--out", str(tmp_path)]), "tcp/x:1")
    assert default.learner.sweeps_per_sample == 3  # the config's, and its 0.1 s publish period
    assert default.learner.publish_period == pytest.approx(0.1 / 5)  # in the default 5× time
    assert scaled.learner.publish_period == pytest.approx(data.learner.publish_period / 5)


def test_late_daemon_gets_weights_at_once_keeps_acting_alone_and_stops_when_blind(
    tmp_path: Path, stack: ExitStack
) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    cfg = load(
        CONFIG_DIR / "uris-yaw.toml",
        {
            "zenoh": {"connect": [endpoint]},
            "learner": {"publish_period": 1000.0},  # one publication only: history must serve it
            "daemon": {"time_scale": 20.0, "realtime": {"policy": "other"}},
        },
    )
    config_file = tmp_path / "config.json"
    config_file.write_text(cfg.model_dump_json())
    hub = zenoh.Config()
    hub.insert_json5("mode", '"peer"')
    hub.insert_json5("scouting/multicast/enabled", "false")
    hub.insert_json5("listen/endpoints", json.dumps([endpoint]))
    session = zenoh.open(hub)
    stack.callback(session.close)
    alive: set[str] = set()
    telemetry: queue.Queue[Telemetry] = queue.Queue()
    commands: queue.Queue[VelocityCommand] = queue.Queue()
    versions: list[int] = []
    key_t = stream_key(STREAM, StreamTopic.TELEMETRY)
    key_c = plant_key("uris1", PlantTopic.VELOCITY_COMMAND)

    def on_alive(s: zenoh.Sample) -> None:
        role = str(s.key_expr).rsplit("/", 1)[-1]
        (alive.add if s.kind == zenoh.SampleKind.PUT else alive.discard)(role)

    subs = [
        session.liveliness().declare_subscriber("sonql/uris1/alive/*", on_alive, history=True),
        session.declare_subscriber(
            key_t, lambda s: telemetry.put(decode(key_t, s.payload.to_bytes(), Telemetry))
        ),
        session.declare_subscriber(
            key_c, lambda s: commands.put(decode(key_c, s.payload.to_bytes(), VelocityCommand))
        ),
        bus.latest_subscriber(
            session,
            stream_key(STREAM, StreamTopic.WEIGHTS),
            lambda s: versions.append(1),
        ),
    ]
    stack.callback(lambda: [s.undeclare() for s in subs])
    # The stream's spec, as the daemon publishes it (cached): the learner builds the stream
    # from it, before any daemon is up.
    spec = bus.latest_publisher(session, stream_key(STREAM, StreamTopic.SPEC))
    stack.callback(spec.undeclare)
    spec.put(encode(stream_spec(cfg, cfg.behaviour(), STREAM.dof)))
    sonqld = [sys.executable, "-m", "sonqld.cli"]
    learner = spawn(stack, [*sonqld, "learn", "--config", str(config_file)], tmp_path / "l.log")
    wait_for(lambda: "learner" in alive, "the learner's token")
    sample = LearningSample(
        seq=0, stamp=0.3, state=[0.1, 0.0], action=0.0, reward=1.0, next_state=[0.1, 0.0]
    )
    samples = bus.stream_publisher(session, stream_key(STREAM, StreamTopic.SAMPLES))  # a daemon's
    wait_for(lambda: (samples.put(encode(sample)), bool(versions))[1], "weights v1", 15.0)

    spawn(stack, [*sonqld, "run", "--config", str(config_file)], tmp_path / "d.log")
    wait_for(lambda: "daemon" in alive, "the daemon's token")
    plant_argv = [sys.executable, "-m", "plant_sim.cli", "uris", "--robot", "uris1"]
    plant = spawn(
        stack,
        [*plant_argv, "--connect", endpoint, "--time-scale", "20", "--seed", "4"],
        tmp_path / "p.log",
    )
    first = telemetry.get(timeout=WAIT_S)
    assert first.weights_version == 1, "a daemon started after the learner acts on its weights"
    assert first.mode == "learning" and first.learner_alive

    learner.send_signal(signal.SIGTERM)
    learner.wait(WAIT_S)
    t = telemetry.get(timeout=WAIT_S)
    while t.learner_alive:
        t = telemetry.get(timeout=WAIT_S)
    acted = 0
    while acted < 10:  # it keeps acting on the last good weights, and says so
        t = telemetry.get(timeout=WAIT_S)
        if t.mode == "override":  # the target lost: the guard's search, not the learnt turn
            assert "target lost" in t.reason and not t.learner_alive
            continue
        if t.mode == "stale_sensor":
            # The plant's own delay, not the learner's exit: on loaded shared cores at 20x its
            # frames come more than two sample times (30 ms) apart now and then, and the spec
            # makes that a stale tick.
            assert "no valid sensor reading" in t.reason
            continue
        assert (t.mode, t.weights_version, t.learner_alive) == ("learning", 1, False)
        assert "no learner" in t.reason
        acted += 1

    plant.send_signal(signal.SIGTERM)
    plant.wait(WAIT_S)
    while t.mode != "stale_sensor":
        t = telemetry.get(timeout=WAIT_S)
    assert t.executed_action is None and "no valid sensor reading" in t.reason
    while (c := commands.get(timeout=WAIT_S)).seq < t.tick:
        pass
    assert c.setpoints == {"x": 0.0, "yaw": 0.0}
