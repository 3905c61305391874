"""Hostile payloads for every key a process subscribes to (the fuzz test and the soak).

Kinds: random bytes, msgpack of the wrong shape, NaN/inf in valid messages, huge arrays and
payloads, wrong schema versions, and valid messages with replayed or out-of-order sequence
numbers (or an absurd weights version). Nothing here may crash or stall a process. The stream
spec's mutations never decode to other learning settings (those would rightly restart the
stream): each is refused, or is the daemon's own spec less a field with a default.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from typing import Any

import msgpack
import numpy as np
from procs import ROBOT, STREAM

from schemas import (
    AdminRequest,
    LearningSample,
    PlantTopic,
    SensorReading,
    StreamSpec,
    StreamTopic,
    VelocityCommand,
    Weights,
    admin_key,
    encode,
    plant_key,
    stream_key,
)
from schemas.examples import examples
from schemas.messages import WireMessage
from sonqld.appconfig import CONFIG_DIR, load
from sonqld.daemon import stream_spec

BIG_VERSION = 2**62


def _example(cls: type[WireMessage]) -> WireMessage:
    return next(m for m in examples() if isinstance(m, cls))


def _body(msg: WireMessage) -> dict[str, Any]:
    return {"schema": msg.SCHEMA, "schema_version": msg.VERSION, **msg.model_dump()}


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _mutations(msg: WireMessage, rng: random.Random) -> Iterator[tuple[str, bytes]]:
    body = _body(msg)
    yield "random_bytes", rng.randbytes(rng.randint(0, 200))
    yield "huge_payload", rng.randbytes(5 * 1024 * 1024)
    yield "wrong_shape", _pack([1, 2, 3])
    yield "wrong_shape", _pack({**body, "schema": "sonql.nothing"})
    yield "wrong_version", _pack({**body, "schema_version": "2.0"})
    yield "wrong_version", _pack({**body, "schema_version": 1})
    for name, value in body.items():
        if isinstance(value, float):
            yield "nan_inf", _pack({**body, name: rng.choice([math.nan, math.inf, -math.inf])})
        if isinstance(value, list):
            yield "huge_array", _pack({**body, name: [0.5] * 100_000})
        if name not in ("schema", "schema_version"):
            yield "wrong_type", _pack({**body, name: "x" * 2000})
            yield "missing_field", _pack({k: v for k, v in body.items() if k != name})


def _weights(rng: random.Random) -> Iterator[tuple[str, bytes]]:
    ok = [
        (np.zeros((6, 3), np.float32), np.zeros(6, np.float32)),
        (np.zeros((1, 6), np.float32), np.zeros(1, np.float32)),
    ]
    w = Weights.from_arrays(ok, version=BIG_VERSION, stamp=0.0, samples_seen=0, db_size=0)
    yield from _mutations(w, rng)
    bad = [
        (np.zeros((7, 3), np.float32), np.zeros(7, np.float32)),
        (np.zeros((1, 7), np.float32), np.zeros(1, np.float32)),
    ]
    yield (
        "wrong_net",
        encode(Weights.from_arrays(bad, version=BIG_VERSION, stamp=0.0, samples_seen=0, db_size=0)),
    )
    huge = [(np.full((6, 3), 1e30, np.float32), np.zeros(6, np.float32)), ok[1]]
    yield (
        "huge_values",
        encode(
            Weights.from_arrays(huge, version=BIG_VERSION, stamp=0.0, samples_seen=0, db_size=0)
        ),
    )
    nan = _body(w)
    nan["layers"][0]["weight"]["data"] = np.full(18, np.nan, np.float32).tobytes()
    yield "nan_inf", _pack(nan)
    big = _body(w)
    big["layers"][0]["weight"] = {"dtype": "<f4", "shape": [4096, 3], "data": b"\0" * 4}
    yield "huge_array", _pack(big)


def _spec() -> StreamSpec:
    """The spec the daemon of `procs.Rig` publishes for `STREAM`."""
    cfg = load(CONFIG_DIR / "uris-yaw.toml")
    return stream_spec(cfg, cfg.behaviour(), STREAM.dof)


def payloads(rng: random.Random) -> dict[str, list[tuple[str, bytes]]]:
    """Per key: (kind, payload) pairs, one round of every kind."""
    reading = _example(SensorReading)
    command = _example(VelocityCommand)
    sample = _example(LearningSample)
    assert isinstance(reading, SensorReading) and isinstance(sample, LearningSample)
    assert isinstance(command, VelocityCommand)
    out = {
        plant_key(ROBOT, PlantTopic.SENSORS): list(_mutations(reading, rng)),
        plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND): list(_mutations(command, rng)),
        stream_key(STREAM, StreamTopic.SAMPLES): list(_mutations(sample, rng)),
        stream_key(STREAM, StreamTopic.WEIGHTS): list(_weights(rng)),
        stream_key(STREAM, StreamTopic.SPEC): list(_mutations(_spec(), rng)),
    }
    for seq in (0, 1, 0, 5, 3):  # replayed and out of order, from a foreign source
        out[plant_key(ROBOT, PlantTopic.SENSORS)].append(
            ("replayed_seq", encode(reading.model_copy(update={"seq": seq})))
        )
        out[stream_key(STREAM, StreamTopic.SAMPLES)].append(
            ("replayed_seq", encode(sample.model_copy(update={"seq": seq})))
        )
    out[plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND)].append(
        (
            "out_of_limits",
            encode(command.model_copy(update={"setpoints": {"x": 50.0, "yaw": -50.0}})),
        )
    )
    admin = [
        (k, p) for k, p in _mutations(AdminRequest(command="status"), rng) if k != "huge_payload"
    ]
    out[admin_key(STREAM, "status")] = admin
    return out
