"""A tool that knows only zenoh, msgpack and the exported JSON Schema can speak the wire.

The project publishes real messages over a real zenoh session on loopback; a subprocess that
imports nothing of the project subscribes, validates every payload against schemas/json,
unpacks the float32 arrays by hand, watches liveliness and sends an admin query whose payload
it builds itself. Its findings come back as JSON lines and are compared with what was sent.
"""

import json
import math
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from schemas import (
    AdminReply,
    AdminRequest,
    DecodeError,
    GroundTruth,
    LearnerStats,
    LearningSample,
    PlantTopic,
    SensorReading,
    StreamId,
    StreamTopic,
    Telemetry,
    VelocityCommand,
    Weights,
    WireMessage,
    admin_key,
    admin_pattern,
    alive_key,
    decode,
    encode,
    plant_key,
    stream_key,
)
from schemas.examples import examples
from schemas.export import JSON_DIR
from sonqld.demo import free_port

ROBOT = "uris1"
STREAM = StreamId(ROBOT, "target_following", "yaw")
TIMEOUT_S = 15.0

OUTSIDE_TOOL = r"""
import json, struct, sys, threading
import jsonschema, msgpack, zenoh

port, schema_dir, expected, admin = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
validators = {}

def validate(obj):
    name, version = obj["schema"], obj["schema_version"]
    path = f"{schema_dir}/{name}.v{version.split('.')[0]}.json"
    if path not in validators:
        with open(path, encoding="utf-8") as f:
            schema = json.load(f)
        jsonschema.Draft202012Validator.check_schema(schema)
        validators[path] = jsonschema.Draft202012Validator(schema)
    validators[path].validate(obj)

def plain(node):
    # float32 arrays: {"shape": [...], "data": <bin>} -> {"shape": [...], "values": [...]}
    if isinstance(node, dict):
        if set(node) >= {"shape", "data"} and isinstance(node["data"], bytes):
            count = 1
            for dim in node["shape"]:
                count *= dim
            assert len(node["data"]) == 4 * count, "float32 bytes do not match shape"
            values = struct.unpack(f"<{count}f", node["data"])
            return {"shape": node["shape"], "values": list(values)}
        return {k: plain(v) for k, v in node.items()}
    if isinstance(node, list):
        return [plain(v) for v in node]
    assert not isinstance(node, bytes), "bin outside a float32 array"
    return node

def emit(**event):
    print(json.dumps(event), flush=True)

seen, lock, complete = {}, threading.Lock(), threading.Event()

def on_sample(sample):
    key = str(sample.key_expr)
    obj = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
    with lock:
        if key in seen:
            return
        try:
            validate(obj)
            seen[key] = {"schema": obj["schema"], "body": plain(obj)}
        except Exception as exc:
            seen[key] = {"error": repr(exc)}
        if len(seen) >= expected:
            complete.set()

alive = []
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
with zenoh.open(conf) as session:
    subs = [session.declare_subscriber(p, on_sample) for p in ("uris/**", "sonql/**")]
    watch = session.liveliness().declare_subscriber(
        "sonql/*/alive/*", lambda s: alive.append([str(s.key_expr), str(s.kind)]), history=True
    )
    emit(event="ready")
    if not complete.wait(10):
        print(f"timed out; saw only {sorted(seen)}", file=sys.stderr)
        sys.exit(3)
    with lock:
        for key, found in sorted(seen.items()):
            emit(event="message", key=key, **found)
    request = {"schema": "sonql.admin_request", "schema_version": "1.0", "command": "epsilon",
               "value": 0.05}
    validate(request)
    for reply in session.get(admin, payload=msgpack.packb(request), timeout=5.0):
        obj = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False)
        validate(obj)
        emit(event="reply", key=str(reply.ok.key_expr), body=plain(obj))
    emit(event="alive", tokens=alive)
    ours = ("schemas", "sonqld", "plant_sim")
    imported = sorted(m for m in sys.modules if m.split(".")[0] in ours)
    emit(event="done", project_modules=imported)
"""


def _keyed_examples() -> dict[str, WireMessage]:
    keys = {
        SensorReading: plant_key(ROBOT, PlantTopic.SENSORS),
        VelocityCommand: plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND),
        GroundTruth: plant_key(ROBOT, PlantTopic.GROUND_TRUTH),
        LearningSample: stream_key(STREAM, StreamTopic.SAMPLES),
        Weights: stream_key(STREAM, StreamTopic.WEIGHTS),
        Telemetry: stream_key(STREAM, StreamTopic.TELEMETRY),
        LearnerStats: stream_key(STREAM, StreamTopic.LEARNER_STATS),
    }
    return {keys[type(m)]: m for m in examples() if type(m) in keys}


def _expected(msg: WireMessage) -> dict[str, Any]:
    """What the outside tool should report: the fields, arrays as float lists, via numpy."""

    def plain(node: Any) -> Any:
        if isinstance(node, dict):
            if isinstance(node.get("data"), bytes):
                values = np.frombuffer(node["data"], dtype="<f4").tolist()
                return {"shape": node["shape"], "values": values}
            return {k: plain(v) for k, v in node.items()}
        if isinstance(node, list):
            return [plain(v) for v in node]
        return node

    body: dict[str, Any] = plain(msg.model_dump())
    return {"schema": msg.SCHEMA, "schema_version": msg.VERSION, **body}


def _session(port: int) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    return zenoh.open(conf)


def _lines(stream: Any, out: "queue.Queue[dict[str, Any]]") -> None:
    for line in stream:
        out.put(json.loads(line))


def test_outside_tool_decodes_everything_with_zenoh_msgpack_and_json_schema(
    tmp_path: Path,
) -> None:
    port = free_port()
    messages = _keyed_examples()
    admin = admin_key(STREAM, "epsilon")
    args = [str(port), str(JSON_DIR), str(len(messages)), admin]
    stderr_path = tmp_path / "tool.stderr"
    with stderr_path.open("w") as stderr:
        tool = subprocess.Popen(
            [sys.executable, "-I", "-c", OUTSIDE_TOOL, *args],
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=stderr,
            text=True,
        )
    events: queue.Queue[dict[str, Any]] = queue.Queue()
    threading.Thread(target=_lines, args=(tool.stdout, events), daemon=True).start()
    requests: list[AdminRequest | DecodeError] = []

    def serve(query: zenoh.Query) -> None:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = decode(str(query.key_expr), payload, AdminRequest)
        except DecodeError as exc:
            requests.append(exc)
            query.reply(query.key_expr, encode(AdminReply(ok=False, message=str(exc))))
            return
        requests.append(req)
        reply = AdminReply(ok=True, message="epsilon set", status={"epsilon": req.value})
        query.reply(query.key_expr, encode(reply))

    got: dict[str, dict[str, Any]] = {}
    try:
        try:
            assert events.get(timeout=TIMEOUT_S)["event"] == "ready"
        except queue.Empty:
            pytest.fail(f"outside tool never got ready: {stderr_path.read_text()}")
        with _session(port) as session:
            session.declare_queryable(admin_pattern(ROBOT, "target_following", "yaw"), serve)
            session.liveliness().declare_token(alive_key(ROBOT, "daemon"))
            deadline = time.monotonic() + TIMEOUT_S
            while "done" not in got and time.monotonic() < deadline:
                for key, msg in messages.items():
                    session.put(key, encode(msg))
                try:
                    while True:
                        event = events.get(timeout=0.05)
                        got[event.get("key", event["event"])] = event
                except queue.Empty:
                    pass
        assert tool.wait(timeout=TIMEOUT_S) == 0, stderr_path.read_text()
    finally:
        if tool.poll() is None:
            tool.kill()
            tool.wait(timeout=5)

    assert got["done"]["project_modules"] == []
    for key, msg in messages.items():
        assert "error" not in got[key], got[key]
        assert got[key]["schema"] == msg.SCHEMA
        assert got[key]["body"] == _expected(msg), key

    weights = messages[stream_key(STREAM, StreamTopic.WEIGHTS)]
    assert isinstance(weights, Weights)
    layers = got[stream_key(STREAM, StreamTopic.WEIGHTS)]["body"]["layers"]
    for layer, (w, b) in zip(layers, weights.to_arrays(), strict=True):
        assert layer["weight"]["shape"] == list(w.shape)
        assert layer["weight"]["values"] == w.ravel().tolist()
        assert layer["bias"]["values"] == b.tolist()

    assert requests == [AdminRequest(command="epsilon", value=0.05)]
    reply = got[admin]["body"]
    assert reply["ok"] is True and math.isclose(reply["status"]["epsilon"], 0.05)
    assert [alive_key(ROBOT, "daemon"), "SampleKind.PUT"] in got["alive"]["tokens"]


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.SCHEMA)
def test_expected_view_round_trips(msg: WireMessage) -> None:
    """Guard for the comparison above: the numpy view of a message is stable across the codec."""
    assert _expected(decode("k", encode(msg), type(msg))) == _expected(msg)
