"""Fleets: several robots, one daemon each, one learner; learning per robot or pooled."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from contextlib import ExitStack
from pathlib import Path
from typing import Any

from procs import SONQLD, WAIT_S, Rig, wait_for
from test_integration import run_demo

from plant_sim.uris.node import UrisPlant
from sonqld import episode
from sonqld.appconfig import AppConfig
from sonqld.daemon import realtime_permitted
from sonqld.fleet import robot_config, robot_seed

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
    cfgs = [
        AppConfig.model_validate_json((tmp_path / "apart" / f"config-{r}.json").read_text())
        for r in robots
    ]
    machine = sorted(os.sched_getaffinity(0))  # the demo's, inherited from this test
    dealt = [c.daemon.realtime.cpus for c in cfgs]
    if realtime_permitted(cfgs[0].daemon.realtime):
        assert dealt == [[machine[i % len(machine)]] for i in range(3)], dealt  # in turn
    else:  # "one" does nothing at normal priority: nor does the demo deal CPUs
        assert dealt == ["one"] * 3, dealt
    cfg = cfgs[1]
    curve = apart["robots"]["uris2"]["reward_curve"]["yaw"]["avg20"]
    alone = episode.learn(cfg, UrisPlant(), robot_seed(5, 1), len(curve) + 1, sweeps=1)
    assert curve == alone.avg20["yaw"][: len(curve)]  # per robot: as if it were alone, bit for bit
    own = {name: r["samples_seen"]["yaw"] for name, r in apart["robots"].items()}
    assert all(10 <= n <= 40 for n in own.values()), own  # ≤ one sample a tick, its own
    seen = [r["samples_seen"]["yaw"] for r in pooled["robots"].values()]
    assert all(n > 40 for n in seen), seen  # more than any one robot could have sent
    curves = [r["reward_curve"]["yaw"]["avg20"] for r in pooled["robots"].values()]
    assert curves[0] != curves[1] != curves[2]  # three tanks, three target motions


def test_only_daemons_that_would_keep_to_the_cpu_they_start_on_are_dealt_cpus() -> None:
    base = AppConfig(robot="uris1")
    assert base.daemon.realtime.cpus == "one"
    dealt = [robot_config(base, f"uris{i + 1}", i, [2, 5]).daemon.realtime.cpus for i in range(3)]
    assert dealt == [[2], [5], [2]]
    assert robot_config(base, "uris1", 0).daemon.realtime.cpus == "one"  # a robot alone
    for chosen in ("any", [7]):
        realtime = base.daemon.realtime.model_copy(update={"cpus": chosen})
        cfg = base.model_copy(
            update={"daemon": base.daemon.model_copy(update={"realtime": realtime})}
        )
        assert robot_config(cfg, "uris2", 1, [2, 5]).daemon.realtime.cpus == chosen


def test_a_standby_learner_takes_over_the_stream_of_one_that_dies(
    tmp_path: Path, stack: ExitStack
) -> None:
    """Two learners on the same streams (each its own checkpoints): both learn every sample,
    the daemon follows one. Kill one, start it again, kill the other: whichever the daemon
    followed, it follows another at once, its weights' versions counting afresh, and
    learning goes on with no other process restarted."""
    rig = Rig(stack, tmp_path)
    first = rig.start("learner")
    data = rig.cfg.model_dump(mode="json")
    data["learner"]["checkpoint_dir"] = str(tmp_path / "standby")
    standby = tmp_path / "standby.json"
    standby.write_text(json.dumps(data))

    def start_learner(config: Path, name: str) -> subprocess.Popen[bytes]:
        """A learner whose token is on the key another one holds: its log says it is up."""
        log = stack.enter_context((tmp_path / f"{name}.log").open("wb"))
        proc = subprocess.Popen(
            [*SONQLD, "learn", "--config", str(config)], stdout=log, stderr=subprocess.STDOUT
        )
        stack.callback(proc.kill)
        log_file = tmp_path / f"{name}.log"
        wait_for(lambda: "learner up on" in log_file.read_text(), f"learner {name} up")
        return proc

    second = start_learner(standby, "standby")
    rig.start("daemon")
    rig.start("plant")

    def acting() -> int:
        t = rig.seen.last("telemetry")
        return t.weights_version if t is not None and t.mode == "learning" else 0

    def weights_still_coming() -> None:
        old = acting()
        wait_for(lambda: acting() not in (0, old), "other weights")
        new = acting()
        wait_for(lambda: acting() > new, "newer weights")

    wait_for(lambda: acting() > 5, "the daemon acting on learnt weights")
    for learner in (first, second):
        learner.kill()  # SIGKILL: no goodbye but the token's end
        learner.wait(WAIT_S)
        if learner is first:  # the one killed first comes back as the last one
            third = start_learner(rig.config_file, "again")
        assert rig.seen.last("telemetry").learner_alive  # another's token is there
        weights_still_coming()
    # The first weights, and the one or two switches to another learner.
    assert rig.log("daemon").count("following a new learner") >= 2
    assert not any("foreign_source" in k for k in rig.seen.last("telemetry").rejections)
    ticks = rig.seen.last("telemetry").tick
    third.kill()
    third.wait(WAIT_S)
    wait_for(lambda: rig.seen.last("telemetry").tick > ticks + 100, "100 ticks on")
    t = rig.seen.last("telemetry")
    assert not t.learner_alive and t.mode == "learning"  # all gone: the last weights act
    assert rig.procs["daemon"].poll() is None and rig.procs["plant"].poll() is None
