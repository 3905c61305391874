"""Zenoh helpers shared by the daemon, the learner and the demo: sessions, publishers, stamps.

Defaults are loopback-only: a peer with multicast scouting off that listens on a free
loopback port and connects to the plant's default endpoint; gossip scouting (Zenoh's default)
then lets daemon and learner find each other through it. A `config_file` replaces all that.

Weights go through an advanced publisher with a one-sample cache and an advanced subscriber
with history, so a daemon started after the learner gets the latest weights at once; samples
go through an advanced publisher with a cache and miss detection, ready for recovery.
"""

from __future__ import annotations

import json
import struct
import time
from collections.abc import Callable
from typing import Any

import zenoh
import zenoh.ext

from sonqld.appconfig import ZenohConfig

SAMPLE_CACHE = 1024
"""Learning samples a daemon keeps for a learner that missed some (about 5 minutes)."""

_STAMP = struct.Struct("<q")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
"""Where the plant listens by default and the daemon and learner connect (loopback)."""


def zenoh_config(
    config_file: str | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
) -> zenoh.Config:
    """A Zenoh json5 file if given, else a loopback peer with multicast scouting off.

    `listen`/`connect` endpoints override the file's. Without a file the node listens on
    DEFAULT_LISTEN, or, when told only where to connect, on a free loopback port (never on
    every interface, Zenoh's own default).
    """
    if config_file:
        conf = zenoh.Config.from_file(config_file)
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
        listen = listen or ["tcp/127.0.0.1:0" if connect else DEFAULT_LISTEN]
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def session_config(zc: ZenohConfig) -> zenoh.Config:
    """The Zenoh config for `zc` (see the module docstring for the defaults)."""
    connect = list(zc.connect) or ([] if zc.config_file or zc.listen else [DEFAULT_LISTEN])
    return zenoh_config(zc.config_file, list(zc.listen) or None, connect or None)


def open_session(zc: ZenohConfig) -> zenoh.Session:
    return zenoh.open(session_config(zc))


def wall_stamp() -> bytes:
    """Now on the shared wall clock, as an attachment: the receiver measures transport delay."""
    return _STAMP.pack(time.time_ns())


def stamp_age(sample: zenoh.Sample) -> float | None:
    """Seconds since the sender's `wall_stamp`, or None if the sample carries none."""
    att = sample.attachment
    if att is None:
        return None
    raw = att.to_bytes()
    if len(raw) != _STAMP.size:
        return None
    return (time.time_ns() - _STAMP.unpack(raw)[0]) / 1e9


def latest_publisher(session: zenoh.Session, key: str) -> zenoh.ext.AdvancedPublisher:
    """A publisher whose last value late joiners get (weights).

    Miss detection makes it sequence its samples by number, so it needs no timestamping in
    the session's config.
    """
    return zenoh.ext.declare_advanced_publisher(
        session,
        key,
        cache=zenoh.ext.CacheConfig(max_samples=1),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(
            heartbeat=None, sporadic_heartbeat=None
        ),
        publisher_detection=True,
    )


def latest_subscriber(
    session: zenoh.Session, key: str, callback: Callable[[zenoh.Sample], Any]
) -> zenoh.ext.AdvancedSubscriber:
    """Subscribes `key` and fetches the publishers' cached last values, now and when they join."""
    return zenoh.ext.declare_advanced_subscriber(
        session,
        key,
        callback,
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=1),
    )


def detected_publisher(session: zenoh.Session, key: str) -> zenoh.ext.AdvancedPublisher:
    """A publisher that holds a liveliness token while it lives (`sonqld.identity`): its
    subscribers listen to it alone and know when it is gone (sensors, commands). Miss
    detection numbers its samples, which is what puts its entity id in their source info
    (without it Zenoh sends none, and the token names no entity)."""
    return zenoh.ext.declare_advanced_publisher(
        session,
        key,
        sample_miss_detection=zenoh.ext.MissDetectionConfig(
            heartbeat=None, sporadic_heartbeat=None
        ),
        publisher_detection=True,
    )


def stream_publisher(session: zenoh.Session, key: str) -> zenoh.ext.AdvancedPublisher:
    """A publisher of sequence-numbered samples, cached so that missed ones can be recovered."""
    return zenoh.ext.declare_advanced_publisher(
        session,
        key,
        cache=zenoh.ext.CacheConfig(max_samples=SAMPLE_CACHE),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=1.0, sporadic_heartbeat=None),
        publisher_detection=True,
    )
