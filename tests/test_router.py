"""`sonqld router`: a Zenoh router as a service on loopback (free port, multicast off)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import zenoh

from sonqld.demo import free_port

SONQLD = [sys.executable, "-m", "sonqld.cli"]


def client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)


def test_the_router_says_ready_routes_between_clients_and_stops_on_sigterm(
    tmp_path: Path,
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    notify = tmp_path / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(notify))
        sock.settimeout(30.0)
        env = dict(os.environ, NOTIFY_SOCKET=str(notify))
        proc = subprocess.Popen(
            [*SONQLD, "router", "--listen", endpoint],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        try:
            assert b"READY=1" in sock.recv(4096)
            a, b = client(endpoint), client(endpoint)
            got = threading.Event()
            sub = b.declare_subscriber("sonql/r1/b/d/samples", lambda s: got.set())
            for _ in range(50):  # until the subscription has reached the router
                a.put("sonql/r1/b/d/samples", b"through the router")
                if got.wait(0.1):
                    break
            assert got.is_set(), "nothing came through the router"
            sub.undeclare()
            a.close()
            b.close()
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(10) == 0
            assert b"STOPPING=1" in sock.recv(4096)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def test_a_config_file_that_is_not_there_exits_2(tmp_path: Path) -> None:
    done = subprocess.run(
        [*SONQLD, "router", "--config", str(tmp_path / "nope.json5")],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2 and "invalid router config" in done.stderr, done.stderr
