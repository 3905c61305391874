"""Fleets: several robots, one daemon each, one learner; learning per robot or pooled."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from test_integration import run_demo

from sonqld.fleet import robot_seed

DEMO = [sys.executable, "-m", "sonqld.cli", "demo", "--dof", "yaw", "--no-dashboard"]


def demo(out: Path, *args: str) -> dict[str, Any]:
    done = run_demo([*DEMO, *args, "--out", str(out)], timeout=300)
    assert done.returncode == 0, done.stderr.decode()[-2000:]
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return summary


def test_a_lock_step_demo_writes_the_same_summary_twice(tmp_path: Path) -> None:
    """The evaluated weights are those trained on the last sample, not whichever the demo
    held when it noticed the end: two runs agree on everything but the machine's share."""
    runs = [
        demo(tmp_path / f"run{i}", "--lock-step", "2", "--ticks", "80", "--seed", "107")
        for i in (0, 1)
    ]
    for r in runs:
        del r["run"]
    assert runs[0] == runs[1]
    (robot,) = runs[0]["robots"].values()
    assert len(robot["reward_curve"]["yaw"]["avg20"]) == 79 and robot["weights_version"]["yaw"] > 20


def test_a_fleet_learns_per_robot_or_pooled(tmp_path: Path) -> None:
    """Three robots, three daemons, one plant process, one learner. Per robot, each robot's
    database holds its own samples only; pooled, the weights each robot gets were trained on
    the samples of all of them, and each robot still has its own seed and evaluation."""
    args = ["--robots", "3", "--lock-step", "1", "--ticks", "40", "--seed", "5"]
    apart = demo(tmp_path / "apart", *args)
    pooled = demo(tmp_path / "pooled", *args, "--shared")
    assert apart["pool"] == "robot" and pooled["pool"] == "fleet"
    for summary in (apart, pooled):
        robots = summary["robots"]
        assert list(robots) == ["uris1", "uris2", "uris3"]
        assert [r["seed"] for r in robots.values()] == [robot_seed(5, i) for i in range(3)]
        for r in robots.values():
            assert len(r["reward_curve"]["yaw"]["avg20"]) == 39
            assert {"greedy", "pd", "ratio"} <= set(r["evaluation"]["yaw"])
    own = {name: r["samples_seen"]["yaw"] for name, r in apart["robots"].items()}
    assert all(10 <= n <= 40 for n in own.values()), own  # ≤ one sample a tick, its own
    seen = [r["samples_seen"]["yaw"] for r in pooled["robots"].values()]
    assert all(n > 40 for n in seen), seen  # more than any one robot could have sent
    curves = [r["reward_curve"]["yaw"]["avg20"] for r in pooled["robots"].values()]
    assert curves[0] != curves[1] != curves[2]  # three tanks, three target motions
