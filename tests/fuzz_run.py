"""One mutation-fuzz run against the real plant, learner and daemon, and its report.

Phases (`Plan`): start the three processes on a `procs.Rig` hub (deploy/config/uris-yaw.toml,
20× by default), wait for weights in use, capture real messages for `capture_s`
(`mutator.Capture`), draw `per_key` mutants per key (`mutator.Mutator`), flood them round-robin
on every key for `flood_s` (as fast as this process can put, or `rate` messages/s), then
`recovery_s` without fuzzing. Then each process's status, SIGTERM in turn, and the figures:
inputs per key and mutation kind, rejections per key and reason as each process reports them,
who is alive, ticks missed or late, forged weights used, forged readings ticked on, samples the
learner took against those the daemon published, whether the daemon takes up new weights and
the reward recovers after the flood, RSS over time. `bench/fuzz.py` and
`tests/test_fuzz_mutations.py` both run this; `requirements` holds the pass/fail checks.

Every wait is bounded, every child killed on teardown (procs.Rig); the fuzzer's puts and gets
carry `Locality.REMOTE`, so the hub's own subscribers hear only the processes.
"""

from __future__ import annotations

import ast
import itertools
import json
import math
import re
import signal
import statistics
import subprocess
import time
from collections import Counter
from collections.abc import Callable
from contextlib import ExitStack, suppress
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh
from mutator import (
    ADMIN,
    FAMILY,
    FORGED_VERSION,
    KEYS,
    SENSORS,
    WEIGHTS,
    Capture,
    Mutant,
    Mutator,
)
from procs import Rig, rss_kib, wait_for

from schemas import LearnerStats, Telemetry
from sonqld import admin

ROLES = ("plant", "learner", "daemon")
REWARD_TOLERANCE = 0.3
"""Recovered: the mean 20-tick reward after the flood (and `settle_s`) is at most this much
below its mean over the 10 s before the flood (the target's motion alone moves such means)."""


@dataclass
class Plan:
    flood_s: float = 30.0
    capture_s: float = 3.0
    recovery_s: float = 20.0
    rate: float | None = None
    """Messages/s over all keys; None: as fast as this process gets them out."""
    seed: int = 0
    per_key: int = 600
    time_scale: float = 20.0
    plant_seed: int = 5
    keys: tuple[str, ...] = KEYS
    rss_every_s: float = 1.0
    impersonate: bool = False
    """Put with the source info of the followed publisher of each key (copied from a captured
    message) instead of the hub's own: what a deliberate peer on an open bus can do
    (docs/operations.md, "What an open bus allows"); it gets past `sonqld.identity`."""
    settle_s: float = 2.0
    """Recovery: the weights version is measured from this long after the flood."""
    progress: Callable[[str], None] = field(default=lambda text: None)


def _stats(values: list[float]) -> dict[str, float | int]:
    if not values:
        return {"n": 0}
    s = sorted(values)
    return {
        "n": len(s),
        "p50": s[len(s) // 2],
        "p99": s[min(len(s) - 1, int(len(s) * 0.99))],
        "max": s[-1],
    }


def _mean(values: list[float]) -> float | None:
    return round(statistics.fmean(values), 4) if values else None


class Flood:
    """Round-robin puts (queries for admin) of a pool of mutants; what went out, per label."""

    def __init__(
        self,
        session: zenoh.Session,
        pool: dict[str, list[Mutant]],
        sources: dict[str, zenoh.SourceInfo] | None = None,
    ) -> None:
        self.session, self.pool = session, pool
        self.sources = sources or {}
        """Per key, the source info to put with (impersonation); none: the hub's own."""
        self.sent: dict[str, int] = dict.fromkeys(pool, 0)
        self.errors: Counter[str] = Counter()
        # A querier with the default (channel) handler, dropped at once: the replies are not
        # read, and a get with a Python callback costs 0.3 ms where this costs 4 µs.
        self.queriers = {
            k: session.declare_querier(
                k,
                timeout=1.0,
                consolidation=admin.NO_CONSOLIDATION,
                allowed_destination=zenoh.Locality.REMOTE,
            )
            for k, items in pool.items()
            if items and items[0].query
        }

    def close(self) -> None:
        for q in self.queriers.values():
            q.undeclare()

    def send(self, key: str) -> None:
        items = self.pool[key]
        m = items[self.sent[key] % len(items)]
        self.sent[key] += 1
        try:
            if m.query:
                self.queriers[key].get(payload=m.payload)
            else:
                src = self.sources.get(key)
                info = None
                if src is not None:  # sequence numbers past the copied one: zenoh-ext's
                    # advanced subscribers drop a source's repeated or older numbers
                    info = zenoh.SourceInfo(src.source_id, src.source_sn + self.sent[key])
                self.session.put(
                    key, m.payload, allowed_destination=zenoh.Locality.REMOTE, source_info=info
                )
        except zenoh.ZError as exc:
            self.errors[f"{FAMILY[key]}:{exc}"[:120]] += 1

    def run(self, seconds: float, rate: float | None, tick: Callable[[], None]) -> float:
        """Send for `seconds` (at most `rate` a second); `tick` about twice a second. Wall s."""
        keys = list(self.pool)
        t0 = time.monotonic()
        next_tick = t0 + 0.5
        for n, key in enumerate(itertools.cycle(keys)):
            if n % 32 == 0:
                now = time.monotonic()
                if now - t0 >= seconds:
                    break
                if now >= next_tick:
                    tick()
                    next_tick = now + 0.5
                if rate is not None and n > (now - t0) * rate:
                    time.sleep(min(0.05, (n - (now - t0) * rate) / rate))
            self.send(key)
        return time.monotonic() - t0

    def inputs(self) -> dict[str, Any]:
        """Sent per key, and per key and mutation kind (a mutant of 3 labels counts 3 times)."""
        per_kind: Counter[str] = Counter()
        for key, items in self.pool.items():
            cycles, rest = divmod(self.sent[key], len(items))
            for i, m in enumerate(items):
                times = cycles + (i < rest)
                for label in m.labels if times else ():
                    per_kind[f"{label.key}:{label.kind}"] += times
        return {
            "per_key": {FAMILY[k]: v for k, v in self.sent.items()},
            "total": sum(self.sent.values()),
            "per_kind": dict(sorted(per_kind.items())),
            "distinct_mutants": {FAMILY[k]: len(v) for k, v in self.pool.items()},
            "send_errors": dict(self.errors),
            "impersonated": {FAMILY[k]: str(v.source_id) for k, v in self.sources.items()},
        }


def _parse_summary(text: str) -> dict[str, int]:
    """`key:reason=n, ...` (sonqld.rejections.Rejections.summary) as a map."""
    out: dict[str, int] = {}
    for m in re.finditer(r"([^,=\s][^=]*?)=(\d+)(?:, |$|…)", str(text)):
        out[m.group(1)] = int(m.group(2))
    return out


def _last_dict(log: str, marker: str) -> dict[str, Any] | None:
    """The Python dict printed after `marker` on the last line that has it."""
    lines = [ln for ln in log.splitlines() if marker in ln]
    if not lines:
        return None
    tail = lines[-1].split(marker, 1)[1].strip()
    with suppress(ValueError, SyntaxError):
        value = ast.literal_eval(tail)
        if isinstance(value, dict):
            return value
    with suppress(ValueError):
        value = json.loads(tail)
        if isinstance(value, dict):
            return value
    return None


def _log_evidence(log: str, limit: int = 12) -> dict[str, Any]:
    lines = log.splitlines()
    bad = [ln[:300] for ln in lines if " ERROR " in ln or " CRITICAL " in ln]
    warn = [ln for ln in lines if " WARNING " in ln]
    tb = [i for i, ln in enumerate(lines) if ln.startswith("Traceback")]
    return {
        "errors": len(bad),
        "first_errors": bad[:limit],
        "warnings": len(warn),
        "tracebacks": ["\n".join(lines[i : i + 30])[-2500:] for i in tb[:2]],
    }


def _phase_ticks(tel: list[tuple[float, Telemetry]], t0: float, t1: float, period: float) -> Any:
    items = [t for a, t in tel if t0 <= a < t1]
    if not items:
        return {"telemetry": 0, "expected_ticks": round((t1 - t0) / period)}
    ticks = [t.tick for t in items]
    done = ticks[-1] - ticks[0] + 1
    gaps = sum(b - a - 1 for a, b in itertools.pairwise(ticks) if b > a + 1)
    backwards = sum(b <= a for a, b in itertools.pairwise(ticks))
    stale = sum(t.mode == "stale_sensor" for t in items)
    expected = (t1 - t0) / period
    lateness = [t.lateness * 1e3 for t in items]
    return {
        "wall_s": round(t1 - t0, 2),
        "expected_ticks": round(expected),
        "ticks": done,
        "stale_ticks": stale,
        "ticks_missed": max(0, round(expected - (done - stale))),
        "telemetry": len(items),
        "telemetry_gaps": gaps,
        "tick_not_increasing": backwards,
        "late_over_period": sum(x > period * 1e3 for x in lateness),
        "lateness_ms": {k: round(v, 2) for k, v in _stats(lateness).items()},
        "modes": dict(Counter(t.mode for t in items)),
        "avg_reward_20": _mean([t.avg_reward_20 for t in items if t.avg_reward_20 is not None]),
    }


def _status(rig: Rig) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    with suppress(Exception):  # a dead or jammed process answers nothing: the figures say so
        for r in rig.admin("status"):
            out[str(r.status.get("role"))] = dict(r.status)
    return out


def _rss(rig: Rig) -> dict[str, int | None]:
    out: dict[str, int | None] = {}
    for role, proc in rig.procs.items():
        try:
            out[role] = rss_kib(proc.pid) if proc.poll() is None else None
        except OSError:
            out[role] = None
    return out


def _stop(proc: subprocess.Popen[bytes], timeout: float = 10.0) -> dict[str, Any]:
    if proc.poll() is not None:
        return {"exit_code": proc.returncode, "was_running": False}
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout)
        return {"exit_code": proc.returncode, "was_running": True, "sigterm_hung": True}
    return {
        "exit_code": proc.returncode,
        "was_running": True,
        "stop_s": round(time.monotonic() - t0, 2),
    }


def run(tmp: Path, plan: Plan) -> dict[str, Any]:
    """Run `plan` with the processes' logs and checkpoints under `tmp`; the report."""
    say = plan.progress
    with ExitStack() as stack:
        rig = Rig(stack, tmp, time_scale=plan.time_scale)
        capture = Capture(rig.session)
        stack.callback(capture.close)
        seen = rig.seen
        period = rig.cfg.sample_time / plan.time_scale
        rig.start("learner")
        rig.start("daemon")
        rig.start("plant", "--seed", str(plan.plant_seed))
        # Learning for real first (the sequential update's numba kernels compile on the first
        # sweep, seconds on a fresh checkout): several versions of weights in use.
        wait_for(
            lambda: (t := seen.last("telemetry")) is not None and t.weights_version >= 5,
            "weights in use",
            60.0,
        )
        t_up = time.monotonic()
        rss: list[dict[str, Any]] = [{"t": 0.0, **_rss(rig)}]
        say("processes up; capturing")
        time.sleep(plan.capture_s)
        wait_for(lambda: not capture.missing(), f"captures on {capture.missing()}", 20.0)
        capture.freeze()
        captured = capture.messages()
        mutator = Mutator(plan.seed, captured)
        pool = mutator.pool(plan.per_key, plan.keys)
        forged_labels = {
            m.forged_version: [str(lb) for lb in m.labels]
            for m in pool.get(WEIGHTS, [])
            if m.forged_version is not None
        }
        forged_stamps = {m.stamp for m in pool.get(SENSORS, []) if m.stamp is not None}
        died: dict[str, float] = {}

        def check() -> None:
            now = time.monotonic()
            for role, proc in rig.procs.items():
                if proc.poll() is not None and role not in died:
                    died[role] = round(now - t_up, 2)
            if not rss or now - t_up - rss[-1]["t"] >= plan.rss_every_s:
                rss.append({"t": round(now - t_up, 2), **_rss(rig)})

        rss_start = _rss(rig)
        say(f"flooding {len(pool)} keys for {plan.flood_s:g} s")
        with capture.lock:
            sources = dict(capture.sources) if plan.impersonate else {}
        flood = Flood(rig.session, pool, sources)
        stack.callback(flood.close)
        t_flood0 = time.monotonic()
        flood_wall = flood.run(plan.flood_s, plan.rate, check)
        t_flood1 = time.monotonic()
        say(f"{sum(flood.sent.values())} sent; recovering for {plan.recovery_s:g} s")
        while time.monotonic() - t_flood1 < plan.recovery_s:
            check()
            time.sleep(0.1)
        t_end = time.monotonic()
        check()
        rss_end = _rss(rig)
        running = {role: proc.poll() is None for role, proc in rig.procs.items()}
        status = _status(rig)
        now = time.monotonic()
        with seen.lock:
            tel = list(seen.telemetry)
            stats: list[tuple[float, LearnerStats]] = list(seen.stats)
            samples_heard = len(seen.samples)
            last_heard = {
                "daemon": seen.telemetry[-1][0] if seen.telemetry else -math.inf,
                "learner": seen.stats[-1][0] if seen.stats else -math.inf,
                "plant": seen.readings[-1][0] if seen.readings else -math.inf,
            }
        # Running is not enough: a process whose main loop died can hold on (Zenoh's threads).
        quiet = {"daemon": 1.0, "learner": 3.0, "plant": 1.0}
        alive = {
            role: {
                "running": running.get(role, False),
                "heard_from_s_ago": round(now - last_heard[role], 2),
                "answers_status": role == "plant" or role in status,
                "responsive": running.get(role, False)
                and now - last_heard[role] <= quiet[role]
                and (role == "plant" or role in status),
            }
            for role in ROLES
        }
        say("stopping")
        exits = {role: _stop(rig.procs[role]) for role in ("daemon", "learner", "plant")}
        logs = {role: rig.log(role) for role in ROLES}
    return _report(
        plan=plan,
        flood=flood,
        flood_wall=flood_wall,
        period=period,
        times=(t_up, t_flood0, t_flood1, t_end),
        tel=tel,
        stats=stats,
        status=status,
        alive=alive,
        died=died,
        exits=exits,
        logs=logs,
        rss={"start": rss_start, "end": rss_end, "samples": rss},
        forged_labels=forged_labels,
        forged_stamps=forged_stamps,
        plant_stamps=capture.plant_stamps,
        samples_heard=samples_heard,
    )


def _report(
    *,
    plan: Plan,
    flood: Flood,
    flood_wall: float,
    period: float,
    times: tuple[float, float, float, float],
    tel: list[tuple[float, Telemetry]],
    stats: list[tuple[float, LearnerStats]],
    status: dict[str, dict[str, Any]],
    alive: dict[str, dict[str, Any]],
    died: dict[str, float],
    exits: dict[str, dict[str, Any]],
    logs: dict[str, str],
    rss: dict[str, Any],
    forged_labels: dict[int, list[str]],
    forged_stamps: set[float],
    plant_stamps: set[float],
    samples_heard: int,
) -> dict[str, Any]:
    t_up, t_flood0, t_flood1, t_end = times
    inputs = flood.inputs()
    inputs["wall_s"] = round(flood_wall, 2)
    inputs["rate_msgs_per_s"] = round(inputs["total"] / flood_wall) if flood_wall > 0 else 0
    inputs["rate_cap"] = plan.rate

    # -- weights: forged ones used, the daemon's and the learner's versions after the flood
    forged = [(a, t.weights_version) for a, t in tel if t.weights_version >= FORGED_VERSION]
    versions_used = sorted({v for _, v in forged})
    real = [(a, t.weights_version) for a, t in tel if t.weights_version < FORGED_VERSION]
    at_flood_end = max((v for a, v in real if a <= t_flood1), default=0)
    after = [v for a, v in real if a >= t_flood1 + plan.settle_s]
    final = tel[-1][1].weights_version if tel else 0
    learner_versions = [(a, s.weights_version) for a, s in stats]
    learner_at_flood_end = max((v for a, v in learner_versions if a <= t_flood1), default=0)
    learner_final = learner_versions[-1][1] if learner_versions else 0
    weights = {
        "forged_weights_used_ticks": len(forged),
        "forged_versions_used": versions_used[:20],
        "forged_versions_used_labels": {
            str(v): forged_labels.get(v, ["?"]) for v in versions_used[:10]
        },
        "first_forged_use_s": round(forged[0][0] - t_up, 2) if forged else None,
        "daemon_version_at_flood_end": at_flood_end,
        "daemon_version_max_after_flood": max(after, default=None),
        "daemon_version_final": final,
        "learner_version_at_flood_end": learner_at_flood_end,
        "learner_version_final": learner_final,
    }

    # -- readings and samples
    used_stamps = [
        t.stamp for _, t in tel if t.stamp in forged_stamps and t.stamp not in plant_stamps
    ]
    daemon = status.get("daemon", {})
    learner = status.get("learner", {})
    published = daemon.get("samples_published")
    received = learner.get("samples_received")
    received_from = "learner admin status"
    if received is None and stats:  # no answer: the last stats it published say as much
        received, received_from = stats[-1][1].samples_received, "last learner stats"
    plant_max = max(plant_stamps, default=0.0)
    learner_stamp = max((s.stamp for _, s in stats), default=0.0)
    samples = {
        "daemon_samples_published": published,
        "learner_samples_received": received,
        "learner_samples_received_from": received_from,
        "learner_samples_missed": learner.get("samples_missed"),
        "samples_heard_by_hub": samples_heard,
        "foreign_samples_learnt": (
            max(0, received - published)
            if isinstance(received, int) and isinstance(published, int)
            else None
        ),
        "learner_newest_sample_stamp": learner_stamp,
        "plant_newest_stamp": plant_max,
        "forged_readings_ticked_on": len(used_stamps),
        "distinct_forged_readings_ticked_on": len(set(used_stamps)),
    }

    # -- ticks and reward per phase
    warm0 = max(t_up, t_flood0 - 10.0)
    ticks = {
        "before_flood": _phase_ticks(tel, warm0, t_flood0, period),
        "flood": _phase_ticks(tel, t_flood0, t_flood1, period),
        "recovery": _phase_ticks(tel, t_flood1, t_end, period),
        "recovery_second_half": _phase_ticks(tel, (t_flood1 + t_end) / 2, t_end, period),
    }
    whole = [t.tick for _, t in tel]
    ticks["telemetry_gaps_whole_run"] = sum(
        b - a - 1 for a, b in itertools.pairwise(whole) if b > a + 1
    )
    ticks["recovery_after_settle"] = _phase_ticks(tel, t_flood1 + plan.settle_s, t_end, period)
    before_r = ticks["before_flood"].get("avg_reward_20")
    after_r = ticks["recovery_after_settle"].get("avg_reward_20")
    reward = {
        "before_flood": before_r,
        "flood": ticks["flood"].get("avg_reward_20"),
        "recovery_after_settle": after_r,
        "recovery_second_half": ticks["recovery_second_half"].get("avg_reward_20"),
        "tolerance": REWARD_TOLERANCE,
        "recovered": (
            before_r is not None and after_r is not None and after_r >= before_r - REWARD_TOLERANCE
        ),
    }

    # -- rejections, as each process reports them
    plant_final = _last_dict(logs["plant"], "rejected: ")
    rejections = {
        "daemon_telemetry": dict(sorted(tel[-1][1].rejections.items())) if tel else {},
        "learner_status": _parse_summary(str(learner.get("rejections", ""))),
        "learner_at_exit": _last_dict(logs["learner"], "rejected samples: "),
        "plant_at_exit": plant_final,
        "plant_log_lines": len(re.findall(r"rejected uris/", logs["plant"])),
    }
    daemon_down = _last_dict(logs["daemon"], "daemon down: ")

    processes = {
        role: {
            **alive.get(role, {}),
            "died_at_s": died.get(role),
            **exits.get(role, {}),
            "rss_kib_start": rss["start"].get(role),
            "rss_kib_end": rss["end"].get(role),
            "log": _log_evidence(logs[role]),
        }
        for role in ROLES
    }
    requirements = {
        "all_alive": all(alive.get(r, {}).get("responsive") for r in ROLES) and not died,
        "forged_weights_used_is_0": len(forged) == 0,
        "learner_received_le_daemon_published": (
            isinstance(received, int) and isinstance(published, int) and received <= published
        ),
        "daemon_weights_version_rises_after_flood": (
            final < FORGED_VERSION and final > at_flood_end and bool(after)
        ),
        "learner_weights_version_rises_after_flood": learner_final > learner_at_flood_end,
        "reward_recovered": reward["recovered"],
    }
    return {
        "plan": {
            "flood_s": plan.flood_s,
            "capture_s": plan.capture_s,
            "recovery_s": plan.recovery_s,
            "rate": plan.rate,
            "seed": plan.seed,
            "per_key": plan.per_key,
            "time_scale": plan.time_scale,
            "impersonate": plan.impersonate,
            "keys": [FAMILY[k] for k in plan.keys],
            "admin_key": ADMIN,
        },
        "requirements": requirements,
        "inputs": inputs,
        "rejections": rejections,
        "processes": processes,
        "ticks": ticks,
        "weights": weights,
        "samples": samples,
        "reward": reward,
        "daemon_status": daemon,
        "learner_status": learner,
        "daemon_metrics_at_exit": daemon_down,
        "timeline": _timeline(tel, stats, t_up, t_end),
        "phases_s": {
            "flood_start": round(t_flood0 - t_up, 2),
            "flood_end": round(t_flood1 - t_up, 2),
            "end": round(t_end - t_up, 2),
        },
        "rss_kib_samples": rss["samples"],
    }


def _timeline(
    tel: list[tuple[float, Telemetry]],
    stats: list[tuple[float, LearnerStats]],
    t_up: float,
    t_end: float,
    step: float = 1.0,
) -> list[dict[str, Any]]:
    """Per `step` wall s from the processes being up: ticks, stale ticks, mean 20-tick
    reward, the daemon's weights version in use and the learner's last published."""
    out = []
    t = t_up
    while t < t_end:
        items = [x for a, x in tel if t <= a < t + step]
        st = [x for a, x in stats if a < t + step]
        rewards = [x.avg_reward_20 for x in items if x.avg_reward_20 is not None]
        out.append(
            {
                "t": round(t - t_up, 1),
                "ticks": len(items),
                "stale": sum(x.mode == "stale_sensor" for x in items),
                "reward": _mean(rewards),
                "daemon_version": items[-1].weights_version if items else None,
                "learner_version": st[-1].weights_version if st else None,
            }
        )
        t += step
    return out


def summary(report: dict[str, Any]) -> str:
    """A few lines for people: the requirements and the headline figures."""
    inp, w, s, t = report["inputs"], report["weights"], report["samples"], report["ticks"]
    lines = [
        f"inputs: {inp['total']} in {inp['wall_s']} s = {inp['rate_msgs_per_s']} msgs/s "
        f"{inp['per_key']}",
        "alive: "
        + ", ".join(
            f"{r}={'up' if p['responsive'] else 'DOWN' if not p['running'] else 'STUCK'} "
            f"(exit {p.get('exit_code')})"
            for r, p in report["processes"].items()
        ),
        f"ticks: flood {t['flood'].get('ticks_missed')} missed of "
        f"{t['flood'].get('expected_ticks')}, stale {t['flood'].get('stale_ticks')}; recovery "
        f"{t['recovery'].get('ticks_missed')} missed, stale {t['recovery'].get('stale_ticks')}",
        f"forged weights used: {w['forged_weights_used_ticks']} ticks "
        f"(versions {w['forged_versions_used'][:3]})",
        f"daemon weights version: flood end {w['daemon_version_at_flood_end']}, final "
        f"{w['daemon_version_final']}; learner {w['learner_version_at_flood_end']} -> "
        f"{w['learner_version_final']}",
        f"samples: learner received {s['learner_samples_received']}, daemon published "
        f"{s['daemon_samples_published']}; forged readings ticked on "
        f"{s['forged_readings_ticked_on']}",
        f"reward (avg 20): before {report['reward']['before_flood']}, flood "
        f"{report['reward']['flood']}, recovery {report['reward']['recovery_after_settle']}",
        "requirements: "
        + ", ".join(f"{k}={'ok' if v else 'FAIL'}" for k, v in report["requirements"].items()),
    ]
    return "\n".join(lines)
