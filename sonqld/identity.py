"""Whom a stream listens to: one peer at a time, by Zenoh identity, not by what it says.

A message's source is the Zenoh session that published it (the `zid` in its source info):
one process, a daemon, a learner or a plant. A publisher declared with zenoh's advanced
publisher and `publisher_detection` (sonqld's samples, specs, weights, sensors and commands)
holds a liveliness token `KEY/@adv/pub/ZID/...` for as long as it lives: `watch` feeds those
tokens to a `Follower`, which keeps one source per stream:
- a source holding a token is followed when nobody is, or when the followed one's tokens
  are all gone (a restarted learner, daemon or plant); any other source is refused
  (`foreign_source`) while the followed one lives;
- where `need_token` (samples, specs, weights), a source without a token is never heard.
  Data that outran its publisher's token is not lost: those subscribers ask the publisher's
  cache for history when its token arrives;
- elsewhere (readings: a tool's plain `put` has no token) a token-less source is heard while
  no publisher with a token is up, and replaced by another token-less one only after
  `silence` seconds without a message from it.

Thread-safe: Zenoh's threads call `up`, `gone` and `admit`.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

ADV_PUB = "/@adv/pub/"
TOKENS_TIMEOUT_S = 1.0
"""How long `watch` waits for the tokens there are (a few ms on a live bus)."""


def source_of(sample: zenoh.Sample) -> str:
    """The `zid` of the session that published `sample`; "" when Zenoh gives none."""
    info = sample.source_info
    sid = info.source_id if info is not None else None
    return str(sid.zid) if sid is not None else ""


def token_source(key: str) -> str | None:
    """The `zid` an advanced publisher's liveliness token names, or None."""
    _, sep, rest = key.partition(ADV_PUB)
    zid = rest.split("/")[0]
    return zid if sep and zid else None


class Follower:
    """One followed source (see the module docstring); times are monotonic seconds."""

    def __init__(
        self, *, need_token: bool, silence: float | None = None, followed: str | None = None
    ) -> None:
        self.need_token = need_token
        self.silence = silence
        """Seconds a token-less followed source must be silent before another replaces it."""
        self.followed = followed
        """The source listened to (None: the next one admitted is taken)."""
        self.switches = 0
        """Times a new source was taken after the first."""
        self._tokens: dict[str, set[str]] = {}
        """Live tokens' keys per source (a process may hold several: a stream's samples and
        spec). A set, not a count: a token there when `watch` starts can come twice (its
        query's reply and its subscriber's put), and a count would then outlive the token."""
        self._had_token = False
        self._heard = -float("inf")
        self._lock = threading.Lock()

    def up(self, source: str, token: str) -> None:
        """`source` holds the token `token` (its key); a repeat of one token changes nothing."""
        with self._lock:
            self._tokens.setdefault(source, set()).add(token)
            if source == self.followed:
                self._had_token = True

    def gone(self, source: str, token: str) -> None:
        """`token` of `source` is gone; the source lives while another of its tokens does."""
        with self._lock:
            tokens = self._tokens.get(source, set())
            tokens.discard(token)
            if not tokens:
                self._tokens.pop(source, None)

    def has_token(self, source: str) -> bool:
        """Whether `source` holds a live token (an identity, followed or not)."""
        with self._lock:
            return source in self._tokens

    def would_follow(self, source: str) -> bool:
        """Whether `source` would be followed if its token came now (a message that outran
        it is worth holding; see `Gate`)."""
        with self._lock:
            return bool(source) and (self.followed is None or self.followed not in self._tokens)

    def admit(self, source: str, now: float) -> tuple[bool, bool]:
        """(listen to this message, its source is newly followed)."""
        with self._lock:
            if source == self.followed:
                self._heard = now
                return True, False
            alive = source in self._tokens
            if not alive and (self.need_token or self._tokens):
                return False, False  # no identity, or someone with one is there
            if self.followed is not None:
                if self.followed in self._tokens:
                    return False, False
                quiet = self.silence is not None and now - self._heard >= self.silence
                if not (alive or self._had_token or quiet):
                    return False, False  # a token-less one, still talking
                self.switches += 1
            self.followed, self._heard, self._had_token = source, now, alive
            return True, True


HOLD_S = 5.0
"""Seconds a message that outran its publisher's token is held for it (`Gate`)."""
HOLD_MAX = 1024
"""Messages held per source at most; older ones are dropped first."""
HOLD_SOURCES = 64
"""Token-less sources held for at once; a message of one more is refused at once."""


Held = deque[tuple[float, Callable[[], None], Callable[[], None]]]
"""Messages waiting at a `Gate`, oldest first: (when it came, go on, refuse)."""


class Gate:
    """A `Follower` that holds what outran its publisher's token instead of refusing it.

    Tokens and data travel apart: the first messages of a new daemon or learner can come
    before its token, and an advanced subscriber does not deliver the same sample twice, so
    refusing them would lose them. They wait here (at most HOLD_S, HOLD_MAX per source) and go
    on, in order, when the token comes; what no token claims is refused in the end. A message
    the gate would refuse even with its token (another source is followed and lives) waits
    too, as its verdict only (not its payload): a standby peer restarted beside the followed
    one is then judged as the peer it is, not as a stranger. `expire` refuses what waited too
    long where no message comes to do it.
    """

    def __init__(self, follower: Follower) -> None:
        self.follower = follower
        self._held: dict[str, Held] = {}
        self._releasing: set[str] = set()
        """Sources whose token came and whose held messages `up` is handing on: until it is
        done, their newer messages queue behind them (Zenoh delivers on several threads)."""
        self._lock = threading.Lock()

    def offer(
        self,
        source: str,
        now: float,
        deliver: Callable[[bool], None],
        refuse: Callable[[], None],
    ) -> None:
        """`deliver(new_source)` now, later (the token came), or never (`refuse` instead)."""
        admitted, new = self.follower.admit(source, now)
        if admitted:
            if self._releasing:  # rare; set before the token that admits this source is known
                with self._lock:
                    behind = self._held.get(source) if source in self._releasing else None
                    if behind is not None:  # what outran the token goes first
                        _queue(behind, now, lambda: deliver(new), refuse)
                        return
            deliver(new)
            return
        if not self.follower.need_token or self.follower.has_token(source):
            refuse()
            return

        def offer_again() -> None:  # once its token is there (`up`)
            admitted, new = self.follower.admit(source, time.monotonic())
            if admitted:
                deliver(new)
            else:
                refuse()

        # where its token will not make it followed, only the verdict waits
        retry = offer_again if self.follower.would_follow(source) else refuse
        with self._lock:
            self._expire(now)
            came = self.follower.has_token(source)  # since the look above: `up` is done
            held = self._held.get(source)
            if not came and held is None and len(self._held) >= HOLD_SOURCES:
                refuse()
                return
            if not came or source in self._releasing:  # in turn, behind what came before
                if held is None:
                    held = self._held[source] = deque(maxlen=HOLD_MAX)
                _queue(held, now, retry, refuse)
                return
        retry()

    def up(self, source: str, token: str) -> None:
        """The token of `source` came: what it held goes on in order, before anything newer."""
        with self._lock:
            if source in self._held:
                self._releasing.add(source)
        self.follower.up(source, token)
        while True:
            with self._lock:
                held = self._held.get(source)
                if not held:
                    self._held.pop(source, None)
                    self._releasing.discard(source)
                    return
                _, retry, _ = held.popleft()
            retry()

    def gone(self, source: str, token: str) -> None:
        self.follower.gone(source, token)

    def expire(self, now: float) -> None:
        """Refuse what has waited more than HOLD_S for its token (a peer's periodic call)."""
        with self._lock:
            self._expire(now)

    def _expire(self, now: float) -> None:
        for source in list(self._held):
            if source in self._releasing:  # its token came: nothing of it is refused for age
                continue
            held = self._held[source]
            while held and now - held[0][0] > HOLD_S:
                held.popleft()[2]()
            if not held:
                del self._held[source]


def _queue(held: Held, now: float, go_on: Callable[[], None], refuse: Callable[[], None]) -> None:
    """Hold a message in turn; a full queue refuses its oldest first."""
    if len(held) == HOLD_MAX:
        held[0][2]()
    held.append((now, go_on, refuse))


TokenCallback = Callable[[str, str, str, bool], None]
"""`on_token(publisher's key, source, token's key, alive)`: what `watch` calls."""


def watch(session: zenoh.Session, key: str, on_token: TokenCallback) -> Any:
    """Follow the advanced publishers of `key` (a key expression, wildcards allowed):
    `on_token` for each one there now (asked before this returns, so that data subscribers
    declared after it know them) and each that appears or goes. Returns the subscriber.

    The query's replies and the subscriber's samples race: a token there now may come twice
    (`Follower` counts it once), and one that ends while the query runs may have its end
    heard before its reply, which must then not bring it back.
    """
    ended: set[str] = set()
    """Tokens whose end came while the query ran."""
    querying = True
    lock = threading.Lock()  # tokens come and go seldom: no hot path here

    def handle(sample: zenoh.Sample) -> None:
        token = str(sample.key_expr)
        source = token_source(token)
        if source is not None:
            alive = sample.kind == zenoh.SampleKind.PUT
            on_token(token.partition(ADV_PUB)[0], source, token, alive)

    def callback(sample: zenoh.Sample) -> None:
        with lock:
            if querying and sample.kind == zenoh.SampleKind.DELETE:
                ended.add(str(sample.key_expr))
            handle(sample)

    tokens = f"{key}{ADV_PUB}**"
    subscriber = session.liveliness().declare_subscriber(tokens, callback)
    for reply in session.liveliness().get(tokens, timeout=TOKENS_TIMEOUT_S):
        if reply.ok is not None:
            with lock:
                if str(reply.ok.key_expr) not in ended:
                    handle(reply.ok)
    with lock:
        querying = False
    return subscriber


def feed(follower: Follower | Gate) -> TokenCallback:
    """`watch`'s callback for the follower (or gate) of one key."""

    def on_token(key: str, source: str, token: str, alive: bool) -> None:
        (follower.up if alive else follower.gone)(source, token)

    return on_token
