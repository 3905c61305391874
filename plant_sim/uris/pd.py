"""A hand-tuned PD controller on the image error: the reference a learnt policy should match.

Per DOF the set-point is kp·position + kd·velocity (both normalised image units, as the
learner sees them), clipped to the DOF's range and, by default, rounded to the nearest of
the same 21 discrete actions the learner chooses from, so the comparison is like for like.
It sees only what the learner sees: no ground truth. When the target is lost it stops
surging and turns towards the side it was last seen on (the camera reports that edge).

`python -m plant_sim.uris.pd` prints the mean per-sample reward per DOF and target motion;
docs/uris.md quotes its output.
"""

from __future__ import annotations

import argparse
import statistics
from collections.abc import Callable

import numpy as np

from plant_sim.uris.config import Dof, TargetMotion, UrisConfig
from plant_sim.uris.sim import UrisSim
from sonqld.behaviours.uris import DEFAULT_GAINS, Detection, PdGains, pd_setpoint

__all__ = ["DEFAULT_GAINS", "PdController", "PdGains", "evaluate", "hold_still"]


TUNING_SEEDS = range(1000, 1010)
GAIN_GRID = (
    (1.0, 2.0, 3.0, 5.0, 8.0),
    (0.0, 1.0, 2.0, 3.0),
)
"""kp and kd candidates, in units of the DOF's set-point limit."""


class PdController:
    """Per-DOF PD on the vision report; `act` for one DOF, call for both."""

    def __init__(
        self,
        cfg: UrisConfig,
        gains: dict[Dof, PdGains] | None = None,
        n_actions: int | None = 21,
    ) -> None:
        self._gains = gains or DEFAULT_GAINS
        self._state_cfg = cfg.state
        self._limits = {dof: cfg.setpoint_limit(dof) for dof in Dof}
        self._grids = (
            {dof: cfg.action_grid(dof, n_actions).tolist() for dof in Dof} if n_actions else None
        )

    def act(self, dof: Dof, det: Detection) -> float:
        grid = None if self._grids is None else self._grids[dof]
        return pd_setpoint(det, dof, self._gains[dof], self._state_cfg, self._limits[dof], grid)

    def __call__(self, det: Detection) -> tuple[float, float]:
        return self.act(Dof.X, det), self.act(Dof.YAW, det)


Policy = Callable[[Detection], tuple[float, float]]
"""Vision report → (surge, yaw rate) set-points."""


def hold_still(det: Detection) -> tuple[float, float]:
    """The do-nothing baseline: zero velocity set-points whatever the camera sees."""
    return 0.0, 0.0


def evaluate(
    cfg: UrisConfig, seed: int, samples: int = 400, controller: Policy | None = None
) -> dict[str, float]:
    """Mean per-sample reward of each DOF over `samples` samples (default: PD on both)."""
    ctl = controller or PdController(cfg)
    sim = UrisSim(cfg)
    obs = sim.reset(seed)
    totals = dict.fromkeys(Dof, 0.0)
    for _ in range(samples):
        obs = sim.step(ctl(obs.detection))
        for dof in Dof:
            totals[dof] += obs.reward(dof, cfg)
    return {dof.value: totals[dof] / samples for dof in Dof}


def tune(cfg: UrisConfig, samples: int = 400) -> dict[Dof, PdGains]:
    """Coarse grid search, one DOF at a time (yaw first: X needs the target in view).

    Each candidate is scored by its own DOF's mean reward over `TUNING_SEEDS` with the other
    DOF on its best gains so far; a competent engineer's tuning, not an optimiser's.
    """
    gains = dict(DEFAULT_GAINS)
    for dof in (Dof.YAW, Dof.X):
        limit = cfg.setpoint_limit(dof)
        best = -np.inf
        for kp in GAIN_GRID[0]:
            for kd in GAIN_GRID[1]:
                trial = {**gains, dof: PdGains(kp * limit, kd * limit)}
                ctl = PdController(cfg, trial)
                score = statistics.fmean(
                    evaluate(cfg, seed, samples, ctl)[dof] for seed in TUNING_SEEDS
                )
                if score > best:
                    best, gains = score, trial
    return gains


def with_motion(cfg: UrisConfig, motion: TargetMotion) -> UrisConfig:
    """`cfg` with another target motion; the rest unchanged."""
    return cfg.model_copy(update={"target": cfg.target.model_copy(update={"motion": motion})})


def main(argv: list[str] | None = None) -> None:
    """Print the PD reference: mean per-sample reward ± std over seeds, per motion and DOF."""
    ap = argparse.ArgumentParser(prog="python -m plant_sim.uris.pd", description=main.__doc__)
    ap.add_argument("--config", help="UrisConfig JSON/TOML file (default: built-in defaults)")
    ap.add_argument("--samples", type=int, default=400, help="samples per run (0.3 s each)")
    ap.add_argument("--seeds", type=int, default=20, help="runs per motion, seeds 0..N-1")
    ap.add_argument("--continuous", action="store_true", help="do not round to 21 actions")
    ap.add_argument("--tune", action="store_true", help="print tuned gains instead")
    args = ap.parse_args(argv)
    base = UrisConfig.from_file(args.config) if args.config else UrisConfig()
    if args.tune:
        for dof, g in tune(base, args.samples).items():
            print(f"{dof.value}: kp={g.kp:.3g} kd={g.kd:.3g}")
        return
    print(f"mean reward per sample, {args.samples} samples, mean ± std over {args.seeds} seeds")
    print(f"{'motion':<12}{'policy':<12}{'X':>16}{'yaw':>16}")
    for motion in TargetMotion:
        cfg = with_motion(base, motion)
        policies: dict[str, Policy] = {
            "pd": PdController(cfg, n_actions=None if args.continuous else 21),
            "hold-still": hold_still,
        }
        for name, policy in policies.items():
            runs = [evaluate(cfg, seed, args.samples, policy) for seed in range(args.seeds)]
            cells = [
                f"{statistics.fmean(v):+.3f} ± {statistics.pstdev(v):.3f}"
                for v in ([r[dof] for r in runs] for dof in Dof)
            ]
            print(f"{motion.value:<12}{name:<12}{cells[0]:>16}{cells[1]:>16}")


if __name__ == "__main__":
    main()
