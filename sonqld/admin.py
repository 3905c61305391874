"""Admin queryables (`sonql/{robot}/{behavior}/{dof}/admin/{command}`) and `sonqld status`.

Daemon and learner each declare one queryable over their streams' admin keys; this module
holds what they share: reading a query (the payload's `AdminRequest`, or for an empty payload
the command named by the key), finding which of a process's streams it addresses (a query may
use wildcards, e.g. `sonql/uris1/*/*/admin/status`), and the `status` command line tool.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterable

import zenoh

from schemas import (
    ADMIN_COMMANDS,
    AdminCommand,
    AdminReply,
    AdminRequest,
    DecodeError,
    StreamId,
    admin_key,
    alive_pattern,
    decode,
    encode,
)

QUERY_TIMEOUT_S = 2.0
SETTLE_S = 0.5
NO_CONSOLIDATION = zenoh.ConsolidationMode.NONE
"""For admin `get`s: daemon and learner answer on the same key, so keep every reply."""


def request(query: zenoh.Query) -> AdminRequest:
    """The query's request; DecodeError (reason and detail) if it is not a usable one."""
    key = str(query.key_expr)
    raw = query.payload.to_bytes() if query.payload is not None else b""
    if raw:
        return decode(key, raw, AdminRequest)
    last = key.rsplit("/", 1)[-1]
    for command in ADMIN_COMMANDS:
        if last == command:
            try:
                return AdminRequest(command=command)
            except ValueError as exc:
                raise DecodeError(key, "invalid", str(exc)) from None
    raise DecodeError(key, "invalid", "no payload and no command in the key")


def targets(
    query: zenoh.Query, streams: Iterable[StreamId], command: AdminCommand
) -> list[tuple[StreamId, str]]:
    """The (stream, concrete admin key) pairs among `streams` that `query` addresses."""
    asked = zenoh.KeyExpr(str(query.key_expr))
    out = []
    for sid in streams:
        key = admin_key(sid, command)
        if asked.intersects(zenoh.KeyExpr(key)):
            out.append((sid, key))
    return out


def reply(query: zenoh.Query, key: str, msg: AdminReply) -> None:
    query.reply(key, encode(msg))


def add_parser(commands: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = commands.add_parser("status", help="who is up, and each process's status reply")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="default the plant's")
    p.add_argument("--zenoh-config", help="a Zenoh json5 file (TLS, router); used as it is")
    p.add_argument("--robot", help="only this robot (default all)")
    p.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    p.add_argument("--timeout", type=float, default=QUERY_TIMEOUT_S, help="s per query (2)")


def status(args: argparse.Namespace) -> int:
    """List the liveliness tokens and every status reply; 1 if nobody answers."""
    from sonqld.bus import DEFAULT_LISTEN, zenoh_config

    connect = args.connect or ([] if args.zenoh_config else [DEFAULT_LISTEN])
    conf = zenoh_config(args.zenoh_config, ["tcp/127.0.0.1:0"], connect or None)
    robot = args.robot or "*"
    alive: list[str] = []
    replies: list[dict[str, object]] = []
    with zenoh.open(conf) as session:
        time.sleep(SETTLE_S)  # gossip: let the session reach the peers behind the first one
        pattern = f"sonql/{robot}/*/*/admin/status"
        for r in session.get(pattern, timeout=args.timeout, consolidation=NO_CONSOLIDATION):
            if r.ok is None:
                continue
            key = str(r.ok.key_expr)
            try:
                msg = decode(key, r.ok.payload.to_bytes(), AdminReply)
            except DecodeError as exc:
                replies.append({"key": key, "error": str(exc)})
                continue
            replies.append({"key": key, "ok": msg.ok, "message": msg.message, **msg.status})
        for r in session.liveliness().get(alive_pattern(args.robot), timeout=args.timeout):
            if r.ok is not None:
                alive.append(str(r.ok.key_expr))
    alive.sort()
    replies.sort(key=lambda r: (str(r["key"]), str(r.get("role"))))
    if args.json:
        print(json.dumps({"alive": alive, "replies": replies}, indent=2))
    else:
        print("alive:", ", ".join(alive) or "nobody")
        for row in replies:
            head = f"{row.pop('key')} [{row.pop('role', '?')}]"
            print(head, " ".join(f"{k}={v}" for k, v in row.items()))
    if not alive and not replies:
        print("sonqld status: no process answered", file=sys.stderr)
        return 1
    return 0
