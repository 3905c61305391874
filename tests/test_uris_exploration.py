"""Both DOFs learnt at once with `[task] exploration = "exclusive"`: at most one DOF acts
randomly in any tick (sonqld.control), each still exploring; off, the draws are unchanged."""

from __future__ import annotations

from plant_sim.uris.node import UrisPlant
from schemas import VelocityCommand
from sonqld import episode
from sonqld.appconfig import CONFIG_DIR, load
from sonqld.control import Controller


def exploring_ticks(
    exploration: str, ticks: int = 400
) -> tuple[list[dict[str, bool]], list[dict[str, float]]]:
    cfg = load(CONFIG_DIR / "uris-both.toml", {"task": {"exploration": exploration}})
    layers = episode.learn(cfg, UrisPlant(), 0, 20, 1).layers
    ctl = Controller(cfg, cfg.behaviour())
    for dof, w in layers.items():
        ctl.install_weights(dof, w, 1, 0.0)
    plant = UrisPlant()
    reading = plant.reset(0)
    flags: list[dict[str, bool]] = []
    commands: list[dict[str, float]] = []
    for _ in range(ticks):
        ctl.accept(reading)
        ctl.sense(reading)
        command = ctl.act(0.0).command
        assert isinstance(command, VelocityCommand)
        flags.append({d: s.exploring for d, s in ctl.learnt.items()})
        commands.append(command.setpoints)
        reading = plant.step(command)
    return flags, commands


def test_exclusive_exploration_never_explores_both_dofs_in_one_tick() -> None:
    flags, _ = exploring_ticks("exclusive")
    assert not any(f["x"] and f["yaw"] for f in flags)
    for dof in ("x", "yaw"):  # each still explores, a share below ε = 0.3
        share = sum(f[dof] for f in flags) / len(flags)
        assert 0.1 < share < 0.3, (dof, share)
    together, _ = exploring_ticks("independent")
    assert sum(f["x"] and f["yaw"] for f in together) > 10


def test_independent_exploration_is_what_it_was() -> None:
    # the controller draws the same numbers either way; with nothing to exclude the choices
    # are those of the independent rule (a run of both settings on one seed agrees until the
    # first tick where both DOFs would explore)
    a, ca = exploring_ticks("independent", 200)
    b, cb = exploring_ticks("exclusive", 200)
    first = next(i for i, f in enumerate(a) if f["x"] and f["yaw"])
    assert ca[:first] == cb[:first] and a[:first] == b[:first]
