"""How often `sonqld.identity.watch` hears one liveliness token twice, and whether its end
still reaches the `Follower` when it does.

`watch` declares a liveliness subscriber, then asks for the tokens there are. A token that
is there when it starts can come both as the query's reply and as the subscriber's put (the
session is still learning the bus's declarations). Counted per source, such a token outlived
its one delete: a killed learner looked alive forever and no standby was followed.

    .venv/bin/python bench/token_twice.py [--sessions 200]

Each round, on loopback: a peer declares a token (an advanced publisher's key), a fresh
session watches it, then the peer closes. Prints the rounds the token came twice and the
rounds it still counted as alive 0.5 s after its end, by the `Follower` and by a per-source
count (the bookkeeping before 2026-12-25).
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import zenoh

from sonqld.bus import zenoh_config
from sonqld.demo import free_port
from sonqld.identity import Follower, TokenCallback, feed, watch


def peer(endpoint: str, listen: bool = False) -> zenoh.Session:
    """A loopback peer that listens on `endpoint`, or connects to it."""
    return zenoh.open(
        zenoh_config(listen=[endpoint]) if listen else zenoh_config(connect=[endpoint])
    )


def counting(follower: Follower, count: Counter[str]) -> TokenCallback:
    """`watch`'s callback that feeds `follower` and counts each source's puts less deletes."""
    to_follower = feed(follower)

    def on_token(key: str, source: str, token: str, alive: bool) -> None:
        count[source] += 1 if alive else -1
        to_follower(key, source, token, alive)

    return on_token


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=200)
    args = parser.parse_args()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = peer(endpoint, listen=True)
    twice = alive_follower = alive_count = 0
    for _ in range(args.sessions):
        publisher = peer(endpoint)
        source = str(publisher.zid())
        token = publisher.liveliness().declare_token(f"bench/w/@adv/pub/{source}/1/_")
        time.sleep(0.1)
        watcher = peer(endpoint)
        follower = Follower(need_token=True)
        count: Counter[str] = Counter()
        subscriber = watch(watcher, "bench/w", counting(follower, count))
        time.sleep(0.1)
        twice += count[source] > 1
        token.undeclare()  # the end a killed peer's session gives, as one delete
        publisher.close()
        time.sleep(0.5)
        alive_follower += follower.has_token(source)
        alive_count += count[source] > 0
        subscriber.undeclare()
        watcher.close()
    hub.close()
    print(
        f"{args.sessions} sessions: the token came twice in {twice}; alive 0.5 s after its "
        f"end: by the Follower {alive_follower}, by a per-source count {alive_count}"
    )


if __name__ == "__main__":
    main()
