"""Fuzz every key the processes subscribe to, with the processes running for real.

Daemon, learner and plant run at 20× on loopback; the hub sends every kind of bad payload
(tests/fuzzing.py) on each key while the loop runs. The hub is nobody the processes follow
(`sonqld.identity`): its messages are refused before they are decoded, and counted as
`foreign_source`. Nothing may crash or stall, each rejection must be counted per key and
reason and visible (daemon telemetry, learner status, plant log), bad weights must never
reach the control loop, and commands stay within the limits. What the followed peers
themselves send wrong: tests/test_fuzz_insiders.py.
"""

from __future__ import annotations

import random
import time
from contextlib import ExitStack
from pathlib import Path

import zenoh
from fuzzing import BIG_VERSION, payloads
from procs import ROBOT, Rig, wait_for

from schemas import DECODE_REASONS, PlantTopic, plant_key
from sonqld import admin
from sonqld.identity import HOLD_S


def test_fuzzing_every_subscribed_key_crashes_nothing_and_is_counted(
    tmp_path: Path, stack: ExitStack
) -> None:
    rig = Rig(stack, tmp_path)
    seen = rig.seen
    rig.start("learner")
    rig.start("daemon")
    rig.start("plant", "--seed", "5")
    wait_for(lambda: (t := seen.last("telemetry")) is not None and t.weights_version > 0, "weights")
    rng = random.Random(0)
    tried = 0
    for _ in range(2):
        for key, items in payloads(rng).items():
            for _kind, payload in items:
                if "/admin/" in key:
                    list(
                        rig.session.get(
                            key, payload=payload, timeout=1.0, consolidation=admin.NO_CONSOLIDATION
                        )
                    )
                else:
                    rig.session.put(key, payload)
                tried += 1
    assert tried > 150
    ticks = seen.last("telemetry").tick
    time.sleep(1.0)
    for role, proc in rig.procs.items():
        assert proc.poll() is None, f"{role} died:\n{rig.log(role)[-2000:]}"
    t = seen.last("telemetry")
    assert t.tick > ticks + 30, "the control loop stalled"

    def refused(key: str) -> int:
        return seen.last("telemetry").rejections.get(key, 0)

    # The hub is nobody the processes follow: its payloads are refused before decoding; its
    # weights once no token of its comes to claim them (HOLD_S), as a late peer's could.
    assert refused("sensors:foreign_source") > 20
    wait_for(lambda: refused("weights/yaw:foreign_source") > 20, "the weights refused", HOLD_S + 5)
    rejected = seen.last("telemetry").rejections
    decoded = [r for r in rejected if r.split(":")[-1] in DECODE_REASONS]
    assert not [r for r in decoded if r.startswith(("sensors:", "weights/"))], rejected
    with seen.lock:
        versions = {t.weights_version for _, t in seen.telemetry}
        commands = [c for _, c in seen.commands if c.source == rig.cfg.behavior]  # the daemon's
    assert max(versions) < BIG_VERSION, "fuzzed weights reached the control loop"
    limits = {d: spec.action_high for d, spec in rig.cfg.behaviour().dofs.items()}
    for c in commands:
        assert all(abs(v) <= limits[d] for d, v in c.setpoints.items()), c

    def learner_refused() -> str:
        (learner,) = [r for r in rig.admin("status") if r.status["role"] == "learner"]
        return str(learner.status["rejections"])

    wait_for(
        lambda: all(f"{k}:foreign_source" in learner_refused() for k in ("samples", "spec")),
        "the learner's refusals",
        HOLD_S + 5,
    )
    text = learner_refused()
    assert "spec_changed" not in text, text  # no fuzzed spec restarted the stream
    assert "admin/status:" in text or "admin/status:" in str(rejected)
    plant_log = rig.log("plant")
    cmd_key = plant_key(ROBOT, PlantTopic.VELOCITY_COMMAND)
    assert f"rejected {cmd_key}:foreign_source" in plant_log
    # Logged once per reason (then rate-limited summaries), not once per message.
    assert plant_log.count(f"rejected {cmd_key}:foreign_source") <= 2
    assert isinstance(zenoh.KeyExpr(cmd_key), zenoh.KeyExpr)
