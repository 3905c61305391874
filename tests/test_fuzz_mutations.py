"""A short pass of the schema-aware mutation fuzzer against the real three processes.

Plant, learner and daemon at 20× on loopback (tests/fuzz_run.py); the hub captures their
messages, then floods mutants of them (tests/mutator.py) on every key they subscribe to
(sensors, velocity commands, samples, weights, spec, admin status queries) for a few
seconds, then watches the recovery. Whatever comes in, every process stays up and
answering, the daemon never acts on forged weights, the learner never takes in more samples
than the daemon published, and new weights come into use after the flood.
`bench/fuzz.py` is the long run of the same machinery.

SONQLD_FUZZ_RATE caps the flood (messages/s over all keys; 0 = as fast as the hub can send).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from fuzz_run import Plan, run, summary

RATE = float(os.environ.get("SONQLD_FUZZ_RATE", "4000"))


def test_mutation_flood_crashes_nothing_forges_nothing_and_learning_goes_on(
    tmp_path: Path,
) -> None:
    plan = Plan(
        flood_s=8.0,
        capture_s=2.0,
        recovery_s=9.0,
        rate=RATE or None,
        seed=1,
        per_key=300,
    )
    report = run(tmp_path, plan)
    (tmp_path / "fuzz.json").write_text(json.dumps(report, indent=2, default=str))
    text = summary(report)
    procs, weights, samples = report["processes"], report["weights"], report["samples"]
    assert report["inputs"]["total"] > 5 * len(plan.keys) * 100, text  # it did flood
    for role, p in procs.items():
        assert p["responsive"] and p["died_at_s"] is None, (
            f"{role} is not up and answering: {json.dumps(p, indent=1)[:4000]}\n{text}"
        )
    assert weights["forged_weights_used_ticks"] == 0, (
        f"the daemon acted on forged weights: {weights}\n{text}"
    )
    received, published = samples["learner_samples_received"], samples["daemon_samples_published"]
    assert isinstance(received, int) and isinstance(published, int), samples
    assert received <= published, f"the learner took in foreign samples: {samples}\n{text}"
    assert report["requirements"]["learner_weights_version_rises_after_flood"], (
        f"the learner publishes no new weights after the flood: {weights}\n{text}"
    )
    assert report["requirements"]["daemon_weights_version_rises_after_flood"], (
        f"the daemon takes up no new weights after the flood: {weights}\n{text}"
    )
