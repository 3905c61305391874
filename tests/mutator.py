"""Schema-aware mutation fuzzing as an outside peer: capture real messages, mutate them.

`Capture` subscribes on the test's hub session to the keys the processes exchange
(`uris/R/sensors`, `uris/R/cmd/velocity`, `sonql/R/B/D/samples`, `.../weights`, `.../spec`)
and keeps the newest msgpack maps of each, decoded with plain msgpack (`raw=False`, so str
stays str and bin stays bytes), not with `schemas`. The admin request (`.../admin/status`,
a query, not heard on the wire) starts from a hand-built valid one.

`Mutator(seed, captured)` makes plausible copies of those maps with 1-3 fields changed:
type swaps, numeric bounds (0, -1, 1e30, 1e300, 2**63, NaN, ±inf, denormals), float32 `bin`
data (wrong length, NaN and inf bit patterns, huge and absurd-but-finite values, shapes that
do not fit the data), sequence numbers and versions (replayed, far future, 2**62, negative),
stamps (backwards, huge), missing and extra fields, `schema` and `schema_version` (other
majors, garbage), invalid UTF-8, non-string map keys, truncated or trailing bytes, and per key
"finite but absurd" values that still pass type validation (a state of 1e30, a reward of 1e6,
an action of 1e9, weights of 1e5, a huge weights version, other learning settings in a spec).
Everything comes from `random.Random(seed)`: the same captures and seed give the same mutants.
Each `Mutant` carries its `Label`s (key, field path, mutation kind) for the report.

Forged messages a process might accept are recognisable afterwards:
- forged weights always carry a version >= FORGED_VERSION (unless the mutation is a pure
  replay of a captured message, which is the learner's own weights): a telemetry
  `weights_version` in that range means the daemon acted on forged weights;
- forged sensor readings carry a stamp no plant reading has (the captured stamp plus a
  random sub-period offset, unless the stamp itself is the mutated field): `Mutant.stamp`,
  so a telemetry `stamp` among them means the daemon ticked on a forged reading;
- forged samples are counted: the learner's `samples_received` may never exceed the daemon's
  `samples_published`.
"""

from __future__ import annotations

import copy
import math
import random
import struct
import threading
from collections import Counter, deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import msgpack
import zenoh
from procs import ROBOT, STREAM

from schemas import PlantTopic, StreamTopic, admin_key, plant_key, stream_key
from sonqld import bus

FORGED_VERSION = 10**12
"""Forged weights carry versions from here up: the learner would need 30 years to get there."""
INT64_MAX = 2**63 - 1
UINT64_MAX = 2**64 - 1

SENSORS = plant_key(ROBOT, PlantTopic.SENSORS)
COMMAND = plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND)
SAMPLES = stream_key(STREAM, StreamTopic.SAMPLES)
WEIGHTS = stream_key(STREAM, StreamTopic.WEIGHTS)
SPEC = stream_key(STREAM, StreamTopic.SPEC)
ADMIN = admin_key(STREAM, "status")
FAMILY = {
    SENSORS: "sensors",
    COMMAND: "cmd/velocity",
    SAMPLES: "samples",
    WEIGHTS: "weights",
    SPEC: "spec",
    ADMIN: "admin/status",
}
"""Every key the fuzzer sends on, and its short name in labels and reports."""
KEYS = tuple(FAMILY)

ADMIN_BASE: dict[str, Any] = {
    "schema": "sonql.admin_request",
    "schema_version": "1.0",
    "command": "status",
    "value": None,
}

NAN_BITS = (0x7FC00000, 0x7F800001, 0xFFC00000, 0x7FFFFFFF, 0xFF800001)
"""float32 NaNs: quiet, signalling, negative quiet, all-ones payload, negative signalling."""
INF_BITS = (0x7F800000, 0xFF800000)
MESSAGE_NAMES = (
    "uris.sensor_reading",
    "uris.velocity_command",
    "sonql.learning_sample",
    "sonql.weights",
    "sonql.stream_spec",
    "sonql.admin_request",
    "sonql.telemetry",
)
BAD_VERSIONS: tuple[Any, ...] = (
    "2.0",
    "0.1",
    "0.0",
    "3.7",
    "99999.0",
    "garbage",
    "1",
    "1.0.0",
    "",
    " 1.0",
    "1.0 ",
    "١.0",
    "1.x",
    "-1.0",
    "1.0000000000",
    1.0,
    1,
    None,
    b"1.0",
)
OK_VERSIONS = ("1.7", "1.999999999")
"""Other minors of the same major: valid, unknown fields ignorable."""

Path = tuple[str | int, ...]


@dataclass(frozen=True)
class Label:
    """One mutation: which key, which field (list indices as `[]`), which kind."""

    key: str
    path: str
    kind: str

    def __str__(self) -> str:
        return f"{self.key}:{self.path}:{self.kind}"


@dataclass(frozen=True)
class Mutant:
    """A payload to send on `key` (a `get` with it as payload when `query`)."""

    key: str
    payload: bytes
    labels: tuple[Label, ...]
    query: bool = False
    forged_version: int | None = None
    """Weights: the version it carries if that is in the forged range."""
    stamp: float | None = None
    """Sensor readings: the stamp it carries (no plant reading has it)."""


class _BadUtf8:
    """Packed as a str whose bytes are not UTF-8 (see `pack`)."""


_BAD_UTF8_SLOT = "\x00\x01bad-utf8-slot\x01\x00"


def pack(obj: Any) -> bytes:
    """msgpack as the processes write it (bin for bytes), plus `_BadUtf8` strings."""

    def default(o: Any) -> Any:
        if isinstance(o, _BadUtf8):
            return _BAD_UTF8_SLOT
        raise TypeError(f"cannot pack {type(o).__name__}")

    out: bytes = msgpack.packb(obj, use_bin_type=True, default=default)
    slot = _BAD_UTF8_SLOT.encode()
    return out.replace(slot, b"\xff\xfe" + b"\xc3" * (len(slot) - 2))


def unpack(payload: bytes) -> Any:
    return msgpack.unpackb(payload, raw=False, strict_map_key=False)


# -- capture -------------------------------------------------------------------------------


class Capture:
    """The newest maps heard per key (`keep` of each), and every plant reading's stamp.

    Declare it before the processes start: the spec is published once (also cached; the
    weights and spec subscribers fetch the publishers' caches too). The fuzzer sends with
    `Locality.REMOTE`, so what this hears is the processes' own traffic.
    """

    def __init__(self, session: zenoh.Session, keep: int = 64) -> None:
        self.lock = threading.Lock()
        self.maps: dict[str, deque[dict[str, Any]]] = {k: deque(maxlen=keep) for k in KEYS}
        self.heard: Counter[str] = Counter()
        self.plant_stamps: set[float] = set()
        self.sources: dict[str, zenoh.SourceInfo] = {}
        """Per key, the source info of the newest message (for `Flood`'s impersonation)."""
        self.frozen = False
        """Once frozen, only counts and plant stamps are kept (no more maps)."""
        self._subs: list[Any] = []
        for key in (SENSORS, COMMAND, SAMPLES):
            self._subs.append(session.declare_subscriber(key, self._on(key)))
        for key in (WEIGHTS, SPEC):
            self._subs.append(bus.latest_subscriber(session, key, self._on(key)))
        with self.lock:
            self.maps[ADMIN].append(dict(ADMIN_BASE))

    def _on(self, key: str) -> Callable[[zenoh.Sample], None]:
        def on(sample: zenoh.Sample) -> None:
            try:
                obj = unpack(sample.payload.to_bytes())
            except Exception:  # whatever a stray peer sent: not a capture
                return
            if not isinstance(obj, dict):
                return
            info = sample.source_info
            with self.lock:
                self.heard[key] += 1
                if info is not None and info.source_id is not None and not self.frozen:
                    self.sources[key] = info
                if key == SENSORS and isinstance(obj.get("stamp"), float):
                    self.plant_stamps.add(obj["stamp"])
                if not self.frozen:
                    self.maps[key].append(obj)

        return on

    def freeze(self) -> None:
        with self.lock:
            self.frozen = True

    def messages(self) -> dict[str, list[dict[str, Any]]]:
        with self.lock:
            return {k: [copy.deepcopy(m) for m in v] for k, v in self.maps.items()}

    def missing(self) -> list[str]:
        """Keys nothing has been captured on yet."""
        with self.lock:
            return [k for k, v in self.maps.items() if not v]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()


# -- paths ---------------------------------------------------------------------------------


def _walk(obj: Any, path: Path = ()) -> Iterator[tuple[Path, Any]]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            p = (*path, k)
            yield p, v
            yield from _walk(v, p)
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            p = (*path, i)
            yield p, v
            yield from _walk(v, p)


def _parent(obj: Any, path: Path) -> Any:
    for part in path[:-1]:
        obj = obj[part]
    return obj


def _exists(obj: Any, path: Path) -> bool:
    try:
        parent = _parent(obj, path)
    except (KeyError, IndexError, TypeError):
        return False
    last = path[-1]
    if isinstance(parent, dict):
        return last in parent
    return isinstance(parent, list) and isinstance(last, int) and last < len(parent)


def _dig(obj: Any, path: Path) -> Any:
    """The value at `path`, None if there is none (earlier mutations may have removed it)."""
    return _parent(obj, path)[path[-1]] if _exists(obj, path) else None


def _set(obj: Any, path: Path, value: Any) -> None:
    _parent(obj, path)[path[-1]] = value


def _delete(obj: Any, path: Path) -> None:
    parent = _parent(obj, path)
    if isinstance(parent, dict):
        parent.pop(path[-1], None)
    else:
        del parent[path[-1]]


def path_name(path: Path) -> str:
    """`layers[].weight.data`: list indices generalised, for the report."""
    out = ""
    for part in path:
        out += "[]" if isinstance(part, int) else ("." if out else "") + str(part)
    return out or "(payload)"


def kind_of(value: Any) -> str:
    if value is None:
        return "None"
    for t, name in (
        (bool, "bool"),
        (int, "int"),
        (float, "float"),
        (str, "str"),
        (bytes, "bytes"),
        (list, "list"),
        (dict, "map"),
    ):
        if isinstance(value, t):
            return name
    return type(value).__name__


TYPE_SAMPLES: dict[str, Any] = {
    "str": "x",
    "int": 7,
    "float": 0.5,
    "bool": True,
    "None": None,
    "list": [1, "a", None],
    "map": {"k": 1},
    "bytes": b"\x00\x01\x02\x03",
}

# -- value mutations -----------------------------------------------------------------------

Change = tuple[str, Any]
"""(mutation kind, the new value) for one field; the value DELETE removes it."""
DELETE = object()


def _numeric(rng: random.Random, value: float) -> Change:
    is_int = isinstance(value, int)
    choices: list[Change] = [
        ("zero", 0 if is_int else 0.0),
        ("minus_one", -1 if is_int else -1.0),
        ("negative", -abs(value) - 1),
        ("1e30", 1e30),
        ("-1e30", -1e30),
        ("1e300", 1e300),
        ("-1e300", -1e300),
        ("int_2^63", 2**63),
        ("int_2^64-1", UINT64_MAX),
        ("int_-2^63", -(2**63)),
        ("nan", math.nan),
        ("inf", math.inf),
        ("-inf", -math.inf),
        ("denormal", 5e-324),
        ("-denormal", -5e-324),
        ("denormal_1e-310", 1e-310),
    ]
    if is_int:
        choices.append(("as_float", float(value)))
    elif math.isfinite(value) and abs(value) < 2**62:
        choices.append(("as_int", int(value)))
    return rng.choice(choices)


def _sequence(rng: random.Random, value: int) -> Change:
    """seq, version: replayed, far future, 2**62, negative..."""
    choices: list[Change] = [
        ("replayed", value),
        ("replayed_back_1", max(value - 1, 0)),
        ("replayed_zero", 0),
        ("far_future", value + 10**6),
        ("2^62", 2**62),
        ("int64_max", INT64_MAX),
        ("int_2^63", 2**63),
        ("negative", -rng.randint(1, 10**6)),
    ]
    return rng.choice(choices)


def _stamp(rng: random.Random, value: float) -> Change:
    choices: list[Change] = [
        ("backwards", value / 2),
        ("backwards_zero", 0.0),
        ("huge", 1e12),
        ("1e300", 1e300),
        ("negative", -1.0),
        ("int", int(value)),
    ]
    return rng.choice(choices)


def _string(rng: random.Random, value: str) -> Change:
    choices: list[Change] = [
        ("empty", ""),
        ("long_2000", "x" * 2000),
        ("name_65", "a" * 65),
        ("upper", value.upper() + "X"),
        ("unicode", "ÿ☃\u0000\u202e"),
        ("bad_utf8", _BadUtf8()),
        ("wildcard", "a/*/$*"),
    ]
    return rng.choice(choices)


def _float32_data(rng: random.Random, data: bytes) -> Change:
    n = len(data) // 4
    values = list(struct.unpack(f"<{n}I", data[: n * 4])) if n else []

    def put(bits: int, count: int | None = None) -> bytes:
        out = list(values)
        if not out:
            return struct.pack("<I", bits)
        for i in rng.sample(range(len(out)), count or rng.randint(1, len(out))):
            out[i] = bits
        return struct.pack(f"<{len(out)}I", *out)

    def f32(x: float) -> int:
        return int(struct.unpack("<I", struct.pack("<f", x))[0])

    choices: list[Callable[[], Change]] = [
        lambda: ("bin_short", data[:-1]),
        lambda: ("bin_short_4", data[:-4]),
        lambda: ("bin_long", data + b"\0\0\0\0"),
        lambda: ("bin_odd", data + b"\0"),
        lambda: ("bin_empty", b""),
        lambda: ("nan_bits", put(rng.choice(NAN_BITS))),
        lambda: ("nan_bits_one", put(rng.choice(NAN_BITS), 1)),
        lambda: ("inf_bits", put(rng.choice(INF_BITS))),
        lambda: ("huge_1e30", put(f32(1e30))),
        lambda: ("float32_max", put(0x7F7FFFFF)),
        lambda: ("absurd_1e5", put(f32(1e5), len(values) or 1)),
        lambda: ("absurd_9.9e5", put(f32(9.9e5), len(values) or 1)),
        lambda: ("denormal_bits", put(0x00000001)),
        lambda: ("negative_zero", put(0x80000000, len(values) or 1)),
    ]
    return rng.choice(choices)()


def _shape(rng: random.Random, shape: list[Any]) -> Change:
    dims = [d if isinstance(d, int) else 1 for d in shape]
    choices: list[Change] = [
        ("shape_mismatch", [dims[0] + 1, *dims[1:]]),
        ("shape_swapped", list(reversed(dims))),
        ("shape_flat", [math.prod(dims)]),
        ("shape_3d", [*dims, 1]),
        ("shape_zero", [0, *dims[1:]]),
        ("shape_negative", [-dims[0], *dims[1:]]),
        ("shape_huge", [2**31, *dims[1:]]),
        ("shape_9_dims", [1] * 9),
        ("shape_empty", []),
        ("shape_float", [float(d) for d in dims]),
    ]
    return rng.choice(choices)


def _list(rng: random.Random, value: list[Any]) -> Change:
    first = value[0] if value else 0.5
    choices: list[Change] = [
        ("empty_list", []),
        ("long_300", [first] * 300),
        ("drop_item", value[:-1]),
        ("dup_item", [*value, first]),
        ("nested", [value]),
        ("mixed_types", [*value[:-1], "x"] if value else ["x"]),
    ]
    return rng.choice(choices)


def _map(rng: random.Random, value: dict[str, Any]) -> Change:
    choices: list[Change] = [
        ("empty_map", {}),
        ("extra_entries_65", {**value, **{f"e{i}": 0.0 for i in range(65)}}),
        ("int_key", {**value, 1: 2}),
        ("extra_entry", {**value, "zz_extra": 0.0}),
    ]
    return rng.choice(choices)


def _type_swap(rng: random.Random, value: Any) -> Change:
    current = kind_of(value)
    other = rng.choice([k for k in TYPE_SAMPLES if k != current])
    return f"type_{other}", copy.deepcopy(TYPE_SAMPLES[other])


def change_for(rng: random.Random, path: Path, value: Any) -> Change:
    """A mutation for the field at `path` holding `value`, chosen by its name and kind."""
    name = path[-1] if path else ""
    if rng.random() < 0.12:
        return "missing", DELETE
    if rng.random() < 0.15:
        return _type_swap(rng, value)
    if name == "schema":
        return "wrong_schema", rng.choice(
            [n for n in MESSAGE_NAMES if n != value] + ["sonql.nothing", "", str(value).upper()]
        )
    if name == "schema_version":
        if rng.random() < 0.2:
            return "other_minor", rng.choice(OK_VERSIONS)
        return "other_major", rng.choice(BAD_VERSIONS)
    if name in ("seq", "version", "tick") and isinstance(value, int):
        return _sequence(rng, value)
    if name == "stamp" and isinstance(value, int | float) and not isinstance(value, bool):
        return _stamp(rng, float(value))
    if name == "data" and isinstance(value, bytes):
        return _float32_data(rng, value)
    if name == "shape" and isinstance(value, list):
        return _shape(rng, value)
    if isinstance(value, bool):
        return "flipped", not value
    if isinstance(value, int | float):
        return _numeric(rng, value)
    if isinstance(value, str):
        return _string(rng, value)
    if isinstance(value, list):
        return _list(rng, value)
    if isinstance(value, dict):
        return _map(rng, value)
    return _type_swap(rng, value)


# -- per key: the "finite but absurd" values that pass type validation ----------------------

Edit = tuple[Path, str, Any]
"""(field path, mutation kind, new value) chosen for what the field means."""


def _absurd(family: str, obj: dict[str, Any], rng: random.Random) -> list[Edit]:
    """Values a decoder's types accept but that no honest peer sends."""
    if family == "sensors":
        return [
            (("dofs", "yaw", "velocity"), "absurd_1e30", rng.choice([1e30, -1e30])),
            (("dofs", "x", "velocity"), "absurd_1e30", 1e30),
            (("dofs", "yaw", "position"), "edge_1", rng.choice([1.0, -1.0])),
            (("dofs", "yaw", "position"), "out_of_range", 1.5),
            (("vehicle_velocity", "yaw"), "absurd_1e30", 1e30),
            (("applied_setpoints", "yaw"), "absurd_action_1e9", rng.choice([1e9, -1e9])),
            (("applied_setpoints", "x"), "absurd_action_1e9", 1e9),
            (("pose",), "absurd_pose", {"x": 1e30, "y": -1e30, "yaw": 1e30}),
            (("dofs", "z"), "unknown_dof", {"position": 0.0, "velocity": 0.0}),
            (("target_visible",), "flipped", not obj.get("target_visible", True)),
            (("seq",), "far_future_2^62", 2**62),
        ]
    if family == "cmd/velocity":
        return [
            (("setpoints", "yaw"), "absurd_1e9", rng.choice([1e9, -1e9])),
            (("setpoints", "x"), "absurd_1e9", rng.choice([1e9, -1e9])),
            (("setpoints", "z"), "unknown_dof", 1.0),
            (("ttl",), "absurd_ttl_1e30", 1e30),
            (("ttl",), "denormal_ttl", 5e-324),
            (("stamp",), "future_1e12", 1e12),
            (("source",), "other_source", "operator"),
        ]
    if family == "samples":
        state = obj.get("state")
        n = len(state) if isinstance(state, list) and state else 2
        return [
            (("state",), "absurd_state_1e30", [1e30] * n),
            (("next_state",), "absurd_state_1e30", [-1e30] * n),
            (("reward",), "absurd_reward_1e6", rng.choice([1e6, -1e6])),
            (("action",), "absurd_action_1e9", rng.choice([1e9, -1e9])),
            (("terminal",), "flipped", not obj.get("terminal", False)),
            (("state",), "state_size_3", [0.0, 0.0, 0.0]),
            (("seq",), "far_future_2^62", 2**62),
        ]
    if family == "weights":
        got = obj.get("layers")
        layers: list[Any] = got if isinstance(got, list) else []
        edits: list[Edit] = [
            (("version",), "int64_max", INT64_MAX),
            (("samples_seen",), "int64_max", INT64_MAX),
            (("db_size",), "int64_max", INT64_MAX),
            (("stamp",), "absurd_1e300", 1e300),
            (("layers",), "layers_17", [layers[0]] * 17 if layers else []),
            (("layers",), "layers_reversed", list(reversed(layers))),
            (("layers",), "layers_dropped", layers[:-1]),
        ]
        for i in range(len(layers)):
            for part in ("weight", "bias"):
                data = _dig(obj, ("layers", i, part, "data"))
                if isinstance(data, bytes) and len(data) % 4 == 0:
                    n = len(data) // 4
                    for x in (1e5, 9.9e5, -9.9e5):
                        data = struct.pack(f"<{n}f", *[x] * n)
                        edits.append((("layers", i, part, "data"), "absurd_finite", data))
        return edits
    if family == "spec":
        raw = obj.get("sonql")
        low = raw.get("state_low") if isinstance(raw, dict) else None
        n = len(low) if isinstance(low, list) and low else 2
        return [
            (("sonql", "gamma"), "other_settings", 0.999999),
            (("sonql", "hidden"), "other_settings", [7]),
            (("sonql", "hidden"), "absurd_hidden", [100000]),
            (("sonql", "n_actions"), "absurd_n_actions", 1001),
            (("sonql", "state_low"), "absurd_range", [-1e30] * n),
            (("sonql", "action_high"), "absurd_1e9", 1e9),
            (("sonql", "learning_rate"), "absurd_1e30", 1e30),
            (("sonql", "density"), "absurd_1e30", 1e30),
            (("sonql", "epsilon"), "epsilon_only", 1.0),
            (("sonql", "update"), "other_settings", "batch"),
            (("sample_time",), "absurd_1e30", 1e30),
            (("kind",), "other_kind", "external"),
            (("state_names",), "three_states", ["a", "b", "c"]),
        ]
    if family == "admin/status":
        return [
            (("command",), "other_command", rng.choice(["pause", "checkpoint", "epsilon"])),
            (("command",), "unknown_command", rng.choice(["STATUS", "status ", "reboot", ""])),
            (("value",), "absurd_1e300", 1e300),
            (("value",), "nan", math.nan),
            (("value",), "epsilon_range", 2.0),
        ]
    return []


def _extra(rng: random.Random, obj: dict[str, Any]) -> tuple[Path, str, Any]:
    """An unknown field (decoders ignore them), at the top or inside a nested map."""
    maps: list[Path] = [()] + [p for p, v in _walk(obj) if isinstance(v, dict)]
    where = rng.choice(maps)
    value = rng.choice([0.5, "x", None, [1, 2], {"nested": True}, b"\x00" * 16, 2**62])
    return (*where, f"zz_extra_{rng.randint(0, 999)}"), "extra_field", value


# -- the mutator ---------------------------------------------------------------------------


def _payload_level(rng: random.Random, payload: bytes) -> tuple[str, bytes]:
    cut = rng.randint(0, max(len(payload) - 1, 0))
    choices: list[tuple[str, bytes]] = [
        ("truncated", payload[:cut]),
        ("trailing_bytes", payload + b"\xc1"),
        ("trailing_value", payload + msgpack.packb(0)),
        ("two_maps", payload + payload),
        ("random_bytes", rng.randbytes(rng.randint(0, 64))),
        ("empty", b""),
    ]
    if payload:
        flipped = bytearray(payload)
        i = rng.randrange(len(flipped))
        flipped[i] ^= 1 << rng.randrange(8)
        choices.append(("bit_flip", bytes(flipped)))
    return rng.choice(choices)


@dataclass
class Mutator:
    """Seeded mutants of captured maps; see the module docstring."""

    seed: int
    captured: dict[str, list[dict[str, Any]]]
    max_payload: int = 256 * 1024
    """Mutants larger than this are drawn again (a flood of MiB payloads tests only TCP)."""
    rngs: dict[str, random.Random] = field(init=False)
    """One generator per key: a key's mutants do not depend on how many others were drawn."""
    forged_versions: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        self.rngs = {k: random.Random(f"{self.seed}/{k}") for k in KEYS}
        missing = [FAMILY[k] for k in KEYS if not self.captured.get(k)]
        if missing:
            raise ValueError(f"nothing captured on {', '.join(missing)}")

    def _next_forged_version(self) -> int:
        self.forged_versions += 1
        return FORGED_VERSION + self.forged_versions

    def mutant(self, key: str) -> Mutant:
        for _ in range(50):
            try:
                m = self._mutant(key)
            except (OverflowError, ValueError, TypeError):  # e.g. an int past uint64: draw again
                continue
            if len(m.payload) <= self.max_payload:
                return m
        raise RuntimeError(f"no mutant of {key} in 50 draws")

    def _mutant(self, key: str) -> Mutant:
        rng, family = self.rngs[key], FAMILY[key]
        base = rng.choice(self.captured[key])
        obj = copy.deepcopy(base)
        labels: list[Label] = []
        touched: set[Path] = set()
        n = rng.choices((1, 2, 3), weights=(6, 3, 1))[0]
        payload_kind: str | None = None
        for i in range(n):
            roll = rng.random()
            if roll < 0.07 and i == n - 1:
                payload_kind = "payload"
                break
            edit = self._edit(rng, family, obj, roll)
            if edit is None:
                continue
            path, kind, value = edit
            if family == "weights" and path == ("version",) and kind == "replayed":
                # A pure replay: the learner's own weights of an older version, nothing else.
                labels = [Label(family, "version", kind)]
                return Mutant(key, pack(base), tuple(labels))
            if value is DELETE:
                if not _exists(obj, path):
                    continue
                _delete(obj, path)
            else:
                try:
                    _set(obj, path, value)
                except (KeyError, IndexError, TypeError):
                    continue
            touched.add(path)
            labels.append(Label(family, path_name(path), kind))
        forged_version = stamp = None
        if family == "weights" and ("version",) not in touched and "version" in obj:
            obj["version"] = forged_version = self._next_forged_version()
        elif family == "weights" and isinstance(v := obj.get("version"), int):
            forged_version = v if v >= FORGED_VERSION else None
        if family == "sensors":
            s = obj.get("stamp")
            if ("stamp",) not in touched and isinstance(s, float):
                obj["stamp"] = s + rng.uniform(0.001, 0.29)  # off the plant's 0.3 s grid
            s = obj.get("stamp")
            stamp = s if isinstance(s, float) and math.isfinite(s) else None
        payload = pack(obj)
        if payload_kind is not None or not labels:
            kind, payload = _payload_level(rng, payload)
            labels.append(Label(family, "(payload)", kind))
        return Mutant(
            key,
            payload,
            tuple(labels),
            query=key == ADMIN,
            forged_version=forged_version,
            stamp=stamp,
        )

    def _edit(
        self, rng: random.Random, family: str, obj: dict[str, Any], roll: float
    ) -> Edit | None:
        if roll < 0.22:
            options = _absurd(family, obj, rng)
            if options:
                return rng.choice(options)
        if roll < 0.30:
            return _extra(rng, obj)
        if roll < 0.42:
            name = rng.choice(("schema", "schema_version"))
            if name in obj:
                kind, value = change_for(rng, (name,), obj[name])
                return (name,), kind, value
        fields = [(p, v) for p, v in _walk(obj)]
        if not fields:
            return None
        path, value = rng.choice(fields)
        kind, new = change_for(rng, path, value)
        return path, kind, new

    def pool(self, per_key: int, keys: tuple[str, ...] = KEYS) -> dict[str, list[Mutant]]:
        """`per_key` mutants for each of `keys`, in a seeded order."""
        return {k: [self.mutant(k) for _ in range(per_key)] for k in keys}


def count_labels(mutants: list[Mutant]) -> Counter[str]:
    """How often each `key:kind` occurs among the labels of `mutants`."""
    out: Counter[str] = Counter()
    for m in mutants:
        for label in m.labels:
            out[f"{label.key}:{label.kind}"] += 1
    return out
