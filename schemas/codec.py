"""msgpack encode/decode with one failure mode: whatever arrives, decode raises DecodeError."""

import re
import threading
from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from schemas.errors import DecodeError, DecodeReason
from schemas.limits import MAX_PAYLOAD_BYTES
from schemas.messages import WireMessage

M = TypeVar("M", bound=WireMessage)

_VERSION_RE = re.compile(r"([0-9]{1,9})\.[0-9]{1,9}\Z")  # ASCII digits, as in the JSON Schema

# pydantic error types → our reason codes; anything else is "invalid".
_REASONS: dict[str, DecodeReason] = {
    "finite_number": "non_finite",
    "non_finite": "non_finite",
    "array_size": "array_size",
    "too_large": "too_large",
    "too_long": "too_large",
    "string_too_long": "too_large",
}
_PRIORITY: tuple[DecodeReason, ...] = ("too_large", "array_size", "non_finite")


_packers = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's Packer (``packb`` builds one per call; a Packer is not thread-safe)."""
    packer: msgpack.Packer | None = getattr(_packers, "packer", None)
    if packer is None:
        packer = _packers.packer = msgpack.Packer(use_bin_type=True)
    return packer


def encode(msg: WireMessage) -> bytes:
    """A msgpack map: ``schema``, ``schema_version``, then the message's fields.

    The fields are ``model_dump()``'s, from the model's serializer directly (the same call
    without its keyword handling), packed as ``msgpack.packb(..., use_bin_type=True)`` would:
    the same bytes for about half the time, a control tick encodes several messages.
    """
    fields = msg.__pydantic_serializer__.to_python(msg)
    body = {"schema": msg.SCHEMA, "schema_version": msg.VERSION, **fields}
    payload: bytes = _packer().pack(body)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"{msg.SCHEMA}: {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return payload


def decode(key: str, payload: bytes | bytearray | memoryview, model: type[M]) -> M:
    """Parse and validate a payload received on ``key`` as ``model``; DecodeError if not valid.

    Accepted: the same schema name, the same major version (any minor: unknown fields are
    ignored), every required field present with the right msgpack type, finite floats.
    """
    size = memoryview(payload).nbytes
    if size > MAX_PAYLOAD_BYTES:
        raise DecodeError(key, "too_large", f"{size} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:  # the unpacker raises many types; any of them means "not msgpack"
        raise DecodeError(key, "not_msgpack", str(exc) or type(exc).__name__) from None
    _check_envelope(key, obj, model)
    try:
        # model_validate(obj, strict=True, extra="ignore") without its wrapper
        msg: M = model.__pydantic_validator__.validate_python(obj, strict=True, extra="ignore")
        return msg
    except ValidationError as exc:
        raise DecodeError(key, *_describe(model, exc)) from None


def _check_envelope(key: str, obj: Any, model: type[WireMessage]) -> None:
    if not isinstance(obj, dict):
        raise DecodeError(key, "wrong_schema", f"expected a map, got msgpack {type(obj).__name__}")
    schema = obj.get("schema")
    if schema != model.SCHEMA:
        raise DecodeError(key, "wrong_schema", f"expected {model.SCHEMA!r}, got {schema!r:.80}")
    version = obj.get("schema_version")
    match = _VERSION_RE.match(version) if isinstance(version, str) else None
    if match is None:
        raise DecodeError(key, "version", f"schema_version {version!r:.40} is not MAJOR.MINOR")
    ours = model.VERSION.split(".")[0]
    if match.group(1) != ours:
        raise DecodeError(key, "version", f"{model.SCHEMA} {version} is not major {ours}")


def _describe(model: type[WireMessage], exc: ValidationError) -> tuple[DecodeReason, str]:
    errors = exc.errors(include_url=False, include_input=False)
    found: list[DecodeReason] = [_REASONS.get(e["type"], "invalid") for e in errors]
    reason: DecodeReason = next((r for r in _PRIORITY if r in found), "invalid")
    first = errors[found.index(reason)]
    where = ".".join(str(part) for part in first["loc"]) or "(message)"
    more = f" (+{len(errors) - 1} more)" if len(errors) > 1 else ""
    return reason, f"{model.SCHEMA}.{where}: {first['msg']}{more}"
