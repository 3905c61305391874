"""Parity ablation screen: bench/uris_parity.py's trial with any config override, one line per seed.

    .venv/bin/python bench/uris_ablate.py [--plant FILE] NAME DOF SWEEPS SEEDS \
        [DOF_OVR] [TOP_OVR] [CORE_OVR]

SEEDS is a count (0..N-1) or a comma list; DOF_OVR a JSON object merged into the learnt
DOF's learning settings, its [dofs.*.learning] table (e.g. '{"averaging": 0.99}'), TOP_OVR one
merged, table by table and recursively, into the behaviour's own settings, the [task] tables
(e.g. '{"state": {"velocity_scale_yaw": 0.5}}' into [task.state], '{"wall": {"enabled":
false}}', '{"dofs": {"yaw": {"n_actions": 11}}}'); CORE_OVR one merged into the learner's
SONQLConfig alone, the daemon's left as the config says (`sonqld.episode.learn`'s `core`, e.g.
'{"clip_targets": true}').
Learning as `sonqld.episode.learn` (lock-step, SWEEPS per sample, 400 ticks), then the greedy
policy 400 samples on the same plant seed against the PD reference (default UrisConfig, so
the PD and the task's reward are never changed). Prints `RESULT ...` with the seeds >= 90 %.
DOF names the config, deploy/config/uris-DOF.toml (`yaw`, `x`, `both`, `yaw-paper`, ...), or
is a config file's path (ending in .toml).
`--plant FILE` runs learning, the greedy policy and the PD reference on that UrisConfig
instead (a sensitivity screen of the simulator: a different task, the same reward).
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from plant_sim.uris.config import UrisConfig
from plant_sim.uris.node import UrisPlant
from plant_sim.uris.pd import evaluate as evaluate_pd
from sonqld import episode
from sonqld.appconfig import CONFIG_DIR, AppConfig, load


def merged(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """`base` with `overrides` merged in, tables within tables too."""
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out


def trial_config(
    base: AppConfig, seed: int, dof_overrides: dict[str, Any], top_overrides: dict[str, Any]
) -> AppConfig:
    data = base.model_dump()
    for d in base.learnt(base.behaviour()):
        data["dofs"][d]["learning"].update(dof_overrides)
    data["task"] = merged(data["task"], top_overrides)
    data["daemon"]["seed"] = seed
    data["learner"]["seed"] = seed
    return AppConfig.model_validate(data)


def main() -> None:
    torch.set_num_threads(1)
    argv = sys.argv[1:]
    uris = UrisConfig()
    if argv[:1] == ["--plant"]:
        uris = UrisConfig.from_file(argv[1])
        argv = argv[2:]
    name, dof, sweeps, seed_arg = argv[0], argv[1], int(argv[2]), argv[3]
    dof_overrides = json.loads(argv[4]) if len(argv) > 4 else {}
    top_overrides = json.loads(argv[5]) if len(argv) > 5 else {}
    core_overrides = json.loads(argv[6]) if len(argv) > 6 else {}
    seeds = [int(s) for s in seed_arg.split(",")] if "," in seed_arg else list(range(int(seed_arg)))
    base = load(Path(dof) if dof.endswith(".toml") else CONFIG_DIR / f"uris-{dof}.toml")
    learnt_dofs = base.learnt(base.behaviour())
    ratios: dict[str, list[float]] = {d: [] for d in learnt_dofs}
    t0 = time.time()
    for seed in seeds:
        cfg = trial_config(base, seed, dof_overrides, top_overrides)
        learnt = episode.learn(cfg, UrisPlant(uris), seed, 400, sweeps, core_overrides)
        greedy = episode.evaluate(cfg, UrisPlant(uris), seed, 400, learnt.layers)
        pd = evaluate_pd(uris, seed, 400)
        cells = []
        for d in learnt_dofs:
            ratios[d].append(100 * greedy[d] / pd[d])
            online = episode.mean(learnt.rewards[d][-100:])
            tag = f"{d} " if len(learnt_dofs) > 1 else ""
            cells.append(
                f"{tag}{ratios[d][-1]:.0f} % of PD, db {learnt.db_size[d]}, on-line {online:+.2f}"
            )
        print(f"{name} seed {seed}: {'; '.join(cells)}, {time.time() - t0:.0f} s", flush=True)
    for d in learnt_dofs:
        r = ratios[d]
        tag = f" {d}" if len(learnt_dofs) > 1 else ""
        print(
            f"RESULT {name} {dof}{tag} sweeps {sweeps} {dof_overrides} {top_overrides}"
            f" {core_overrides}: {sum(x >= 90 for x in r)}/{len(r)}"
            f" median {statistics.median(r):.0f} per-seed {[round(x) for x in r]}"
            f" ({time.time() - t0:.0f} s)",
            flush=True,
        )


if __name__ == "__main__":
    main()
