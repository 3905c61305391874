"""`sonqld router`: a Zenoh router as a service, for deployments over several machines.

A Zenoh session in router mode, from a json5 config file (deploy/zenoh/router*.json5) or, with
no file, on the given `--listen` endpoints (default: loopback port 7447, multicast scouting
off). Routers connected to each other (`connect/endpoints` in one of the files) join two
sites. Like the other services it tells systemd when it is ready, feeds the watchdog, and
stops on SIGTERM. It holds no state: restarting it loses nothing the advanced publishers'
caches still hold, and the processes reconnect by themselves.
"""

from __future__ import annotations

import json
import logging
import signal
import threading

import zenoh

from sonqld.bus import DEFAULT_LISTEN
from sonqld.sdnotify import notify, watchdog_interval

log = logging.getLogger("sonqld.router")


def router_config(config_file: str | None, listen: list[str] | None) -> zenoh.Config:
    """The file's config in router mode (`listen` endpoints override its own), or a
    loopback router with multicast scouting off."""
    if config_file:
        conf = zenoh.Config.from_file(config_file)
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        listen = listen or [DEFAULT_LISTEN]
    conf.insert_json5("mode", '"router"')
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    return conf


def serve(conf: zenoh.Config) -> int:
    """Route until SIGTERM or SIGINT."""
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda signum, frame: stop.set())
    session = zenoh.open(conf)
    try:
        zid = str(session.zid())
        log.info("router %s up", zid)
        notify(ready=True, status=f"routing as {zid}")
        ping = watchdog_interval()
        while not stop.wait(ping or 1.0):
            if ping is not None:
                notify(watchdog=True)
        notify(stopping=True)
    finally:
        session.close()
    log.info("router down")
    return 0
