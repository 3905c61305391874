"""Real processes on loopback for the fault, fuzz and soak runs: a hub session, spawning, waits.

The hub is the test's own Zenoh peer (multicast scouting off, a free 127.0.0.1 port); every
child connects to it. Every wait is bounded and every child is killed on teardown.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from schemas import (
    AdminReply,
    AdminRequest,
    LearnerStats,
    LearningSample,
    PlantTopic,
    SensorReading,
    StreamId,
    StreamTopic,
    Telemetry,
    VelocityCommand,
    admin_key,
    decode,
    encode,
    plant_key,
    stream_key,
)
from sonqld import admin, bus
from sonqld.appconfig import CONFIG_DIR, load
from sonqld.daemon import stream_spec
from sonqld.demo import free_port

WAIT_S = 30.0
ROBOT = "uris1"
STREAM = StreamId(ROBOT, "target_following", "yaw")
SONQLD = [sys.executable, "-m", "sonqld.cli"]
PLANT = [sys.executable, "-m", "plant_sim.cli", "uris", "--robot", ROBOT]


def wait_for(condition: Callable[[], bool], what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def loopback_session(stack: ExitStack) -> zenoh.Session:
    """A peer session on a free loopback port, no scouting, closed when the test ends."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{free_port()}"]))
    session = zenoh.open(conf)
    stack.callback(session.close)
    return session


def rss_kib(pid: int) -> int:
    """Resident memory of a process, KiB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


@dataclass
class Seen:
    """What the hub heard, with monotonic arrival times; read under `lock`."""

    telemetry: list[tuple[float, Telemetry]] = field(default_factory=list)
    commands: list[tuple[float, VelocityCommand]] = field(default_factory=list)
    samples: list[tuple[float, LearningSample]] = field(default_factory=list)
    readings: list[tuple[float, SensorReading]] = field(default_factory=list)
    stats: list[tuple[float, LearnerStats]] = field(default_factory=list)
    alive: set[str] = field(default_factory=set)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def last(self, name: str) -> Any:
        with self.lock:
            items = getattr(self, name)
            return items[-1][1] if items else None


class Rig:
    """A hub session, a config file for the children, and the children themselves."""

    def __init__(self, stack: ExitStack, tmp: Path, time_scale: float = 20.0, **tables: Any):
        self.stack, self.tmp, self.time_scale = stack, tmp, time_scale
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        overrides: dict[str, Any] = {
            "zenoh": {"connect": [self.endpoint]},
            # No real-time priority in tests, on shared cores: the plant's frames jitter by
            # milliseconds, so a tick waits for its reading up to 0.4 of the 15 ms period at
            # 20× rather than the 5 ms a SCHED_FIFO robot uses.
            "daemon": {
                "time_scale": time_scale,
                "realtime": {"policy": "other", "wait": 0.4 * 0.3 / time_scale},
            },
            "learner": {"checkpoint_dir": str(tmp / "ckpt"), "checkpoint_period": 1.0},
        }
        for name, table in tables.items():
            overrides[name] = {**overrides.get(name, {}), **table}
        self.cfg = load(CONFIG_DIR / "uris-yaw.toml", overrides)
        self.config_file = tmp / "config.json"
        self.write_config(self.cfg.model_dump(mode="json"))
        hub = zenoh.Config()
        hub.insert_json5("mode", '"peer"')
        hub.insert_json5("scouting/multicast/enabled", "false")
        hub.insert_json5("listen/endpoints", json.dumps([self.endpoint]))
        self.session = zenoh.open(hub)
        stack.callback(self.session.close)
        self.seen = Seen()
        self._subscribe()
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def write_config(self, data: dict[str, Any]) -> None:
        tmp = self.config_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        tmp.replace(self.config_file)

    def _subscribe(self) -> None:
        seen = self.seen

        def collector(key: str, name: str, model: type[Any]) -> zenoh.Subscriber:
            def on(s: zenoh.Sample) -> None:
                try:
                    msg = decode(key, s.payload.to_bytes(), model)
                except ValueError:
                    return  # the fuzzer's own garbage
                with seen.lock:
                    getattr(seen, name).append((time.monotonic(), msg))

            return self.session.declare_subscriber(key, on)

        def on_alive(s: zenoh.Sample) -> None:
            role = str(s.key_expr).rsplit("/", 1)[-1]
            with seen.lock:
                (seen.alive.add if s.kind == zenoh.SampleKind.PUT else seen.alive.discard)(role)

        subs = [
            collector(stream_key(STREAM, StreamTopic.TELEMETRY), "telemetry", Telemetry),
            collector(plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND), "commands", VelocityCommand),
            collector(stream_key(STREAM, StreamTopic.SAMPLES), "samples", LearningSample),
            collector(plant_key(ROBOT, PlantTopic.SENSORS), "readings", SensorReading),
            collector(stream_key(STREAM, StreamTopic.LEARNER_STATS), "stats", LearnerStats),
            self.session.liveliness().declare_subscriber(
                f"sonql/{ROBOT}/alive/*", on_alive, history=True
            ),
        ]
        self.stack.callback(lambda: [s.undeclare() for s in subs])

    def start(self, role: str, *extra: str) -> subprocess.Popen[bytes]:
        """Start `learner`, `daemon` or `plant` and wait for its liveliness token."""
        argv = {
            "learner": [*SONQLD, "learn", "--config", str(self.config_file)],
            "daemon": [*SONQLD, "run", "--config", str(self.config_file)],
            "plant": [*PLANT, "--connect", self.endpoint, "--time-scale", str(self.time_scale)],
        }[role]
        log = self.stack.enter_context((self.tmp / f"{role}.log").open("ab"))
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.Popen([*argv, *extra], stdout=log, stderr=subprocess.STDOUT, env=env)

        def kill() -> None:
            if proc.poll() is None:
                proc.kill()
            proc.wait(WAIT_S)

        self.stack.callback(kill)
        self.procs[role] = proc
        with self.seen.lock:
            self.seen.alive.discard(role)
        wait_for(lambda: role in self.seen.alive or proc.poll() is not None, f"{role} up")
        assert proc.poll() is None, self.log(role)[-3000:]
        return proc

    def publish_spec(self, stream: StreamId = STREAM) -> None:
        """Publish `stream`'s spec as its daemon would (cached for late joiners), for a
        learner the test feeds samples itself: a learner builds a stream from its spec."""
        pub = bus.latest_publisher(self.session, stream_key(stream, StreamTopic.SPEC))
        self.stack.callback(pub.undeclare)
        pub.put(encode(stream_spec(self.cfg, self.cfg.behaviour(), stream.dof)))

    def log(self, role: str) -> str:
        return (self.tmp / f"{role}.log").read_text(errors="replace")

    def admin(
        self, command: str, value: float | None = None, stream: StreamId = STREAM
    ) -> list[AdminReply]:
        key = admin_key(stream, command)  # type: ignore[arg-type]
        payload = encode(AdminRequest(command=command, value=value))
        out = []
        for r in self.session.get(
            key, payload=payload, timeout=5.0, consolidation=admin.NO_CONSOLIDATION
        ):
            if r.ok is not None:
                out.append(decode(key, r.ok.payload.to_bytes(), AdminReply))
        return out

    def checkpoints(self) -> list[Path]:
        return sorted((self.tmp / "ckpt").glob("ckpt-*.sqck"))
