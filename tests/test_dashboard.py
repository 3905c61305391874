"""The live dashboard: geometry and maps in-process; the bridge over real Zenoh on loopback.

Integration tests run `sonqld dashboard` as a subprocess next to the real URIS plant node in
lock-step. The test session is a Zenoh router on a free 127.0.0.1 port (multicast off), so
plant and bridge reach each other through it; it plays the daemon and the learner: a
proportional policy on the sensor readings, its telemetry, learner stats and weights of a
hand-built net whose greedy action is that same policy. Every wait is bounded and every
process is killed in a `finally`. The browser test needs Debian's chromium (/usr/bin/chromium)
and is skipped without it; SONQLD_DOCS_SCREENSHOT=1 makes it refresh docs/img/dashboard.png.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.parse
import urllib.request
from collections import Counter
from collections.abc import Iterator
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
import zenoh

from plant_sim.uris.camera import project
from plant_sim.uris.config import Dof, UrisConfig
from plant_sim.uris.dynamics import VehicleState
from schemas import (
    GroundTruth,
    LearnerStats,
    PlantTopic,
    Pose2D,
    SensorReading,
    StreamId,
    StreamTopic,
    TargetPosition,
    Telemetry,
    VelocityCommand,
    Weights,
    alive_key,
    decode,
    encode,
    plant_key,
    stream_key,
)
from sonqld.behaviours.uris import reward
from sonqld.dashboard import cli as dashboard_cli
from sonqld.dashboard.bridge import DropBuffer, LatestBuffer, Outputs, analytics_off_env
from sonqld.dashboard.config import DashboardConfig, uris_actions
from sonqld.dashboard.recorder import blueprint
from sonqld.dashboard.scene import fov_wedge, greedy_map, image_u, map_pixel, project_target
from sonqld.demo import free_port

ROBOT = "r1"
BEHAVIOR = "follow"
WAIT_S = 20.0
RERUN = str(Path(sys.executable).with_name("rerun"))
CHROMIUM = Path("/usr/bin/chromium")
DOCS_IMG = Path(__file__).resolve().parents[1] / "docs" / "img" / "dashboard.png"
GAIN, DAMPING = 3.0, 0.3
"""The fake policy, in scaled units: action = clip(GAIN · (position + DAMPING · velocity))."""


# ------------------------------------------------------------------------------ in-process


def bump_net(gain: float = GAIN) -> list[tuple[np.ndarray, np.ndarray]]:
    """Q(s, a) = g(a - f(s)), f = gain·(p + DAMPING·v), g(x) = tanh(x + 1) - tanh(x - 1).

    g falls strictly with |x|, so the greedy action is the one nearest f: two tanh units.
    """
    row = [-gain, -gain * DAMPING, 1.0]  # inputs: position, velocity, scaled action
    w1 = np.array([row, row], dtype=np.float32)
    b1 = np.array([1.0, -1.0], dtype=np.float32)
    return [(w1, b1), (np.array([[1.0, -1.0]], dtype=np.float32), np.zeros(1, np.float32))]


def test_greedy_map_is_the_policy_the_net_encodes() -> None:
    acts = uris_actions()["yaw"]
    grid = greedy_map(bump_net(), acts.scaled(), acts.values(), 21)
    axis = np.linspace(-1, 1, 21)
    pos, vel = np.meshgrid(axis, axis[::-1])  # row 0 = velocity +1
    want = np.clip(GAIN * (pos + DAMPING * vel), -1, 1) * acts.high
    step = (acts.high - acts.low) / (acts.count - 1)
    assert np.abs(grid - want).max() <= step + 1e-9
    assert grid[0, -1] == acts.high and grid[-1, 0] == acts.low  # corners saturate
    assert map_pixel((-1.0, 1.0), 21) == (0.5, 0.5)
    assert map_pixel((1.0, -1.0), 21) == (20.5, 20.5)


def truth_at(x: float, y: float, yaw: float, tx: float, ty: float) -> GroundTruth:
    cfg = UrisConfig()
    return GroundTruth(
        stamp=1.0,
        vehicle=Pose2D(x=x, y=y, yaw=yaw),
        vehicle_velocity={"x": 0.0, "yaw": 0.0},
        target=TargetPosition(x=tx, y=ty),
        tank_radius=cfg.tank.radius,
        camera_fov=cfg.camera.horizontal_fov,
    )


@pytest.mark.parametrize(
    ("pose", "target"),
    [
        ((0.0, 0.0, 0.0), (1.5, 0.4)),
        ((0.5, -0.3, 2.0), (-0.2, 0.9)),
        ((0.0, 0.0, 0.0), (1.0, -0.4)),
        ((0.0, 0.0, 0.0), (1.0, -0.6)),  # just outside the field of view
        ((0.0, 0.0, 0.0), (-1.0, 0.0)),  # behind
    ],
)
def test_synthetic_camera_agrees_with_the_simulators_vision(
    pose: tuple[float, float, float], target: tuple[float, float]
) -> None:
    cfg, dash = UrisConfig(), DashboardConfig()
    truth = truth_at(*pose, *target)
    seen = project_target(truth, dash.camera_offset, dash.camera_range, 0.1, dash.image_size)
    sim = project(VehicleState(x=pose[0], y=pose[1], heading=pose[2]), target, cfg.camera)
    assert (seen is not None) == sim.visible
    if seen is not None:
        assert seen.u == pytest.approx(image_u(sim.position[1], dash.image_size[0]), abs=1e-6)


def test_fov_stays_in_the_tank() -> None:
    dash = DashboardConfig()
    near_wall = truth_at(1.8, 0.0, 0.2, 0.0, 0.0)
    wedge = fov_wedge(near_wall, dash.camera_offset, dash.camera_range)
    assert np.hypot(wedge[:, 0], wedge[:, 1]).max() <= near_wall.tank_radius + 1e-9


def test_buffers_drop_instead_of_growing() -> None:
    fifo = DropBuffer(3)
    for i in range(5):
        fifo.put("k", bytes([i]))
    assert [p for _, p in fifo.take()] == [b"\x02", b"\x03", b"\x04"] and fifo.dropped == 2
    latest = LatestBuffer()
    for i in range(4):
        latest.put(f"k{i % 2}", bytes([i]))
    assert sorted(latest.take()) == [("k0", b"\x02"), ("k1", b"\x03")] and latest.dropped == 2
    assert latest.take() == []


def test_outputs_default_to_loopback_and_analytics_off() -> None:
    with pytest.raises(ValueError, match="no output"):
        Outputs()
    with pytest.raises(ValueError, match="at most one"):
        Outputs(spawn=True, web=True)
    web = Outputs(web=True, port=9877, web_port=9091)
    assert web.bind == "127.0.0.1"
    assert (
        web.web_url() == "http://127.0.0.1:9091/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9877%2Fproxy"
    )
    env = analytics_off_env({"FORCE_RERUN_ANALYTICS": "1"})
    assert "FORCE_RERUN_ANALYTICS" not in env and env["CI"]
    assert blueprint(DashboardConfig(robot=ROBOT)) is not None


# ---------------------------------------------------------------------- over Zenoh, for real


class FakeDaemon:
    """Plays daemon and learner on the router session: one tick per sensor reading."""

    def __init__(self, session: zenoh.Session, ticks: int, weights_every: int = 10) -> None:
        self.session = session
        self.ticks = ticks
        self.weights_every = weights_every
        self.cfg = UrisConfig()
        self.tick = 0
        self.weights_sent = 0
        self.done = threading.Event()
        self._last_seq = -1
        self._avg: dict[str, list[float]] = {d.value: [] for d in Dof}
        self._sub = session.declare_subscriber(
            plant_key(ROBOT, PlantTopic.SENSORS), self._on_sensors
        )

    def close(self) -> None:
        self._sub.undeclare()

    def kick(self) -> None:
        """Lock-step starts on the first command."""
        self._command({"x": 0.0, "yaw": 0.0}, 0.0)

    def _command(self, setpoints: dict[str, float], stamp: float) -> None:
        cmd = VelocityCommand(
            seq=self.tick, stamp=stamp, setpoints=setpoints, ttl=1.0, source="test"
        )
        self.session.put(plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND), encode(cmd))

    def _on_sensors(self, sample: zenoh.Sample) -> None:
        reading = decode("sensors", sample.payload.to_bytes(), SensorReading)
        if reading.seq == self._last_seq or self.done.is_set():
            return
        self._last_seq = reading.seq
        setpoints = {}
        for dof in Dof:
            d = dof.value
            m = reading.dofs[d]
            state = [
                m.position,
                max(-1.0, min(1.0, m.velocity / self.cfg.state.velocity_scale(dof))),
            ]
            limit = self.cfg.setpoint_limit(dof)
            action = max(-1.0, min(1.0, GAIN * (state[0] + DAMPING * state[1]))) * limit
            explore = self.tick % 7 == 3  # an ε-greedy step: executed ≠ proposed
            executed = -0.5 * action if explore else action
            setpoints[d] = executed
            r = reward(m.position, reading.target_visible, self.cfg.reward)
            self._avg[d] = [*self._avg[d][-19:], r]
            version = self.tick // self.weights_every
            tel = Telemetry(
                tick=self.tick,
                stamp=reading.stamp,
                state=state,
                proposed_action=action,
                executed_action=executed,
                reward=r,
                avg_reward_20=sum(self._avg[d]) / len(self._avg[d]),
                epsilon=0.3,
                weights_version=version,
                lateness=0.001 * (self.tick % 5),
                mode="learning" if version else "no_weights",
                reason="test",
                learner_alive=True,
            )
            stream = StreamId(ROBOT, BEHAVIOR, d)
            self.session.put(stream_key(stream, StreamTopic.TELEMETRY), encode(tel))
            if self.tick % self.weights_every == 0:
                self._learner(stream, reading.stamp, version + 1)
        self.tick += 1
        if self.tick >= self.ticks:
            self.done.set()
            return
        self._command(setpoints, reading.stamp)

    def _learner(self, stream: StreamId, stamp: float, version: int) -> None:
        stats = LearnerStats(
            stamp=stamp,
            td_loss=1.0 / version,
            sweeps_per_s=50.0,
            db_size=10 * version,
            samples_received=self.tick,
            samples_missed=0,
            weights_version=version,
            iterations=self.tick,
        )
        self.session.put(stream_key(stream, StreamTopic.LEARNER_STATS), encode(stats))
        net = Weights.from_arrays(
            bump_net(GAIN * min(1.0, version / 4)),
            version=version,
            stamp=stamp,
            samples_seen=self.tick,
            db_size=10 * version,
        )
        self.session.put(stream_key(stream, StreamTopic.WEIGHTS), encode(net))
        self.weights_sent += 1


def kill(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait(timeout=5.0)


@contextlib.contextmanager
def system(dashboard_args: list[str]) -> Iterator[tuple[zenoh.Session, subprocess.Popen[bytes]]]:
    """A router session, the lock-step plant and the bridge, all on loopback."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    env = analytics_off_env()
    with contextlib.ExitStack() as stack:
        session = zenoh.open(conf)
        stack.callback(session.close)
        plant = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "plant_sim.cli",
                "uris",
                "--robot",
                ROBOT,
                "--lock-step",
                "--seed",
                "3",
                "--connect",
                endpoint,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        stack.callback(kill, plant)
        bridge = subprocess.Popen(
            dashboard_cli.command(ROBOT, connect=[endpoint], extra=dashboard_args),
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        stack.callback(kill, bridge)
        for role in ("plant", "dashboard"):
            wait_for_token(session, alive_key(ROBOT, role), bridge)
        yield session, bridge


def wait_for_token(session: zenoh.Session, key: str, bridge: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        assert bridge.poll() is None, bridge.communicate()[1].decode()
        if list(session.liveliness().get(key, timeout=0.5)):
            return
        time.sleep(0.1)
    pytest.fail(f"no liveliness token {key} within {WAIT_S} s")


def drive(session: zenoh.Session, ticks: int) -> FakeDaemon:
    daemon = FakeDaemon(session, ticks)
    try:
        daemon.kick()
        assert daemon.done.wait(WAIT_S), f"only {daemon.tick} of {ticks} ticks"
    finally:
        daemon.close()
    return daemon


def stop(bridge: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> str:
    bridge.send_signal(sig)
    _, err = bridge.communicate(timeout=15.0)
    assert bridge.returncode == 0, err.decode()
    return err.decode()


def rows_per_entity(rrd: Path) -> Counter[str]:
    """Rows per entity path of the recording (not the blueprint), from `rerun rrd print`."""
    out = subprocess.run(
        [RERUN, "rrd", "print", str(rrd)],
        capture_output=True,
        text=True,
        check=True,
        env=analytics_off_env(),
        timeout=60,
    ).stdout
    rows: Counter[str] = Counter()
    for n, entity in re.findall(r"with (\d+) rows \([^)]*\) - (\S+) - data columns", out):
        rows[entity] += int(n)
    return rows


def test_rrd_of_a_short_run_holds_the_dashboard(tmp_path: Path) -> None:
    ticks = 40
    rrd = tmp_path / "run" / "dashboard.rrd"
    with system(["--save", str(rrd), "--behavior", BEHAVIOR]) as (session, bridge):
        daemon = drive(session, ticks)
        time.sleep(0.5)  # let the last messages reach the bridge
        # A garbled message is reported and skipped, not fatal.
        session.put(stream_key(StreamId(ROBOT, BEHAVIOR, "yaw"), StreamTopic.TELEMETRY), b"\xc1")
        time.sleep(0.3)
        stop(bridge)
    verify = subprocess.run(
        [RERUN, "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        env=analytics_off_env(),
        timeout=60,
    )
    assert verify.returncode == 0, verify.stderr
    rows = rows_per_entity(rrd)
    r = f"/{ROBOT}"
    assert rows[f"{r}/tank/wall"] == 1 and rows[f"{r}/camera"] == 1  # static
    for name in ("vehicle", "vehicle/heading", "target", "camera_fov", "path"):
        assert ticks <= rows[f"{r}/tank/{name}"] <= ticks + 5, name  # + lock-step resends
    assert ticks <= rows[f"{r}/camera/target"] + 0 <= ticks + 5
    assert ticks <= rows[f"{r}/camera/detection"] <= ticks + 5
    for dof in ("x", "yaw"):
        p = f"{r}/{dof}"
        for name in (
            "state",
            "action/proposed",
            "action/executed",
            "reward",
            "reward/avg_20",
            "weights/acting",
            "lateness",
            "policy/state",
        ):
            # one row per tick, plus the static series style where there is one
            assert rows[f"{p}/{name}"] - (name != "policy/state") == ticks, (p, name)
        sent = daemon.weights_sent // 2
        assert 1 <= rows[f"{p}/policy"] <= sent
        assert rows[f"{p}/weights/published"] - 1 == rows[f"{p}/policy"]
        assert rows[f"{p}/learner/td_loss"] - 1 == sent
        assert rows[f"{p}/learner/db_size"] - 1 == sent
        assert rows[f"{p}/mode"] == 2  # no_weights, then learning
    assert rows[f"{r}/dashboard/log"] == 1  # the garbled message


# ------------------------------------------------------------------- web viewer in chromium


class Cdp:
    """The least of a Chrome DevTools Protocol client: one page, over a stdlib WebSocket."""

    def __init__(self, ws_url: str) -> None:
        url = urllib.parse.urlparse(ws_url)
        self._sock = socket.create_connection((url.hostname, url.port), timeout=60.0)
        key = base64.b64encode(os.urandom(16)).decode()
        request = (
            f"GET {url.path} HTTP/1.1\r\nHost: {url.netloc}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            "Sec-WebSocket-Version: 13\r\n\r\n"
        )
        self._sock.sendall(request.encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self._sock.recv(4096)
        head, self._buf = head.split(b"\r\n\r\n", 1)
        assert b" 101 " in head.split(b"\r\n")[0], head
        self._id = 0

    def close(self) -> None:
        self._sock.close()

    def call(self, method: str, **params: object) -> dict[str, object]:
        self._id += 1
        payload = json.dumps({"id": self._id, "method": method, "params": params}).encode()
        mask = os.urandom(4)
        n = len(payload)
        size = bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
        body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self._sock.sendall(b"\x81" + size + mask + body)
        while True:
            msg = json.loads(self._message())
            if msg.get("id") == self._id:
                assert "error" not in msg, msg
                result: dict[str, object] = msg["result"]
                return result

    def _exact(self, n: int) -> bytes:
        while len(self._buf) < n:
            chunk = self._sock.recv(1 << 20)
            assert chunk, "DevTools closed the connection"
            self._buf += chunk
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _message(self) -> bytes:
        data = b""
        while True:
            b0, b1 = self._exact(2)
            n = b1 & 0x7F
            if n == 126:
                (n,) = struct.unpack(">H", self._exact(2))
            elif n == 127:
                (n,) = struct.unpack(">Q", self._exact(8))
            data += self._exact(n)
            if b0 & 0x80:
                return data


def listening_ips(pid: int) -> dict[int, str]:
    """Port → bound address of every TCP listener of `pid` and its children."""
    import psutil

    procs = [psutil.Process(pid), *psutil.Process(pid).children(recursive=True)]
    return {
        c.laddr.port: c.laddr.ip
        for p in procs
        for c in p.net_connections(kind="tcp")
        if c.status == psutil.CONN_LISTEN
    }


def coolwarm_ends(png: bytes) -> tuple[int, int, int]:
    """Pixels near the map's blue and red ends and near the vehicle's yellow."""
    from PIL import Image

    rgb = np.asarray(Image.open(BytesIO(png)).convert("RGB")).astype(int)

    def near(color: tuple[int, int, int]) -> int:
        return int((np.abs(rgb - np.array(color)).max(axis=-1) < 40).sum())

    return near((59, 76, 192)), near((180, 4, 38)), near((255, 210, 0))


@pytest.mark.skipif(not CHROMIUM.exists(), reason="needs Debian's chromium at /usr/bin/chromium")
def test_web_viewer_renders_the_dashboard_in_chromium(tmp_path: Path) -> None:
    grpc, web, devtools = free_port(), free_port(), free_port()
    args = ["--web", "--port", str(grpc), "--web-port", str(web), "--behavior", BEHAVIOR]
    with system(args) as (session, bridge):
        ips = listening_ips(bridge.pid)
        assert ips.get(grpc) == "127.0.0.1" and ips.get(web) == "127.0.0.1", ips
        drive(session, 150)
        url = Outputs(web=True, port=grpc, web_port=web).web_url()
        browser = subprocess.Popen(
            [
                str(CHROMIUM),
                "--headless",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--use-gl=angle",
                "--window-size=1600,1000",
                "--hide-scrollbars",
                f"--user-data-dir={tmp_path / 'profile'}",
                "--no-first-run",
                "--remote-debugging-address=127.0.0.1",
                f"--remote-debugging-port={devtools}",
                url,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            page = wait_for_page(devtools, browser)
            cdp = Cdp(page)
            try:
                for_docs = os.environ.get("SONQLD_DOCS_SCREENSHOT") == "1"
                png, counts = screenshot_when_settled(cdp, for_docs)
            finally:
                cdp.close()
        finally:
            kill(browser)
        (tmp_path / "dashboard.png").write_bytes(png)
        blue, red, yellow = counts
        assert blue > 50 and red > 50, f"no state→action map on screen: {counts}"
        assert yellow > 50, f"no vehicle on screen: {counts}"
        if for_docs:
            DOCS_IMG.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(tmp_path / "dashboard.png", DOCS_IMG)
        stop(bridge, signal.SIGINT)
        with socket.socket() as s:  # the web viewer's server went with the bridge
            assert s.connect_ex(("127.0.0.1", web)) != 0


def screenshot_when_settled(cdp: Cdp, settle: bool) -> tuple[bytes, tuple[int, int, int]]:
    """Screenshot until the map and the vehicle show; with `settle` (the docs' picture), also
    until successive shots differ in under 0.5 % of pixels (the top bar's latency readout and
    the time bar keep ticking). A software rendered shot of this page takes ≈10 s on two
    cores, which sets the pace; waiting to settle ran to the 150 s deadline in CI."""
    from PIL import Image

    png, counts, previous = b"", (0, 0, 0), None
    deadline = time.monotonic() + 150.0
    while time.monotonic() < deadline:
        time.sleep(2.0)
        png = base64.b64decode(str(cdp.call("Page.captureScreenshot", format="png")["data"]))
        counts = coolwarm_ends(png)
        shot = np.asarray(Image.open(BytesIO(png)).convert("RGB"))
        settled = previous is not None and previous.shape == shot.shape
        steady = settled and (shot != previous).any(axis=-1).mean() < 0.005
        if min(counts) > 50 and (steady or not settle):
            break
        previous = shot
    return png, counts


def wait_for_page(port: int, browser: subprocess.Popen[bytes]) -> str:
    """The DevTools WebSocket URL of chromium's page, once it answers."""
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        assert browser.poll() is None, "chromium exited"
        with contextlib.suppress(OSError):
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2) as r:
                pages = [t for t in json.load(r) if t.get("type") == "page"]
            if pages:
                return str(pages[0]["webSocketDebuggerUrl"])
        time.sleep(0.3)
    pytest.fail("chromium's DevTools did not answer")


def test_rerun_servers_start_with_analytics_off() -> None:
    """What the bridge starts gets its environment: Rerun's own log says analytics are off."""
    from sonqld.dashboard.bridge import rerun_binary

    env = {**analytics_off_env({"PATH": os.environ.get("PATH", "")}), "RUST_LOG": "debug"}
    args = [rerun_binary(), "--bind", "127.0.0.1", "--port", str(free_port()), "--serve-grpc"]
    with pytest.raises(subprocess.TimeoutExpired) as server:
        subprocess.run(args, env=env, capture_output=True, timeout=3.0)
    assert b"Analytics disabled" in (server.value.stderr or b"")
