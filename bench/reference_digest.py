"""Digests of the URIS lock-step reference runs, to compare two versions of the code bit for bit.

For each shipped config (yaw, x, both) and seed, `sonqld.episode.learn` (lock-step, 3 sweeps a
sample) and the greedy evaluation against the same target motion; writes, per run, the reward
curves, a SHA-1 of the final weights' bytes and the greedy scores. Run it on two checkouts and
compare the files: a refactor that changes nothing changes none of them.

    .venv/bin/python bench/reference_digest.py --seeds 10 --ticks 400 --out after.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from plant_sim.uris.node import UrisPlant
from sonqld import episode
from sonqld.appconfig import CONFIG_DIR, AppConfig, load
from sonqld_bench.digest import sha1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--ticks", type=int, default=400)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    torch.set_num_threads(1)
    out: dict[str, object] = {}
    for dof in ("yaw", "x", "both"):
        base = load(CONFIG_DIR / f"uris-{dof}.toml")
        for seed in range(args.seeds):
            data = base.model_dump()
            data["daemon"]["seed"] = data["learner"]["seed"] = seed
            cfg = AppConfig.model_validate(data)
            run = episode.learn(cfg, UrisPlant(), seed, args.ticks, 3)
            greedy = episode.evaluate(cfg, UrisPlant(), seed, 400, run.layers)
            digest = sha1(a for d in sorted(run.layers) for layer in run.layers[d] for a in layer)
            out[f"{dof}/{seed}"] = {
                "avg20": {str(d): v for d, v in run.avg20.items()},
                "layers": digest,
                "greedy": {str(d): v for d, v in greedy.items()},
            }
            print(dof, seed, digest, flush=True)
    args.out.write_text(json.dumps(out))


if __name__ == "__main__":
    main()
