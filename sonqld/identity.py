"""Whom a stream listens to: one publisher at a time, by Zenoh identity, not by what it says.

A message's source is its Zenoh entity (`zid/eid` from `sample.source_info`). A publisher
declared with zenoh's advanced publisher and `publisher_detection` (sonqld's samples, weights,
sensors, commands and specs) also holds a liveliness token `KEY/@adv/pub/ZID/EID/...` for as
long as it lives: `watch` feeds those tokens to a `Follower`. The follower takes the first
source it hears and keeps it; any other source is refused (`foreign_source`) while the one
followed is alive, and a new one is taken only once the followed publisher's token is gone
(a restarted learner, daemon or plant). A source without a token (a tool's plain `put`, or a
publisher whose token has not arrived yet: tokens and data may travel apart) is followed
while nobody else is; a publisher with a token replaces it, and where the caller allows it
(readings, never samples or weights) so does a token-less one after `silence` seconds
without a message from it.

Thread-safe: Zenoh's threads call `up`, `gone` and `admit`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import zenoh

ADV_PUB = "/@adv/pub/"
TOKENS_TIMEOUT_S = 1.0
"""How long `watch` waits for the tokens there are (a few ms on a live bus)."""


def source_of(sample: zenoh.Sample) -> str:
    """`zid/eid` of the entity that published `sample`; "" when Zenoh gives none."""
    info = sample.source_info
    sid = info.source_id if info is not None else None
    return f"{sid.zid}/{sid.eid}" if sid is not None else ""


def token_source(key: str) -> str | None:
    """The `zid/eid` an advanced publisher's liveliness token names, or None."""
    _, sep, rest = key.partition(ADV_PUB)
    parts = rest.split("/")
    return f"{parts[0]}/{parts[1]}" if sep and len(parts) >= 2 else None


class Follower:
    """One followed source (see the module docstring); times are monotonic seconds."""

    def __init__(
        self, *, need_token: bool, silence: float | None = None, followed: str | None = None
    ) -> None:
        self.need_token = need_token
        """Only a publisher holding a token may take over (samples, weights); else also a
        plain put (a tool's readings), once the followed one's token went or after `silence`."""
        self.silence = silence
        self.followed = followed
        """The source listened to (None: the next one heard is taken)."""
        self.switches = 0
        """Times a new source was taken after the first."""
        self._alive: set[str] = set()
        self._had_token = False
        self._heard = -float("inf")
        self._lock = threading.Lock()

    def up(self, source: str) -> None:
        with self._lock:
            self._alive.add(source)
            if source == self.followed:
                self._had_token = True

    def gone(self, source: str) -> None:
        with self._lock:
            self._alive.discard(source)

    def admit(self, source: str, now: float) -> tuple[bool, bool]:
        """(listen to this message, its source is newly followed)."""
        with self._lock:
            if source == self.followed:
                self._heard = now
                return True, False
            alive = source in self._alive
            if self.followed is not None:
                if self.followed in self._alive:
                    return False, False
                quiet = self.silence is not None and now - self._heard >= self.silence
                handover = alive or (not self.need_token and (self._had_token or quiet))
                if not handover:
                    return False, False
                self.switches += 1
            self.followed, self._heard, self._had_token = source, now, alive
            return True, True


def watch(session: zenoh.Session, key: str, on_token: Callable[[str, str, bool], None]) -> Any:
    """Follow the advanced publishers of `key` (a key expression, wildcards allowed):
    `on_token(publisher's key, source, alive)` for each one there now (asked before this
    returns, so that data subscribers declared after it know them) and each that appears or
    goes. Returns the subscriber."""

    def callback(sample: zenoh.Sample) -> None:
        token = str(sample.key_expr)
        source = token_source(token)
        if source is not None:
            on_token(token.partition(ADV_PUB)[0], source, sample.kind == zenoh.SampleKind.PUT)

    tokens = f"{key}{ADV_PUB}**"
    subscriber = session.liveliness().declare_subscriber(tokens, callback)
    for reply in session.liveliness().get(tokens, timeout=TOKENS_TIMEOUT_S):
        if reply.ok is not None:
            callback(reply.ok)
    return subscriber


def feed(follower: Follower) -> Callable[[str, str, bool], None]:
    """`watch`'s callback for the follower of one key."""

    def on_token(key: str, source: str, alive: bool) -> None:
        (follower.up if alive else follower.gone)(source)

    return on_token
