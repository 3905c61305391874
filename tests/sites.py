"""Two sites on loopback: two Zenoh routers joined by mutual TLS, and processes as their clients.

Site A's router runs deploy/zenoh/site-a-router-mtls.json5, site B's site-b-router-mtls.json5
(which connects to site A's); every process is a client from deploy/zenoh/client-mtls.json5
with its own certificate, issued by the shipped deploy/certs/make-certs.sh. The shipped files
are used as they are, with only their endpoints (a free 127.0.0.1 port per router) and their
certificate paths (a temporary directory) rewritten, so a run proves the files an operator
installs. Access control is on throughout: the test's own sessions hold `operator`
certificates (they may subscribe to the documented keys and query the admin queryables).

Shared by tests/test_sites.py and bench/routers.py. Every wait is bounded and every child is
killed on teardown (the caller's ExitStack).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import zenoh
from procs import PLANT, ROBOT, SONQLD, STREAM, WAIT_S, wait_for

from schemas import (
    AdminReply,
    AdminRequest,
    LearnerStats,
    LearningSample,
    PlantTopic,
    SensorReading,
    StreamTopic,
    Telemetry,
    VelocityCommand,
    admin_key,
    decode,
    encode,
    plant_key,
    stream_key,
)
from sonqld import admin
from sonqld.appconfig import CONFIG_DIR, load
from sonqld.demo import free_port

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
MAKE_CERTS = ROOT / "deploy" / "certs" / "make-certs.sh"
IDENTITIES = ["router", "daemon", "learner", "plant", "operator"]
SITE_OF = {"plant": "a", "daemon": "a", "learner": "b"}
"""The robot's site (plant, daemon) and the GPU machine's (learner)."""


def make_pki(directory: Path, names: list[str] = IDENTITIES) -> Path:
    """Our CA and one certificate per identity, from the shipped script."""
    subprocess.run(
        [str(MAKE_CERTS), "-d", str(directory), "--days", "2", *names],
        check=True,
        capture_output=True,
        timeout=60,
    )
    return directory


def render(
    name: str,
    certs: Path,
    listen: int | None = None,
    connect: int | None = None,
    role: str = "learner",
) -> str:
    """The shipped deploy/zenoh/NAME.json5 with its endpoints on 127.0.0.1 (`listen`, and
    `connect` for the router or other site's router it connects to) and its certificate paths
    in `certs` (a client file's learner.pem/key become `role`'s)."""
    text = (ZENOH_DIR / f"{name}.json5").read_text()
    if listen is not None:
        text = text.replace("0.0.0.0:7447", f"127.0.0.1:{listen}")
    if connect is not None:
        for host in ("router.sonqld.example", "site-a.sonqld.example"):
            text = text.replace(f"{host}:7447", f"127.0.0.1:{connect}")
    text = text.replace("/etc/sonqld/certs/learner.", f"/etc/sonqld/certs/{role}.")
    text = text.replace("/etc/sonqld/certs/", f"{certs}/")
    endpoints = re.findall(r'"(?:tcp|tls|udp|quic)/([^"]+)"', text)
    wanted = {f"127.0.0.1:{p}" for p in (listen, connect) if p is not None}
    assert endpoints and set(endpoints) == wanted, (name, endpoints, wanted)
    assert '"/etc/sonqld' not in text, f"{name}: a certificate path was left unsubstituted"
    return text


class Sites:
    """Two routers, the processes as clients of them, and an operator session at each site.

    `direct=True` is the baseline for bench/routers.py: no routers, no TLS, the processes as
    loopback peers of one another through the shipped peer.json5 (gossip), as on one machine.
    """

    def __init__(
        self,
        stack: ExitStack,
        tmp: Path,
        time_scale: float = 20.0,
        direct: bool = False,
        **tables: Any,
    ) -> None:
        self.stack, self.tmp, self.time_scale, self.direct = stack, tmp, time_scale, direct
        self.port = {"a": free_port(), "b": free_port()}
        self.zenoh_dir = tmp / "zenoh"
        self.zenoh_dir.mkdir(parents=True, exist_ok=True)
        self.certs = make_pki(tmp / "certs") if not direct else tmp / "certs"
        self.routers: dict[str, subprocess.Popen[bytes]] = {}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.tables = tables
        self.lock = threading.Lock()
        self.telemetry: list[tuple[float, Telemetry]] = []
        self.commands: list[tuple[float, VelocityCommand]] = []
        self.samples: list[tuple[float, LearningSample]] = []
        self.readings: list[tuple[float, SensorReading]] = []
        self.stats: list[tuple[float, LearnerStats]] = []
        self.alive: dict[str, set[str]] = {"a": set(), "b": set()}
        self.sessions: dict[str, zenoh.Session] = {}

    # -- files ------------------------------------------------------------------------------

    def client_file(self, role: str) -> Path:
        """`role`'s Zenoh config: client-mtls.json5 at its site, or peer.json5 if direct."""
        path = self.zenoh_dir / f"{role}.json5"
        if self.direct:  # the others connect to the plant, which listens on port a
            text = (ZENOH_DIR / "peer.json5").read_text()
            text = text.replace("127.0.0.1:7447", f"127.0.0.1:{self.port['a']}")
        else:
            site = SITE_OF.get(role, "a")
            text = render("client-mtls", self.certs, connect=self.port[site], role=role)
        path.write_text(text)
        return path

    def router_file(self, site: str) -> Path:
        path = self.zenoh_dir / f"router-{site}.json5"
        path.write_text(
            render(
                f"site-{site}-router-mtls",
                self.certs,
                listen=self.port[site],
                connect=self.port["a"] if site == "b" else None,
            )
        )
        return path

    def config_file(self, role: str) -> Path:
        overrides: dict[str, Any] = {
            "zenoh": {"config_file": str(self.client_file(role))},
            "daemon": {
                "time_scale": self.time_scale,
                "realtime": {"policy": "other", "wait": 0.4 * 0.3 / self.time_scale},
            },
            "learner": {"checkpoint_dir": str(self.tmp / "ckpt"), "checkpoint_period": 1.0},
        }
        for name, table in self.tables.items():
            overrides[name] = {**overrides.get(name, {}), **table}
        cfg = load(CONFIG_DIR / "uris-yaw.toml", overrides)
        path = self.tmp / f"{role}.json"
        path.write_text(json.dumps(cfg.model_dump(mode="json")))
        return path

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    # -- processes --------------------------------------------------------------------------

    def _spawn(self, name: str, argv: list[str]) -> subprocess.Popen[bytes]:
        log = self.stack.enter_context((self.tmp / f"{name}.log").open("ab"))
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env)

        def kill() -> None:
            if proc.poll() is None:
                proc.kill()
            proc.wait(WAIT_S)

        self.stack.callback(kill)
        return proc

    def start_router(self, site: str) -> subprocess.Popen[bytes]:
        """Start (or restart) site's router and wait until it listens."""
        name = f"router-{site}"
        ups = self.log(name).count(" up") if (self.tmp / f"{name}.log").exists() else 0
        proc = self._spawn(name, [*SONQLD, "router", "--config", str(self.router_file(site))])
        self.routers[site] = proc
        wait_for(lambda: self.log(name).count(" up") > ups or proc.poll() is not None, f"{name} up")
        assert proc.poll() is None, self.log(name)[-3000:]
        return proc

    def kill_router(self, site: str) -> None:
        proc = self.routers.pop(site)
        proc.kill()
        proc.wait(WAIT_S)

    def start(self, role: str, *extra: str) -> subprocess.Popen[bytes]:
        """Start `learner`, `daemon` or `plant` and wait for its liveliness token."""
        if role == "plant":
            network = (
                ["--listen", f"tcp/127.0.0.1:{self.port['a']}"]
                if self.direct
                else ["--zenoh-config", str(self.client_file("plant"))]
            )
            argv = [*PLANT, *network, "--time-scale", str(self.time_scale)]
        else:
            verb = {"learner": "learn", "daemon": "run"}[role]
            argv = [*SONQLD, verb, "--config", str(self.config_file(role))]
        proc = self._spawn(role, [*argv, *extra])
        self.procs[role] = proc
        wait_for(lambda: role in self.alive["a"] or proc.poll() is not None, f"{role} up")
        assert proc.poll() is None, self.log(role)[-3000:]
        return proc

    # -- the operator's sessions ------------------------------------------------------------

    def open_observers(self) -> None:
        """An operator session at each site (one peer of the hub if direct): site A's records
        telemetry, commands, samples and readings, site B's the learner's stats."""
        for site in ("a",) if self.direct else ("a", "b"):
            if self.direct:
                conf = zenoh.Config()
                conf.insert_json5("mode", '"peer"')
                conf.insert_json5("scouting/multicast/enabled", "false")
                conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
                hub = [f"tcp/127.0.0.1:{self.port['a']}"]
                conf.insert_json5("connect/endpoints", json.dumps(hub))
            else:
                conf = zenoh.Config.from_json5(
                    render("client-mtls", self.certs, connect=self.port[site], role="operator")
                )
            session = zenoh.open(conf)
            self.stack.callback(session.close)
            self.sessions[site] = session
            self._subscribe(site, session)

    def _subscribe(self, site: str, session: zenoh.Session) -> None:
        def collector(key: str, name: str, model: type[Any]) -> zenoh.Subscriber[None]:
            def on(s: zenoh.Sample) -> None:
                msg = decode(key, s.payload.to_bytes(), model)
                with self.lock:
                    getattr(self, name).append((time.monotonic(), msg))

            return session.declare_subscriber(key, on)

        def on_alive(s: zenoh.Sample) -> None:
            role = str(s.key_expr).rsplit("/", 1)[-1]
            with self.lock:
                alive = self.alive[site]
                (alive.add if s.kind == zenoh.SampleKind.PUT else alive.discard)(role)

        subs: list[Any] = [
            session.liveliness().declare_subscriber(
                f"sonql/{ROBOT}/alive/*", on_alive, history=True
            )
        ]
        if site == "a":
            subs += [
                collector(stream_key(STREAM, StreamTopic.TELEMETRY), "telemetry", Telemetry),
                collector(
                    plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND), "commands", VelocityCommand
                ),
                collector(stream_key(STREAM, StreamTopic.SAMPLES), "samples", LearningSample),
                collector(plant_key(ROBOT, PlantTopic.SENSORS), "readings", SensorReading),
            ]
        if site == "b" or self.direct:
            subs.append(
                collector(stream_key(STREAM, StreamTopic.LEARNER_STATS), "stats", LearnerStats)
            )
        self.stack.callback(lambda: [s.undeclare() for s in subs])

    def last(self, name: str) -> Any:
        with self.lock:
            items = getattr(self, name)
            return items[-1][1] if items else None

    def admin_status(self, site: str) -> list[dict[str, Any]]:
        """Every `status` reply to an operator's query from `site`."""
        key = admin_key(STREAM, "status")
        payload = encode(AdminRequest(command="status", value=None))
        out = []
        for r in self.sessions[site].get(
            key, payload=payload, timeout=5.0, consolidation=admin.NO_CONSOLIDATION
        ):
            if r.ok is not None:
                out.append(decode(key, r.ok.payload.to_bytes(), AdminReply).status)
        return out
