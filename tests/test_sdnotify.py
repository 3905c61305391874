"""sd_notify client against a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from sonqld.demo import free_port
from sonqld.sdnotify import Notifier, notify, watchdog_interval


def _receive(sock: socket.socket) -> dict[str, str]:
    sock.settimeout(5)
    data = sock.recv(4096).decode()
    return dict(line.split("=", 1) for line in data.split("\n"))


@pytest.fixture
def manager(tmp_path: Path) -> Iterator[tuple[socket.socket, str]]:
    """A bound datagram socket at a file path, as systemd's notify socket."""
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    yield sock, path
    sock.close()


@pytest.fixture
def abstract_manager() -> Iterator[tuple[socket.socket, str]]:
    """The same in the abstract namespace: ``$NOTIFY_SOCKET`` is ``@name``."""
    name = f"sonqld-test-{uuid.uuid4().hex}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(b"\0" + name.encode())
    yield sock, "@" + name
    sock.close()


def test_off_without_notify_socket(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not Notifier().enabled
    assert notify(ready=True, status="x") is False


def test_path_socket(manager: tuple[socket.socket, str]) -> None:
    sock, path = manager
    n = Notifier({"NOTIFY_SOCKET": path})
    assert n.ready(status="serving")
    assert _receive(sock) == {"READY": "1", "STATUS": "serving"}
    assert n.watchdog()
    assert _receive(sock) == {"WATCHDOG": "1"}
    n.close()


def test_abstract_socket(abstract_manager: tuple[socket.socket, str]) -> None:
    sock, name = abstract_manager
    n = Notifier({"NOTIFY_SOCKET": name})
    assert n.stopping(status="bye")
    assert _receive(sock) == {"STOPPING": "1", "STATUS": "bye"}
    n.close()


def test_status_cannot_inject_lines(manager: tuple[socket.socket, str]) -> None:
    sock, path = manager
    n = Notifier({"NOTIFY_SOCKET": path})
    n.status("ok\nREADY=1")
    assert _receive(sock) == {"STATUS": "ok READY=1"}
    n.close()


def test_reloading_carries_monotonic_usec(manager: tuple[socket.socket, str]) -> None:
    sock, path = manager
    n = Notifier({"NOTIFY_SOCKET": path})
    n.reloading()
    got = _receive(sock)
    assert got["RELOADING"] == "1" and int(got["MONOTONIC_USEC"]) > 0
    n.close()


def test_manager_gone_is_not_an_error(tmp_path: Path) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody.sock")})
    assert n.enabled and n.watchdog() is False


def test_module_notify_follows_environment(
    manager: tuple[socket.socket, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    sock, path = manager
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    assert notify(watchdog=True, status="tick 3")
    assert _receive(sock) == {"WATCHDOG": "1", "STATUS": "tick 3"}
    monkeypatch.delenv("NOTIFY_SOCKET")
    assert notify(watchdog=True) is False


@pytest.mark.parametrize(
    ("env", "expected"),
    [
        ({}, None),
        ({"WATCHDOG_USEC": "20000000"}, 10.0),
        ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}, 1.5),
        ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": "me"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
    ],
)
def test_watchdog_interval(env: dict[str, str], expected: float | None) -> None:
    assert watchdog_interval(env) == expected


def test_subprocess_lifecycle(abstract_manager: tuple[socket.socket, str]) -> None:
    """A separate process, as systemd starts one, reports its whole life in order."""
    sock, name = abstract_manager
    child = textwrap.dedent(
        """
        from sonqld.sdnotify import notify, watchdog_interval
        assert watchdog_interval() == 2.5
        notify(ready=True)
        notify(status="learning, 12 samples")
        notify(watchdog=True)
        notify(stopping=True, status="SIGTERM")
        """
    )
    env = {**os.environ, "NOTIFY_SOCKET": name, "WATCHDOG_USEC": "5000000"}
    env.pop("WATCHDOG_PID", None)
    subprocess.run([sys.executable, "-c", child], env=env, check=True, timeout=30)
    assert [_receive(sock) for _ in range(4)] == [
        {"READY": "1"},
        {"STATUS": "learning, 12 samples"},
        {"WATCHDOG": "1"},
        {"STOPPING": "1", "STATUS": "SIGTERM"},
    ]


def test_plant_sim_speaks_to_systemd(abstract_manager: tuple[socket.socket, str]) -> None:
    """The plant node as sonqld-plant.service runs it: READY, then WATCHDOG, STOPPING on TERM."""
    sock, name = abstract_manager
    port = free_port()
    env = {**os.environ, "NOTIFY_SOCKET": name, "WATCHDOG_USEC": "200000"}
    env.pop("WATCHDOG_PID", None)
    plant = Path(sys.executable).with_name("plant-sim")
    argv = [str(plant), "uris", "--robot", "r1", "--time-scale", "20"]
    child = subprocess.Popen(
        [*argv, "--listen", f"tcp/127.0.0.1:{port}"], env=env, stderr=subprocess.DEVNULL
    )
    try:
        first = _receive(sock)
        assert first["READY"] == "1" and "plant r1 up" in first["STATUS"]
        ping = _receive(sock)
        assert ping["WATCHDOG"] == "1"
        assert ping.get("STATUS", "rejected: none").startswith("rejected: ")
        child.terminate()
        while "WATCHDOG" in (msg := _receive(sock)):
            pass
        assert msg == {"STOPPING": "1"}
        assert child.wait(timeout=10) == 0
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=10)
