"""Two sites through two routers, mutual TLS and access control on, on loopback.

Site A is the robot: its router (the shipped deploy/zenoh/site-a-router-mtls.json5), the plant
and the daemon as its clients. Site B is the GPU machine: its router
(site-b-router-mtls.json5, connected to site A's over mutual TLS) and the learner as its
client. Every process presents its own certificate (client-mtls.json5; tests/sites.py rewrites
only endpoints and certificate paths). The test kills each router with SIGKILL in turn and
restarts it while the processes run on: no process is restarted, and every sample the daemon
published reaches the learner's database (its advanced subscriber recovers what the link lost
from the daemon's cache).
"""

from __future__ import annotations

import itertools
import json
import re
import shutil
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
import zenoh
from sites import STREAM, ZENOH_DIR, Sites, wait_for

from schemas import StreamTopic, Weights, decode, stream_key

pytestmark = pytest.mark.timeout(180)

FORGED = b"forged weights, put by the operator at site B"
TIME_SCALE = 20.0
PERIOD_S = 0.3 / TIME_SCALE
"""The daemon's tick, wall s (URIS samples each 0.3 s)."""
OUTAGE_S = 2.0
"""How long each router stays down: at 20x, about 130 ticks of the daemon's."""


def learner_and_daemon(sites: Sites) -> tuple[dict[str, Any], dict[str, Any]]:
    """The daemon's and the learner's admin status, asked from site A (the learner's reply
    comes back through both routers)."""
    replies = {r["role"]: r for r in sites.admin_status("a")}
    assert set(replies) == {"daemon", "learner"}, replies
    return replies["daemon"], replies["learner"]


def caught_up(sites: Sites, since: int) -> bool:
    """The learner has every sample from seq 0 to past `since`, none missed."""
    try:
        daemon, learner = learner_and_daemon(sites)
    except AssertionError:
        return False
    return bool(
        learner["next_seq"] is not None
        and learner["next_seq"] > since
        and learner["samples_received"] == learner["next_seq"]
        and learner["samples_missed"] == 0
        and learner["zenoh_misses"] == 0
        and daemon["samples_published"] - learner["next_seq"] < 20
    )


def access_control(name: str) -> dict[str, Any]:
    conf = zenoh.Config.from_json5((ZENOH_DIR / f"{name}.json5").read_text())
    return dict(json.loads(conf.get_json("access_control")))


@pytest.mark.parametrize("site", ["a", "b"])
def test_a_sites_router_has_the_production_rules_plus_the_other_sites_router(site: str) -> None:
    """Each site's router holds its clients to router-mtls.json5's rules, unchanged, and
    admits a `router` certificate to forward exactly what any client may be delivered."""
    production, ours = access_control("router-mtls"), access_control(f"site-{site}-router-mtls")
    by_id = {name: {x["id"]: x for x in ours[name]} for name in ("rules", "subjects", "policies")}
    forward = by_id["rules"].pop("forward")
    router = by_id["subjects"].pop("router")
    assert router["cert_common_names"] == ["router"], router
    policy = by_id["policies"].pop("router")
    assert (policy["rules"], policy["subjects"]) == (["forward", "deliver"], ["router"])
    for name, items in by_id.items():
        assert list(items.values()) == production[name], name
    assert {k: v for k, v in ours.items() if k not in by_id} == {
        k: v for k, v in production.items() if k not in by_id
    }
    deliver = by_id["rules"]["deliver"]
    assert forward["flows"] == ["ingress"] and forward["permission"] == "allow"
    assert forward["key_exprs"] == deliver["key_exprs"]
    assert set(forward["messages"]) == set(deliver["messages"])


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_two_sites_learn_through_two_routers_and_ride_out_either_router_restarting(
    tmp_path: Path, stack: ExitStack
) -> None:
    sites = Sites(stack, tmp_path, time_scale=TIME_SCALE)
    started = time.monotonic()
    sites.start_router("a")
    sites.start_router("b")
    sites.open_observers()
    procs = {
        "learner": sites.start("learner"),  # its token seen at site A: through both routers
        "daemon": sites.start("daemon"),
        "plant": sites.start("plant", "--seed", "3"),
    }
    pids = {role: p.pid for role, p in procs.items()}

    # 1. Samples go A -> B into the learner's database, weights B -> A into the daemon's hands.
    wait_for(
        lambda: (t := sites.last("telemetry")) is not None and t.weights_version >= 3,
        "the daemon acting on learnt weights",
    )
    daemon, learner = learner_and_daemon(sites)
    assert daemon["pid"] == pids["daemon"] and learner["pid"] == pids["learner"]
    assert learner["db_size"] > 0 and learner["samples_received"] > 0

    # Access control holds across the link: weights forged at site B by the operator (who
    # may only query) never reach site A, while the learner's do.
    weights_key = stream_key(STREAM, StreamTopic.WEIGHTS)
    at_a: list[bytes] = []
    lock = threading.Lock()

    def on_weights(sample: Any) -> None:
        with lock:
            at_a.append(bytes(sample.payload.to_bytes()))

    def newest() -> int:
        with lock:
            return max(
                (decode(weights_key, w, Weights).version for w in at_a if w != FORGED), default=0
            )

    sub = sites.sessions["a"].declare_subscriber(weights_key, on_weights)
    stack.callback(sub.undeclare)
    real = sites.last("telemetry").weights_version
    for _ in range(5):
        sites.sessions["b"].put(weights_key, FORGED)
        time.sleep(0.05)
    wait_for(lambda: newest() > real, "the learner's weights at site A")
    time.sleep(0.3)
    with lock:
        assert FORGED not in at_a

    followed = sites.log("daemon").count("following a new learner")
    # 2. Each router killed and restarted in turn: B (the learner cut off), then A (the daemon
    # cut off from its plant and from the learner).
    for site in ("b", "a"):
        daemon, learner = learner_and_daemon(sites)
        published = daemon["samples_published"]
        version = sites.last("telemetry").weights_version
        stale_logged = sites.log("daemon").count("no valid sensor reading")
        killed = time.monotonic()
        sites.kill_router(site)
        time.sleep(OUTAGE_S)
        restarting = time.monotonic()
        sites.start_router(site)
        back = time.monotonic()
        wait_for(
            lambda n=published: caught_up(sites, n + 1), f"the learner to catch up after {site}"
        )
        wait_for(
            lambda v=version: sites.last("telemetry").weights_version > v,
            f"newer weights in use after router {site}",
        )
        daemon, learner = learner_and_daemon(sites)
        print(
            f"router {site}: down {back - killed:.1f} s; daemon published {published} before, "
            f"{daemon['samples_published']} now; learner received {learner['samples_received']},"
            f" missed {learner['samples_missed']}, zenoh misses {learner['zenoh_misses']}, "
            f"db {learner['db_size']}, weights v{version} -> "
            f"v{sites.last('telemetry').weights_version}"
        )
        assert learner["samples_missed"] == 0 and learner["zenoh_misses"] == 0
        assert learner["samples_received"] == learner["next_seq"] > published
        with sites.lock:
            during = [t for at, t in sites.telemetry if killed <= at <= restarting]
            commands = [at for at, _ in sites.commands if killed <= at <= restarting]
        if site == "b":
            # The daemon's site is whole: it ticks on, on the last weights, and the plant gets
            # every command while the learner is unreachable.
            ticks = [t.tick for t in during]
            assert ticks and ticks == list(range(ticks[0], ticks[0] + len(ticks)))
            assert {t.weights_version for t in during} <= {version, version + 1, version + 2}
            assert "no_weights" not in {t.mode for t in during}
            assert not all(t.learner_alive for t in during), "the daemon did not see it go"
            gaps = [b - a for a, b in itertools.pairwise(commands)]
            assert len(commands) > 0.5 * OUTAGE_S / PERIOD_S and max(gaps) < 0.3, gaps
        else:
            # Its router gone, the daemon has no readings: it stops the robot (zero set-points,
            # no samples) and says so, then takes up the readings when the router is back.
            stale = sites.log("daemon").split("no valid sensor reading")
            since = "".join(stale[stale_logged + 1 :])
            blind = [float(x) for x in re.findall(r"readings back after ([0-9.]+) s", since)]
            assert blind and max(blind) > 0.5 * OUTAGE_S, since[-2000:]
            # It ticked on meanwhile, unseen (a stale tick each period), in the same process.
            with sites.lock:
                before = [(at, t.tick) for at, t in sites.telemetry if at < killed][-1]
                after = next((at, t.tick) for at, t in sites.telemetry if at > back)
            periods = (after[0] - before[0]) / PERIOD_S
            print(f"router a: {after[1] - before[1]} ticks in {periods:.0f} periods")
            assert after[1] - before[1] >= 0.5 * periods
        for role, proc in procs.items():
            assert proc.poll() is None, f"{role} died: {sites.log(role)[-2000:]}"

    # 3. The same processes throughout, learning on.
    daemon, learner = learner_and_daemon(sites)
    assert daemon["pid"] == pids["daemon"] and learner["pid"] == pids["learner"]
    assert {role: p.pid for role, p in procs.items() if p.poll() is None} == pids
    # The daemon took the learner back as the same one (its versions go on, not afresh).
    assert sites.log("daemon").count("following a new learner") == followed
    print(f"two sites: {time.monotonic() - started:.1f} s")
