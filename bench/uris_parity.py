"""Paper parity on URIS: SONQL learns each DOF within 400 ticks (2 simulated minutes).

For every seed: on-line learning in deterministic lock-step (`sonqld.episode.learn`, exactly
what plant, daemon and learner do over Zenoh in lock-step, the config's sweeps per sample),
then the final weights act greedily for 400 samples on the same target motion (same plant
seed), against the PD reference on that motion. Prints per-DOF figures, writes JSON and,
with `--figures`, the paper's Fig. 7/8 (state→action maps) and Fig. 9 (six trials and their
average of the 20-iteration average reward). With `--every N` the greedy policy of the
weights in use is also scored every N ticks of learning (400 samples on the same motion against
PD), and each DOF's time to 90 % is the first checked tick from which every later check stays
at or above 90 % of PD (as bench/fleet_learning.py defines it; None: not there at tick 400).

    .venv/bin/python bench/uris_parity.py --dof yaw --seeds 10 --out bench-out/parity
    .venv/bin/python bench/uris_parity.py --dof x --seeds 30 --every 10 --out bench-out/x-t90.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from plant_sim.uris.config import UrisConfig
from plant_sim.uris.node import UrisPlant
from plant_sim.uris.pd import evaluate as evaluate_pd
from sonqld import episode
from sonqld.appconfig import CONFIG_DIR, AppConfig, load
from sonqld.control import check_weights
from sonqld.core import Layers, q_values
from sonqld_bench.reaching import TARGET, first_time_to_stay, time_summary

TICKS = 400


def learn_checked(
    cfg: AppConfig, uris: UrisConfig, seed: int, sweeps: int, every: int, pd: dict[str, float]
) -> tuple[episode.LearningRun, list[int], dict[str, list[float]]]:
    """`episode.learn`, scoring the greedy policy every `every` ticks on the way."""
    at: list[int] = []
    ratios: dict[str, list[float]] = {}

    def check(tick: int, learners: list[episode.Learners]) -> None:
        if (tick + 1) % every:
            return
        at.append(tick + 1)
        layers = {d: check_weights(ln.weights(), ln.sonql.config) for d, ln in learners[0].items()}
        greedy = episode.evaluate(cfg, UrisPlant(uris), seed, TICKS, layers)
        for d in layers:
            ratios.setdefault(d, []).append(greedy[d] / pd[d])

    run = episode.learn_fleet([cfg], [UrisPlant(uris)], [seed], TICKS, sweeps, after_tick=check)
    return run[0], at, ratios


def trial_config(base: AppConfig, seed: int, overrides: dict[str, object]) -> AppConfig:
    data = base.model_dump()
    for dof in base.learnt(base.behaviour()):
        data["dofs"][dof]["learning"].update(overrides)
    data["daemon"]["seed"] = seed
    data["learner"]["seed"] = seed
    return AppConfig.model_validate(data)


def run(args: argparse.Namespace) -> dict[str, object]:
    base = load(args.config or CONFIG_DIR / f"uris-{args.dof}.toml")
    overrides = {
        k: v
        for k, v in {
            "density": args.density,
            "update": args.update,
            "learning_rate": args.lr,
            "averaging": args.averaging,
        }.items()
        if v is not None
    }
    sweeps = args.sweeps or base.learner.sweeps_per_sample
    if sweeps is None:
        raise SystemExit("the config's learner sweeps continuously: give --sweeps N")
    uris = UrisConfig()
    learnt_dofs = base.learnt(base.behaviour())
    trials = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        cfg = trial_config(base, seed, overrides)
        t0 = time.perf_counter()
        pd = evaluate_pd(uris, seed, TICKS)
        checks: dict[str, list[float]] = {}
        if args.every:
            learnt, at, checks = learn_checked(cfg, uris, seed, sweeps, args.every, pd)
        else:
            learnt = episode.learn(cfg, UrisPlant(uris), seed, TICKS, sweeps)
        greedy = episode.evaluate(cfg, UrisPlant(uris), seed, TICKS, learnt.layers)
        trial = {
            "seed": seed,
            "seconds": time.perf_counter() - t0,
            "dofs": {
                d: {
                    "greedy": greedy[d],
                    "pd": pd[d],
                    "ratio": greedy[d] / pd[d],
                    "db_size": learnt.db_size[d],
                    "online_mean_last100": episode.mean(learnt.rewards[d][-100:]),
                    "avg20": learnt.avg20[d],
                    **(
                        {
                            "checked_ratios": checks[d],
                            "time_to_90": first_time_to_stay(at, checks[d]),
                        }
                        if args.every
                        else {}
                    ),
                }
                for d in learnt_dofs
            },
            "layers": {
                d: [(w.tolist(), b.tolist()) for w, b in learnt.layers[d]] for d in learnt_dofs
            },
        }
        trials.append(trial)
        cells = "  ".join(
            f"{d}: greedy {r['greedy']:+.3f} pd {r['pd']:+.3f} {100 * r['ratio']:3.0f}% "
            f"db {r['db_size']}" + (f" t90 {r['time_to_90']}" if args.every else "")
            for d, r in trial["dofs"].items()  # type: ignore[attr-defined]
        )
        print(f"seed {seed:3d}  {cells}  ({trial['seconds']:.0f} s)", flush=True)
    summary: dict[str, dict[str, Any]] = {}
    for d in learnt_dofs:
        ratios = [t["dofs"][d]["ratio"] for t in trials]  # type: ignore[index]
        summary[d] = {
            "median_ratio": statistics.median(ratios),
            "mean_ratio": statistics.fmean(ratios),
            "seeds_at_90pct": sum(r >= TARGET for r in ratios),
            "seeds": len(ratios),
        }
        if args.every:
            summary[d]["time_to_90"] = time_summary(
                [t["dofs"][d]["time_to_90"] for t in trials],  # type: ignore[index]
                TICKS,
            )
        s = summary[d]
        print(
            f"{d}: {s['seeds_at_90pct']}/{s['seeds']} seeds ≥ 90 % of PD, "
            f"median {100 * s['median_ratio']:.0f} %, mean {100 * s['mean_ratio']:.0f} %"
        )
        if args.every:
            ts = s["time_to_90"]
            print(
                f"{d}: time to 90 % of PD (checks every {args.every} ticks): median "
                f"{ts['median_ticks']} ticks, quartiles {ts['quartiles']}, "
                f"never {ts['never']}/{ts['runs']}"
            )
    return {
        "dof": args.dof,
        "sweeps_per_sample": sweeps,
        "overrides": overrides,
        "ticks": TICKS,
        "every": args.every,
        "summary": summary,
        "trials": trials,
    }


def figures(results: dict[str, object], cfg: AppConfig, out: Path, tag: str) -> list[Path]:
    """Fig. 7/8: greedy action over (position, velocity); Fig. 9: six trials and their mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trials: list[dict] = results["trials"]  # type: ignore[assignment]
    paths = []
    behaviour = cfg.behaviour()
    for dof in cfg.learnt(behaviour):
        sc = cfg.sonql(behaviour, dof)
        layers: Layers = [
            (np.asarray(w, np.float32), np.asarray(b, np.float32))
            for w, b in trials[0]["layers"][dof]
        ]
        grid = np.linspace(-1, 1, 81)
        pos, vel = np.meshgrid(grid, grid, indexing="xy")
        states = np.stack([pos.ravel(), vel.ravel()], axis=1)
        q = q_values(layers, sc.scale_state(states), sc.scale_action(sc.actions()))
        action = sc.actions()[np.argmax(q, axis=1)].reshape(pos.shape)
        fig, ax = plt.subplots(figsize=(5, 4))
        im = ax.pcolormesh(pos, vel, action, cmap="coolwarm", shading="auto")
        fig.colorbar(im, ax=ax, label=f"set-point ({behaviour.dofs[dof].action_unit})")
        ax.set_xlabel("image position")
        ax.set_ylabel("image velocity (scaled)")
        ax.set_title(f"learnt {dof} policy, seed {trials[0]['seed']}")
        p = out / f"uris-{dof}-policy{tag}.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(p)

        fig, ax = plt.subplots(figsize=(6, 3.5))
        curves = [np.asarray(t["dofs"][dof]["avg20"]) for t in trials[:6]]
        n = min(len(c) for c in curves)
        ticks = np.arange(n) + 1
        for c in curves:
            ax.plot(ticks, c[:n], lw=0.8, alpha=0.6)
        ax.plot(ticks, np.mean([c[:n] for c in curves], axis=0), "k", lw=2, label="average")
        ax.set_xlabel("learning iteration (0.3 s)")
        ax.set_ylabel("reward, mean of last 20")
        ax.set_ylim(-1.05, 1.05)
        ax.set_title(f"{dof}: six learning trials")
        ax.legend(loc="lower right")
        p = out / f"uris-{dof}-learning{tag}.png"
        fig.savefig(p, dpi=110, bbox_inches="tight")
        plt.close(fig)
        paths.append(p)
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dof", choices=["yaw", "x", "both"], default="yaw")
    ap.add_argument("--config", type=Path, help="AppConfig (default deploy/config/uris-DOF.toml)")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument(
        "--sweeps", type=int, help="sweeps per sample (default: the config's sweeps_per_sample)"
    )
    ap.add_argument("--density", type=float, help="override τ")
    ap.add_argument("--update", choices=["batch", "sequential"], help="override the update")
    ap.add_argument("--lr", type=float, help="override α")
    ap.add_argument("--averaging", type=float, help="override Polyak averaging")
    ap.add_argument(
        "--every", type=int, default=0, help="score the greedy policy every N ticks (time to 90 %%)"
    )
    ap.add_argument("--figures", type=Path, help="write the PNGs into this directory")
    ap.add_argument("--tag", default="", help="suffix of the PNG names")
    ap.add_argument("--out", type=Path, required=True, help="JSON results file")
    args = ap.parse_args()
    torch.set_num_threads(1)
    results = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results))
    if args.figures:
        args.figures.mkdir(parents=True, exist_ok=True)
        base = load(args.config or CONFIG_DIR / f"uris-{args.dof}.toml")
        for p in figures(results, base, args.figures, args.tag):
            print(f"figure: {p}")


if __name__ == "__main__":
    main()
