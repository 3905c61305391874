"""The shipped mTLS router and client configs, and their access control, on loopback.

Certificates come from the shipped deploy/certs/make-certs.sh; the Zenoh sessions are opened
from the shipped deploy/zenoh/*.json5 files, with only their endpoints and certificate paths
rewritten to a temporary directory and a free 127.0.0.1 port. So the test proves the files an
operator installs, not a copy of them.
"""

from __future__ import annotations

import contextlib
import re
import shutil
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
import zenoh.ext

from sonqld.demo import free_port

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
MAKE_CERTS = ROOT / "deploy" / "certs" / "make-certs.sh"
ROLES = ["router", "daemon", "learner", "plant", "dashboard", "operator"]
STRANGER = "stranger"  # a certificate from our CA, but a name no policy knows
CONNECT_TIMEOUT_MS = 2000
WEIGHTS = "sonql/r1/follow/yaw/weights"
VELOCITY = "uris/r1/cmd/velocity"
SPEC = "sonql/r1/follow/yaw/spec"

pytestmark = [
    pytest.mark.timeout(120),
    pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command"),
]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Our CA with one certificate per role, and a stranger CA issuing a `learner` too."""
    base = tmp_path_factory.mktemp("pki")
    for name, roles in (("ours", [*ROLES, STRANGER]), ("foreign", ["learner"])):
        subprocess.run(
            [str(MAKE_CERTS), "-d", str(base / name), "--days", "2", *roles],
            check=True,
            capture_output=True,
            timeout=60,
        )
    return {"ours": base / "ours", "foreign": base / "foreign"}


def _config(
    name: str, port: int, certs: Path, role: str = "learner", ca: Path | None = None
) -> zenoh.Config:
    """A shipped config with its endpoint on 127.0.0.1:port and its files from ``certs``."""
    text = (ZENOH_DIR / f"{name}.json5").read_text()
    text = text.replace("0.0.0.0:7447", f"127.0.0.1:{port}")
    text = text.replace("router.sonqld.example:7447", f"127.0.0.1:{port}")
    text = text.replace("/etc/sonqld/certs/learner.", f"/etc/sonqld/certs/{role}.")
    text = text.replace("/etc/sonqld/certs/ca.pem", str((ca or certs) / "ca.pem"))
    text = text.replace("/etc/sonqld/certs/", f"{certs}/")
    endpoints = re.findall(r'"(?:tcp|tls|udp|quic)/([^"]+)"', text)
    assert endpoints and all(e == f"127.0.0.1:{port}" for e in endpoints), endpoints
    assert '"/etc/sonqld' not in text, "a certificate path was left unsubstituted"
    conf = zenoh.Config.from_json5(text)
    conf.insert_json5("connect/timeout_ms", str(CONNECT_TIMEOUT_MS))
    return conf


@contextlib.contextmanager
def _network(
    pki: dict[str, Path], access_control: bool = True
) -> Iterator[tuple[int, dict[str, zenoh.Session]]]:
    """The shipped production router (mTLS + access control) on a free loopback port, and
    one client per identity from the shipped client-mtls.json5."""
    port = free_port()
    conf = _config("router-mtls", port, pki["ours"])
    if not access_control:
        conf.insert_json5("access_control/enabled", "false")
    opened: dict[str, zenoh.Session] = {}
    router = zenoh.open(conf)
    try:
        for role in [*ROLES[1:], STRANGER]:
            opened[role] = zenoh.open(_config("client-mtls", port, pki["ours"], role))
        yield port, opened
    finally:
        for s in opened.values():
            s.close()
        router.close()


@pytest.fixture(scope="module")
def network(pki: dict[str, Path]) -> Iterator[tuple[int, dict[str, zenoh.Session]]]:
    with _network(pki) as net:
        yield net


@pytest.fixture(scope="module")
def router(network: tuple[int, dict[str, zenoh.Session]]) -> int:
    return network[0]


@pytest.fixture(scope="module")
def sessions(network: tuple[int, dict[str, zenoh.Session]]) -> dict[str, zenoh.Session]:
    return network[1]


class Inbox:
    """Thread-safe record of what a callback received, with a bounded wait."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append(bytes(sample.payload.to_bytes()))
            self._cond.notify_all()

    def wait_for(self, item: bytes, timeout: float = 5.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: item in self.items, timeout)


def _settle(check: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(0.02)
    return False


# --- (a) only certificates from our CA get in -------------------------------------------------


def _refused(conf: zenoh.Config) -> float:
    start = time.monotonic()
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()
    return time.monotonic() - start


def test_client_without_certificate_is_refused(router: int, pki: dict[str, Path]) -> None:
    # client-tls.json5 trusts the router's CA but presents no certificate of its own.
    elapsed = _refused(_config("client-tls", router, pki["ours"]))
    assert elapsed < CONNECT_TIMEOUT_MS / 1000 + 5


def test_client_with_certificate_from_another_ca_is_refused(
    router: int, pki: dict[str, Path]
) -> None:
    # A `learner` certificate, but signed by a CA the router does not trust.
    conf = _config("client-mtls", router, pki["foreign"], "learner", ca=pki["ours"])
    assert _refused(conf) < CONNECT_TIMEOUT_MS / 1000 + 5


def test_client_not_trusting_the_router_refuses_it(router: int, pki: dict[str, Path]) -> None:
    # Our learner's own certificate, but trusting only the foreign CA: the router is unknown.
    conf = _config("client-mtls", router, pki["ours"], "learner", ca=pki["foreign"])
    assert _refused(conf) < CONNECT_TIMEOUT_MS / 1000 + 5


def test_plain_tcp_to_the_tls_port_is_refused(router: int, pki: dict[str, Path]) -> None:
    conf = _config("client", router, pki["ours"])
    conf.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{router}"]')
    assert _refused(conf) < CONNECT_TIMEOUT_MS / 1000 + 5


# --- (b) access control by certificate common name -------------------------------------------


def test_only_the_learner_publishes_weights(sessions: dict[str, zenoh.Session]) -> None:
    inbox = Inbox()
    sub = sessions["daemon"].declare_subscriber("sonql/*/*/*/weights", inbox)
    try:
        time.sleep(0.3)  # let the subscription reach the router and the publishers
        for role in ("plant", "dashboard", "operator", STRANGER):
            sessions[role].put(WEIGHTS, f"forged by {role}".encode())
            sessions[role].put("sonql/**", f"wildcard by {role}".encode())
            sessions[role].delete(WEIGHTS)
        time.sleep(0.3)
        sessions["learner"].put(WEIGHTS, b"learner v1")
        assert inbox.wait_for(b"learner v1")
        time.sleep(0.5)
        assert inbox.items == [b"learner v1"]
    finally:
        sub.undeclare()


@pytest.mark.parametrize(
    ("key", "owner", "reader"),
    [
        (VELOCITY, "daemon", "plant"),
        ("sonql/r1/centre/action", "daemon", "plant"),  # the external behaviour's
        ("sonql/r1/centre/observation", "plant", "daemon"),
    ],
)
def test_only_its_owner_publishes_a_plant_key(
    sessions: dict[str, zenoh.Session], key: str, owner: str, reader: str
) -> None:
    inbox = Inbox()
    sub = sessions[reader].declare_subscriber(key, inbox)
    try:
        time.sleep(0.3)
        everyone = {"daemon", "learner", "plant", "dashboard", "operator", STRANGER}
        for role in sorted(everyone - {owner, reader}):
            sessions[role].put(key, f"forged by {role}".encode())
            sessions[role].put("uris/r1/**", f"wildcard by {role}".encode())
        time.sleep(0.3)
        sessions[owner].put(key, b"the owner's")
        assert inbox.wait_for(b"the owner's")
        time.sleep(0.5)
        assert inbox.items == [b"the owner's"]
    finally:
        sub.undeclare()


@pytest.mark.parametrize(
    ("key", "owner", "reader"), [(WEIGHTS, "learner", "daemon"), (SPEC, "daemon", "learner")]
)
def test_late_joiner_gets_only_the_owners_cached_value(
    sessions: dict[str, zenoh.Session], key: str, owner: str, reader: str
) -> None:
    """The real weights and spec paths (advanced pub/sub, history from the publisher's cache)
    still work under access control, and a forged cache (queryable + reply) is not served."""
    cache = zenoh.ext.CacheConfig(max_samples=1)
    forger = "plant"
    publishers = {
        role: zenoh.ext.declare_advanced_publisher(
            sessions[role], key, cache=cache, publisher_detection=True
        )
        for role in (forger, owner)
    }
    inbox = Inbox()
    sub = None
    try:
        publishers[forger].put(b"forged cache")
        publishers[owner].put(b"cached v7")
        time.sleep(0.3)
        sub = zenoh.ext.declare_advanced_subscriber(
            sessions[reader],
            key.replace("r1/follow/yaw", "*/*/*"),
            inbox,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
        )
        assert inbox.wait_for(b"cached v7")
        time.sleep(0.5)
        assert inbox.items == [b"cached v7"]
    finally:
        if sub is not None:
            sub.undeclare()
        for p in publishers.values():
            p.undeclare()


def test_liveliness_cannot_be_spoofed(sessions: dict[str, zenoh.Session]) -> None:
    seen: list[str] = []
    watcher = (
        sessions["dashboard"]
        .liveliness()
        .declare_subscriber(
            "sonql/r1/alive/*", lambda s: seen.append(str(s.key_expr)), history=True
        )
    )
    tokens = [
        sessions["plant"].liveliness().declare_token("sonql/r1/alive/learner"),
        sessions["plant"].liveliness().declare_token("sonql/r1/alive/daemon"),
    ]
    try:
        time.sleep(0.5)
        assert seen == []
        tokens.append(sessions["learner"].liveliness().declare_token("sonql/r1/alive/learner"))
        assert _settle(lambda: seen == ["sonql/r1/alive/learner"])
    finally:
        for t in tokens:
            t.undeclare()
        watcher.undeclare()


def test_only_the_operator_queries_admin(sessions: dict[str, zenoh.Session]) -> None:
    key = "sonql/r1/follow/yaw/admin/pause"
    served: list[str] = []

    def serve(query: zenoh.Query) -> None:
        served.append(str(query.key_expr))
        query.reply(query.key_expr, b"paused")

    queryable = sessions["daemon"].declare_queryable(key, serve, complete=True)
    try:
        time.sleep(0.3)
        for role in ("plant", "learner", "dashboard"):
            assert list(sessions[role].get(key, timeout=1.0)) == [], role
        replies = list(sessions["operator"].get(key, timeout=5.0))
        assert [bytes(r.ok.payload.to_bytes()) for r in replies if r.ok] == [b"paused"]
        assert served == [key]
    finally:
        queryable.undeclare()


def test_control_without_access_control_forgeries_arrive(pki: dict[str, Path]) -> None:
    """The same router with access control off: the forgeries above would be seen, so their
    absence there is the rules' doing, not a blind subscriber."""
    with _network(pki, access_control=False) as (_, sessions):
        weights, velocity = Inbox(), Inbox()
        subs: list[zenoh.Subscriber[None] | zenoh.ext.AdvancedSubscriber[None]] = [
            sessions["daemon"].declare_subscriber("sonql/*/*/*/weights", weights),
            sessions["plant"].declare_subscriber(VELOCITY, velocity),
        ]
        try:
            time.sleep(0.3)
            sessions["plant"].put("sonql/**", b"wildcard by plant")
            sessions[STRANGER].put(WEIGHTS, b"forged by stranger")
            sessions["learner"].put(VELOCITY, b"forged by learner")
            assert weights.wait_for(b"wildcard by plant")
            assert weights.wait_for(b"forged by stranger")
            assert velocity.wait_for(b"forged by learner")
            forged = zenoh.ext.declare_advanced_publisher(
                sessions["plant"], WEIGHTS, cache=zenoh.ext.CacheConfig(max_samples=1)
            )
            forged.put(b"forged cache")
            cached = Inbox()
            history = zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1)
            subs.append(
                zenoh.ext.declare_advanced_subscriber(
                    sessions["daemon"], WEIGHTS, cached, history=history
                )
            )
            assert cached.wait_for(b"forged cache")
            forged.undeclare()
        finally:
            for sub in subs:
                sub.undeclare()


def test_ca_rotation_with_a_bundle(pki: dict[str, Path], tmp_path: Path) -> None:
    """operations.md's CA rotation, step 2: with both CAs trusted, a certificate from either
    gets in, so machines can move to the new CA one at a time."""
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / "ca.pem").write_text(
        (pki["ours"] / "ca.pem").read_text() + (pki["foreign"] / "ca.pem").read_text()
    )
    port = free_port()
    router = zenoh.open(_config("router-mtls", port, pki["ours"], ca=bundle))
    try:
        for certs in (pki["ours"], pki["foreign"]):  # the old CA's learner, the new one's
            zenoh.open(_config("client-mtls", port, certs, "learner", ca=bundle)).close()
    finally:
        router.close()
