"""Soak: an hour of simulated time at 20× with the learner killed -9 and restarted every few
simulated minutes while every subscribed key is fuzzed: schema-aware mutants of the
processes' own captured messages (tests/mutator.py) and the fixed hostile payloads of
tests/fuzzing.py (--payloads). Records each process's RSS over time. Prints the figures (and
--out JSON).

    .venv/bin/python bench/soak.py --wall 180 --kill-every 12
    .venv/bin/python bench/soak.py --wall 30 --payloads mutator --out soak.json
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import random
import sys
import tempfile
import time
from collections import Counter
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from fuzzing import payloads
from mutator import FAMILY, FORGED_VERSION, Capture, Mutator
from procs import STREAM, Rig, rss_kib, wait_for

from plant_sim.uris.config import UrisConfig
from plant_sim.uris.node import UrisPlant
from plant_sim.uris.pd import evaluate as evaluate_pd
from schemas import DecodeError, StreamTopic, Weights, decode, stream_key
from sonqld import admin, bus, episode
from sonqld.appconfig import AppConfig
from sonqld.control import check_weights
from sonqld.identity import source_of


def daemon_table(daemon: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Rig's keyword for a `[daemon]` override, none if empty."""
    return {"daemon": daemon} if daemon else {}


class RealWeights:
    """The newest weights the real learner published: not the hub's own (the fuzzer's)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.hub = str(session.zid())
        self.last: Weights | None = None
        key = stream_key(STREAM, StreamTopic.WEIGHTS)

        def on(sample: zenoh.Sample) -> None:
            if source_of(sample).split("/")[0] == self.hub:
                return
            with contextlib.suppress(DecodeError):
                self.last = decode(key, sample.payload.to_bytes(), Weights)

        self.sub = bus.latest_subscriber(session, key, on)

    def close(self) -> None:
        self.sub.undeclare()

    def score(self, cfg: AppConfig, seeds: int) -> dict[str, Any]:
        """The last weights acting greedily against the PD reference, on `seeds` target
        motions (seeds 0..N-1, 400 samples each): per seed and mean, % of PD."""
        if self.last is None:
            return {"error": "no weights from the learner"}
        behaviour = cfg.behaviour()
        layers = check_weights(self.last, cfg.sonql(behaviour, STREAM.dof))
        ratios = []
        for seed in range(seeds):
            greedy = episode.evaluate(cfg, UrisPlant(), seed, 400, {STREAM.dof: layers})
            pd = evaluate_pd(UrisConfig(), seed, 400)
            ratios.append(100 * greedy[STREAM.dof] / pd[STREAM.dof])
        return {
            "weights_version": self.last.version,
            "per_seed_percent_of_pd": [round(r, 1) for r in ratios],
            "mean_percent_of_pd": round(sum(ratios) / len(ratios), 1),
            "seeds_at_90_percent": sum(r >= 90 for r in ratios),
        }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--wall", type=float, default=180.0, help="wall seconds (180 = 1 h sim)")
    p.add_argument("--kill-every", type=float, default=12.0, help="wall s between learner kills")
    p.add_argument(
        "--fuzz-per-s",
        type=float,
        default=20.0,
        help="fuzz messages per wall s; 0: as fast as this process sends them",
    )
    p.add_argument("--eval-seeds", type=int, default=10, help="target motions the end scores (10)")
    p.add_argument(
        "--realtime",
        action="store_true",
        help="daemon and plant at SCHED_FIFO 20, as `sonqld demo` runs them (default: normal)",
    )
    p.add_argument(
        "--payloads",
        choices=("mutator", "legacy", "both"),
        default="both",
        help="mutants of captured messages, tests/fuzzing.py's fixed payloads, or both (both)",
    )
    p.add_argument("--per-key", type=int, default=400, help="distinct mutants per key (400)")
    p.add_argument("--seed", type=int, default=0, help="seed of the choices and mutants (0)")
    p.add_argument("--rss-every", type=float, default=5.0, help="wall s between RSS samples (5)")
    p.add_argument("--out", type=Path, help="write the figures here as JSON")
    args = p.parse_args()
    rng = random.Random(args.seed)
    with ExitStack() as stack, tempfile.TemporaryDirectory() as tmp:
        realtime = {"policy": "fifo", "priority": 20, "lock_memory": False}
        daemon = {"time_scale": 20.0, "realtime": realtime} if args.realtime else {}
        rig = Rig(stack, Path(tmp), learner={"checkpoint_period": 2.0}, **daemon_table(daemon))
        capture = Capture(rig.session)
        stack.callback(capture.close)
        seen = rig.seen
        learner = rig.start("learner")
        rig.start("daemon")
        frame_clock = ["--realtime-priority", "20", "--spin", "0.002"] if args.realtime else []
        rig.start("plant", "--seed", "7", *frame_clock)
        weights = RealWeights(rig.session)
        stack.callback(weights.close)
        time.sleep(1.0)
        rss: dict[str, list[int]] = {}
        for role, proc in rig.procs.items():
            rss[role] = [rss_kib(proc.pid)]
        # (kind, payload) per key: the fixed payloads and/or mutants of captured messages.
        fuzz: dict[str, list[tuple[tuple[str, ...], bytes]]] = {}
        if args.payloads in ("legacy", "both"):
            for key, items in payloads(rng).items():
                fuzz.setdefault(key, []).extend(((f"legacy:{k}",), b) for k, b in items)
        if args.payloads in ("mutator", "both"):
            wait_for(lambda: not capture.missing(), f"captures on {capture.missing()}", 60.0)
            capture.freeze()
            for key, mutants in Mutator(args.seed, capture.messages()).pool(args.per_key).items():
                fuzz.setdefault(key, []).extend(
                    (tuple(lb.kind for lb in m.labels), m.payload) for m in mutants
                )
        queriers = {
            key: rig.session.declare_querier(
                key,
                timeout=0.5,
                consolidation=admin.NO_CONSOLIDATION,
                allowed_destination=zenoh.Locality.REMOTE,
            )
            for key in fuzz
            if "/admin/" in key
        }
        stack.callback(lambda: [q.undeclare() for q in queriers.values()])
        tried = dict.fromkeys(fuzz, 0)
        tried_kinds: Counter[str] = Counter()
        keys = list(fuzz)
        kills, downtime, down_samples = 0, 0.0, 0
        rss_samples: list[dict[str, Any]] = []
        exits: list[dict[str, Any]] = []
        """Processes found not running at an RSS sample (not the learner this script killed)."""

        def sample_rss(t: float) -> None:
            row: dict[str, Any] = {"t": round(t, 1)}
            for role, proc in rig.procs.items():
                running = proc.poll() is None
                row[role] = rss_kib(proc.pid) if running else None
                if not running and not any(e["pid"] == proc.pid for e in exits):
                    exits.append(
                        {"t": round(t, 1), "role": role, "pid": proc.pid, "code": proc.returncode}
                    )
            rss_samples.append(row)

        t0 = time.monotonic()
        sample_rss(0.0)
        next_kill = t0 + args.kill_every
        next_rss = t0 + args.rss_every
        while time.monotonic() - t0 < args.wall:
            key = rng.choice(keys)
            kinds, payload = rng.choice(fuzz[key])
            sent = True
            if key in queriers:  # replies are not read: the handler is dropped at once
                queriers[key].get(payload=payload)
            elif kinds != ("legacy:huge_payload",) or rng.random() < 0.05:
                rig.session.put(key, payload, allowed_destination=zenoh.Locality.REMOTE)
            else:
                sent = False
            if sent:
                tried[key] += 1
                tried_kinds.update(f"{FAMILY.get(key, key)}:{k}" for k in kinds)
            if time.monotonic() >= next_kill:
                learner.kill()
                learner.wait(10)
                kills += 1
                down_at, n0 = time.monotonic(), len(seen.samples)
                learner = rig.start("learner")
                downtime += time.monotonic() - down_at
                down_samples += len(seen.samples) - n0
                next_kill = time.monotonic() + args.kill_every
            if time.monotonic() >= next_rss:
                sample_rss(time.monotonic() - t0)
                next_rss += args.rss_every
            if args.fuzz_per_s > 0:
                time.sleep(1.0 / args.fuzz_per_s)
        time.sleep(2.0)
        sample_rss(time.monotonic() - t0)
        for role, proc in rig.procs.items():
            rss[role].append(rss_kib(proc.pid) if proc.poll() is None else -1)
        crashed = [r for r, proc in rig.procs.items() if proc.poll() is not None]
        rig.procs["daemon"].terminate()  # no more samples: the count is final
        rig.procs["daemon"].wait(10)
        time.sleep(1.0)
        final_seq = seen.last("samples").seq

        def caught_up() -> bool:
            st = seen.last("stats")
            return st is not None and st.samples_received >= final_seq + 1 - first_seq

        first_seq = seen.samples[0][1].seq
        with contextlib.suppress(AssertionError):  # short of it: the figures say by how much
            wait_for(caught_up, "the learner to catch up", 20.0)
        with seen.lock:
            stats = seen.stats[-1][1]
            ticks = [t.tick for _, t in seen.telemetry]
            stale = sum(t.mode == "stale_sensor" for _, t in seen.telemetry)
            lateness = sorted(1e3 * t.lateness for _, t in seen.telemetry)
            forged = [
                t.weights_version for _, t in seen.telemetry if t.weights_version >= FORGED_VERSION
            ]
            sim = seen.readings[-1][1].stamp
            rejections = seen.telemetry[-1][1].rejections
        published = final_seq + 1
        gaps = sum(b - a - 1 for a, b in itertools.pairwise(ticks) if b != a + 1)
        figures = {
            "wall_s": round(time.monotonic() - t0, 1),
            "sim_minutes": round(sim / 60, 1),
            "payloads": args.payloads,
            "learner_kills": kills,
            "learner_downtime_s": round(downtime, 1),
            "samples_published": published,
            "samples_published_while_learner_down": down_samples,
            "first_seq_seen": first_seq,
            "samples_in_learner": stats.samples_received,
            "samples_lost": published - first_seq - stats.samples_received,
            "samples_missed_reported": stats.samples_missed,
            "zenoh_misses": None,
            "ticks": len(ticks),
            "ticks_missed": gaps,
            "stale_ticks": stale,
            "tick_lateness_ms": {
                "p50": round(lateness[len(lateness) // 2], 3),
                "p99": round(lateness[int(0.99 * (len(lateness) - 1))], 3),
                "max": round(lateness[-1], 3),
                "over_7_5": sum(x > 7.5 for x in lateness),
            },
            "forged_weights_used_ticks": len(forged),
            "forged_versions_used": sorted(set(forged))[:10],
            "rss_kib_start_end": rss,
            "rss_kib_samples": rss_samples,
            "fuzz_tried_per_key": {FAMILY.get(k, k): v for k, v in tried.items()},
            "fuzz_tried_per_kind": dict(sorted(tried_kinds.items())),
            "crashed": crashed,
            "exits_seen": exits,
            "daemon_rejections": rejections,
        }
        figures["greedy_vs_pd"] = weights.score(rig.cfg, args.eval_seeds)
        learners = [r for r in rig.admin("status") if r.status["role"] == "learner"]
        if learners:
            figures["zenoh_misses"] = learners[0].status["zenoh_misses"]
            figures["learner_rejections"] = learners[0].status["rejections"]
    print(json.dumps(figures, indent=2))
    if args.out:
        args.out.write_text(json.dumps(figures, indent=2))
    greedy = figures["greedy_vs_pd"]
    ok = not crashed and not exits and figures["samples_lost"] == 0 and not forged
    ok = ok and greedy.get("mean_percent_of_pd", 0) >= 90
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
