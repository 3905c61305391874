"""The behaviour contract: layering, entry points, refusals at start, the external behaviour.

Processes run on loopback (free 127.0.0.1 ports, multicast scouting off), bounded in time and
killed on teardown.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
from procs import loopback_session

from plant_sim.mountain_car_node import MountainCarPlant
from schemas import Action, LearningSample, StreamId, StreamTopic, stream_key
from sonqld import episode
from sonqld.appconfig import CONFIG_DIR, AppConfig, ConfigError, load
from sonqld.behaviours import BehaviourNotFoundError, available, find
from sonqld.behaviours.external import External
from sonqld.demo import free_port
from sonqld.learner import Learner, unsupported

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "centre.py"
SONQLD = [sys.executable, "-m", "sonqld.cli"]
HEAVY = ("torch", "gymnasium", "plant_sim", "numba", "rerun", "matplotlib", "rich")
WAIT_S = 120.0


def test_the_daemon_and_its_behaviours_load_no_simulator_torch_or_gymnasium() -> None:
    configs = [CONFIG_DIR / "uris-yaw.toml", CONFIG_DIR / "mountain-car.toml"]
    configs.append(ROOT / "examples" / "centre.toml")
    code = textwrap.dedent(
        """
        import json, sys
        import sonqld.cli, sonqld.daemon
        from sonqld.appconfig import load
        for path in sys.argv[1:]:
            load(path).behaviour()
        print(json.dumps(sorted({m.split(".")[0] for m in sys.modules})))
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", code, *map(str, configs)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    loaded = set(json.loads(done.stdout))
    assert {"sonqld", "zenoh", "numpy", "pydantic"} <= loaded
    assert not loaded & set(HEAVY), loaded & set(HEAVY)


def test_the_learner_loads_no_plant_simulator_or_dashboard() -> None:
    code = "import json, sys, sonqld.learner; print(json.dumps(sorted(sys.modules)))"
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    )
    loaded = {m.split(".")[0] for m in json.loads(done.stdout)}
    assert "torch" in loaded
    assert not loaded & {"plant_sim", "gymnasium", "rerun", "matplotlib", "rich", "sonqld_bench"}


def test_sonqlds_behaviours_are_entry_points() -> None:
    assert {"target_following", "external"} <= set(available())
    assert find("external") is External
    with pytest.raises(BehaviourNotFoundError, match="no behaviour 'nope' is installed"):
        find("nope")


@pytest.mark.parametrize(
    ("toml", "says"),
    [
        ('behavior = "no_such_task"\n', "no behaviour 'no_such_task' is installed"),
        ("[dofs.z]\ncontroller = 'sonql'\n", "dofs.z: behaviour 'target_following' has no such"),
        ("[task.dofs.yaw]\nn_actions = 1\n", "task: dofs.yaw.n_actions"),
        ("[task]\nwal = {}\n", "task: wal: unknown field"),
        (
            'kind = "external"\n[task.dofs.a]\nstate_names = ["p"]\nstate_low = [1.0]\n'
            "state_high = [0.0]\naction_low = -1\naction_high = 1\nn_actions = 3\n",
            "low < high",
        ),
    ],
)
def test_a_behaviour_that_is_not_there_or_does_not_fit_is_refused_before_ready(
    tmp_path: Path, toml: str, says: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    notify = tmp_path / "notify"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(notify))
        sock.settimeout(0.2)
        env = {"NOTIFY_SOCKET": str(notify), "PATH": "/usr/bin:/bin"}
        done = subprocess.run(
            [*SONQLD, "run", "--config", str(path)],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
            env=env,
        )
        with pytest.raises(TimeoutError):
            sock.recv(4096)  # nothing was said, READY least of all
    assert done.returncode == 2, done.stderr
    assert "invalid config" in done.stderr and says in done.stderr, done.stderr


def test_a_learner_refuses_a_stream_its_device_cannot_run() -> None:
    cfg = load(CONFIG_DIR / "uris-yaw.toml")
    sequential = cfg.sonql(cfg.behaviour(), "yaw")
    assert unsupported(sequential, "cpu") is None
    why = unsupported(sequential, "cuda")
    assert why is not None and "sequential" in why and "batch" in why
    assert unsupported(sequential.model_copy(update={"update": "batch"}), "cuda") is None


def test_the_learner_builds_each_stream_from_its_spec_and_restarts_one_whose_spec_changed(
    stack: ExitStack,
) -> None:
    cfg = load(CONFIG_DIR / "mountain-car.toml")
    learner = Learner(AppConfig(), loopback_session(stack))
    key = stream_key(StreamId(cfg.robot, cfg.behavior, "force"), StreamTopic.SAMPLES)
    sample = LearningSample(
        seq=0, stamp=0.0, state=[0.0, 0.0], action=1.0, reward=-1.0, next_state=[0.01, 0.0]
    )
    learner.inbox.append((key, "daemon-a", sample))
    learner._take_in()
    assert key not in learner.streams and len(learner.waiting[key]) == 1  # waits for its spec
    config = cfg.sonql(cfg.behaviour(), "force")
    learner.spec_inbox.append((key, config))
    learner._take_in()
    stream = learner.streams[key]
    assert stream.learning.learner.sonql.config == config and stream.learning.learner.received == 1
    learner.spec_inbox.append((key, config))  # the same spec again (history): nothing changes
    learner.spec_inbox.append((key, config.model_copy(update={"epsilon": 0.0})))  # the daemon's
    learner._take_in()
    assert learner.streams[key] is stream and not learner.rejections.counts
    learner.spec_inbox.append((key, config.model_copy(update={"hidden": (4,)})))
    learner._take_in()
    assert learner.streams[key].learning.learner.sonql.config.hidden == (4,)
    assert learner.streams[key].learning.learner.received == 0
    assert learner.rejections.counts[f"{key}:spec_changed"] == 1


OUTSIDE = '''
"""A behaviour from a package sonqld does not know: the external keys, its own reward."""

from schemas import Action, BehaviourTopic, Observation, behaviour_key
from sonqld.contract import Behaviour, DofSpec, Sensed


class Centre(Behaviour):
    reading_type = Observation

    @property
    def dofs(self):
        return {"push": DofSpec(("position",), (-1.0,), (1.0,), -0.2, 0.2, 5)}

    @property
    def reading_key(self):
        return behaviour_key(self.robot, self.behavior, BehaviourTopic.OBSERVATION)

    @property
    def command_key(self):
        return behaviour_key(self.robot, self.behavior, BehaviourTopic.ACTION)

    def sense(self, reading, dofs):
        x = reading.states["push"][0]
        r = 1.0 if abs(x) < 0.15 else -1.0 if abs(x) > 0.5 else 0.0
        end = None if reading.end_states is None else tuple(reading.end_states["push"])
        return {"push": Sensed((x,), r, end_state=end)}

    def command(self, setpoints, seq, stamp, ttl):
        return Action(seq=seq, stamp=stamp, actions=setpoints, ttl=ttl)
'''


def _outside_package(root: Path) -> Path:
    """A throwaway installed package (a dist-info on PYTHONPATH) with a behaviour entry point."""
    site = root / "site"
    (site / "centre_outside").mkdir(parents=True)
    (site / "centre_outside" / "__init__.py").write_text(OUTSIDE)
    info = site / "centre_outside-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: centre-outside\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        "[sonqld.behaviours]\ncentre_outside = centre_outside:Centre\n"
    )
    return site


def _learn_through_sonqld(
    stack: ExitStack, tmp_path: Path, config: dict[str, object], seed: int, env: dict[str, str]
) -> dict[str, float]:
    """Learner and daemon on `config`, the example script as the plant: its JSON result."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    path = tmp_path / f"config-{seed}.json"
    path.write_text(json.dumps(config | {"zenoh": {"connect": [endpoint]}}))
    for role in ("learn", "run"):
        log = stack.enter_context((tmp_path / f"{role}-{seed}.log").open("wb"))
        proc = subprocess.Popen(
            [*SONQLD, role, "--config", str(path)], stdout=log, stderr=log, env=env
        )
        stack.callback(lambda p=proc: (p.kill(), p.wait(30)))
    done = subprocess.run(
        [sys.executable, str(EXAMPLE), "--listen", endpoint, "--seed", str(seed)],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
        check=False,
        env=env,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result: dict[str, float] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def _example_config() -> dict[str, object]:
    import tomllib

    return tomllib.loads((ROOT / "examples" / "centre.toml").read_text())


@pytest.mark.parametrize("seed", [0, 1])
def test_the_example_script_learns_its_task_through_sonqld(
    stack: ExitStack, tmp_path: Path, seed: int
) -> None:
    import os

    result = _learn_through_sonqld(stack, tmp_path, _example_config(), seed, dict(os.environ))
    assert result["greedy"] > result["random"] + 0.5, result


def test_a_behaviour_from_another_package_is_learnt_by_the_unchanged_daemon_and_learner(
    stack: ExitStack, tmp_path: Path
) -> None:
    import os

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        [str(_outside_package(tmp_path)), env.get("PYTHONPATH", "")]
    )
    config = _example_config()
    config["kind"] = "centre_outside"
    del config["task"]
    result = _learn_through_sonqld(stack, tmp_path, config, 0, env)
    assert result["greedy"] > result["random"] + 0.5, result


def mountain_car_demo(out: Path, *clock_and_seed: str) -> dict[str, Any]:
    """`sonqld demo --plant mountain-car --ticks 400` with the given clock and seed: its
    summary.json."""
    argv = [*SONQLD, "demo", "--plant", "mountain-car", "--ticks", "400", *clock_and_seed]
    done = subprocess.run(
        [*argv, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=WAIT_S,
        check=False,
        start_new_session=True,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    summary: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return summary


def test_the_mountain_car_over_zenoh_in_lock_step_is_the_in_process_run_bit_for_bit(
    tmp_path: Path,
) -> None:
    out = tmp_path / "demo"
    summary = mountain_car_demo(out, "--lock-step", "1", "--seed", "3")
    (car,) = summary["robots"].values()
    curve = car["reward_curve"]["force"]
    cfg = AppConfig.model_validate_json((out / "config.json").read_text())
    plant = MountainCarPlant()
    reference = episode.learn(cfg, plant, seed=3, ticks=len(curve["avg20"]) + 1, sweeps=1)
    assert len(curve["avg20"]) >= 399 and len(plant.episodes) >= 1  # at least one restart
    assert curve["avg20"] == reference.avg20["force"][: len(curve["avg20"])]
    executed = [a.actions["force"] for a in _actions(cfg, 3, len(curve["executed"]))]
    assert curve["executed"] == executed
    assert car["evaluation"]["force"]["episodes"] == 10_000


def _actions(cfg: AppConfig, seed: int, ticks: int) -> list[Action]:
    """The in-process run's actions, tick by tick (the reference's executed actions)."""
    seen: list[Action] = []

    class Recording(MountainCarPlant):
        def step(self, action: Action) -> object:  # type: ignore[override]
            seen.append(action)
            return super().step(action)

    episode.learn(cfg, Recording(), seed=seed, ticks=ticks + 1, sweeps=1)
    return seen[1 : ticks + 1]  # tick 0 ends no transition: the curve starts at tick 1


def test_a_config_error_names_the_behaviour() -> None:
    cfg = AppConfig(behavior="nothing_here")
    with pytest.raises(ConfigError, match="nothing_here"):
        cfg.behaviour()


@pytest.mark.parametrize(
    ("toml", "says"),
    [
        (
            '[learner]\ndevice = "cuda"\n[dofs.yaw.learning]\nupdate = "sequential"\n',
            "dofs.yaw.learning.update: the sequential update runs on the CPU only",
        ),
        ('[learner]\ndevice = "meta"\n', "neither cpu nor cuda"),
        ('[learner]\ndevice = "cuda:0"\n', "no CUDA GPU here"),
    ],
)
def test_a_learner_that_could_not_run_its_settings_is_refused_at_start(
    tmp_path: Path, toml: str, says: str
) -> None:
    pytest.importorskip("torch")
    import torch

    if "no CUDA" in says and torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    path = tmp_path / "learner.toml"
    path.write_text(toml)
    done = subprocess.run(
        [*SONQLD, "learn", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2 and says in done.stderr, done.stderr


def test_stale_readings_give_each_dofs_safe_action() -> None:
    from sonqld.control import Controller

    task = {
        "dofs": {
            "heat": {
                "state_names": ["temperature"],
                "state_low": [0.0],
                "state_high": [1.0],
                "action_low": 0.2,
                "action_high": 1.0,
                "n_actions": 5,
                "safe_action": 0.2,
            }
        }
    }
    cfg = AppConfig(robot="oven1", behavior="oven", kind="external", task=task)
    ctl = Controller(cfg, cfg.behaviour())
    command = ctl.stale(0.0, 0.0, "no readings").command
    assert isinstance(command, Action) and command.actions == {"heat": 0.2}
    task["dofs"]["heat"]["safe_action"] = 0.0  # outside [0.2, 1]: refused at start
    with pytest.raises(ConfigError, match=r"safe_action 0\.0 lies outside"):
        AppConfig(robot="oven1", behavior="oven", kind="external", task=task).behaviour()


def test_the_mountain_car_over_zenoh_in_scaled_time_keeps_its_ticks(tmp_path: Path) -> None:
    summary = mountain_car_demo(tmp_path / "demo", "--time-scale", "20", "--seed", "0")
    assert summary["clock"] == "time scale 20" and summary["ticks"] == 400
    (rt,) = summary["run"]["realtime"].values()
    (car,) = summary["robots"].values()
    # Nearly every reading gets its command and nearly no tick goes stale; how many at 5 ms a
    # tick is a benchmark figure (bench/realtime.py): on the shared 2-core machine a loaded
    # moment cost 14 of 400 commands, another 13 stale ticks.
    assert rt["reading_to_command"]["n"] >= 360
    trip = rt["plant_round_trip"]  # the plant's clock: the daemon's latency and both hops
    assert trip["n"] >= 360 and trip["p50_ms"] > rt["reading_to_command"]["p50_ms"]
    assert car["weights_version"]["force"] >= 300  # the learner kept up (1 sweep a sample)
    assert rt["stale_ticks"] <= 20
