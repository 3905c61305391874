"""How hard the simulated task is for a learner whose state is the paper's (image position and
velocity): the velocity loops against the 0.3 s sample, what one action does to the next state,
how much of it the state cannot see (the vehicle's own velocity), the target's speed against
the vehicle's limits, and the camera's latency. docs/results-uris.md quotes the output.

    python -m plant_sim.uris.fidelity [--config FILE] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from plant_sim.uris.camera import project
from plant_sim.uris.config import Dof, UrisConfig
from plant_sim.uris.dynamics import VehicleState, step, terminal_surge, terminal_yaw_rate
from plant_sim.uris.pd import PdController
from plant_sim.uris.sim import UrisSim


def _velocity(s: VehicleState, dof: Dof) -> float:
    return s.surge if dof is Dof.X else s.yaw_rate


def _setpoint(dof: Dof, value: float) -> tuple[float, float]:
    return (value, 0.0) if dof is Dof.X else (0.0, value)


def settle(dof: Dof, start: float, target: float, cfg: UrisConfig, horizon: float = 5.0) -> dict:
    """From steady motion at `start`, set-point `target` held: time to 90 % of the change, and
    the share of the change done at the end of one sample."""
    s = _steady(dof, start, cfg)
    dt, change = cfg.substep, target - start
    t90 = math.inf
    at_sample = math.nan
    for i in range(1, round(horizon / dt) + 1):
        s = step(s, _setpoint(dof, target), cfg, dt)
        done = (_velocity(s, dof) - start) / change
        if i == cfg.substeps:
            at_sample = done
        if done >= 0.9 and math.isinf(t90):
            t90 = i * dt
    return {"from": start, "to": target, "t90_s": t90, "done_after_one_sample": at_sample}


def coupling(cfg: UrisConfig, surge: float | None = None, yaw: float | None = None) -> dict:
    """A yaw step with a simultaneous surge step (full range by default), from rest: whether
    the surge takes the yaw's thrust (time to 90 % of the yaw step, yaw rate after a sample)."""
    surge = cfg.setpoint_limit(Dof.X) if surge is None else surge
    yaw = cfg.setpoint_limit(Dof.YAW) if yaw is None else yaw
    s, t90, after = VehicleState(), math.inf, math.nan
    for i in range(1, round(5.0 / cfg.substep) + 1):
        s = step(s, (surge, yaw), cfg, cfg.substep)
        if i == cfg.substeps:
            after = s.yaw_rate
        if s.yaw_rate >= 0.9 * yaw and math.isinf(t90):
            t90 = i * cfg.substep
    return {"surge": surge, "yaw": yaw, "yaw_t90_s": t90, "yaw_rate_after_one_sample": after}


def _steady(dof: Dof, value: float, cfg: UrisConfig, seconds: float = 20.0) -> VehicleState:
    """The vehicle after holding set-point `value` on `dof` for `seconds` (open water)."""
    s = VehicleState()
    for _ in range(round(seconds / cfg.substep)):
        s = step(s, _setpoint(dof, value), cfg, cfg.substep)
        # Kept at the tank centre, facing +x: open water, never at a wall.
        s = VehicleState(**{**_fields(s), "x": 0.0, "y": 0.0, "heading": 0.0})
    return s


def _fields(s: VehicleState) -> dict[str, float]:
    return {k: getattr(s, k) for k in s.__dataclass_fields__}


def one_sample_effect(dof: Dof, cfg: UrisConfig) -> dict[str, Any]:
    """The noiseless learnt image velocity one sample after each action, for a still target
    1 m ahead (X) or at a quarter of the half-image (yaw), from steady motion at -limit, 0
    and +limit: how far the action moves the next state, how far the hidden vehicle velocity
    does, against the finite-difference noise of that state."""
    limit = cfg.setpoint_limit(dof)
    grid = cfg.action_grid(dof)
    scale = cfg.state.velocity_scale(dof)
    cam = cfg.camera
    dist = cam.desired_distance + cam.forward_offset
    bearing = 0.0 if dof is Dof.X else math.atan(0.25 * math.tan(cam.horizontal_fov / 2))
    target = (dist * math.cos(bearing), dist * math.sin(bearing))
    table = {}
    for prior in (-limit, 0.0, limit):
        s0 = _steady(dof, prior, cfg)
        p0 = project(s0, target, cam).position[dof.axis]
        row = []
        for a in grid:
            s = s0
            for _ in range(cfg.substeps):
                s = step(s, _setpoint(dof, float(a)), cfg, cfg.substep)
            p1 = project(s, target, cam).position[dof.axis]
            row.append((p1 - p0) / cfg.sample_time / scale)
        table[prior] = row
    sigma = cam.position_noise_x if dof is Dof.X else cam.position_noise_yaw
    noise = math.sqrt(2.0) * sigma / cfg.sample_time / scale
    action_span = statistics.fmean(abs(r[-1] - r[0]) for r in table.values())
    step_effect = action_span / (len(grid) - 1)
    hidden_span = statistics.fmean(
        abs(table[limit][i] - table[-limit][i]) for i in range(len(grid))
    )
    return {
        "velocity_state_scale": scale,
        "next_velocity_state": {str(k): [round(v, 4) for v in r] for k, r in table.items()},
        "action_span": action_span,
        "one_action_step": step_effect,
        "hidden_velocity_span": hidden_span,
        "finite_difference_noise_std": noise,
    }


def closed_loop(cfg: UrisConfig, seeds: range, samples: int = 400) -> dict[str, Any]:
    """Both DOFs under the PD reference: how far each vehicle velocity is from the applied
    set-point at the sample instants (in action steps), and the target's own speed."""
    out: dict[str, Any] = {}
    lag: dict[Dof, list[float]] = {d: [] for d in Dof}
    speed: list[float] = []
    for seed in seeds:
        sim, pd = UrisSim(cfg), PdController(cfg)
        obs = sim.reset(seed)
        prev = obs.target
        for _ in range(samples):
            obs = sim.step(pd(obs.detection))
            t = obs.target
            speed.append(math.hypot(t[0] - prev[0], t[1] - prev[1]) / cfg.sample_time)
            prev = t
            for d in Dof:
                grid_step = 2 * cfg.setpoint_limit(d) / 20
                v = obs.surge if d is Dof.X else obs.yaw_rate
                lag[d].append(abs(obs.applied[d.axis] - v) / grid_step)
    for d in Dof:
        a = np.asarray(lag[d])
        out[d.value] = {
            "median_error_steps": float(np.median(a)),
            "p90_error_steps": float(np.quantile(a, 0.9)),
            "share_within_one_step": float(np.mean(a <= 1.0)),
        }
    moving = [s for s in speed if s > 1e-6]
    out["target_speed_moving"] = statistics.fmean(moving)
    out["target_share_moving"] = len(moving) / len(speed)
    return out


def report(cfg: UrisConfig) -> dict[str, Any]:
    lim = {d: cfg.setpoint_limit(d) for d in Dof}
    grid_step = {d: 2 * lim[d] / 20 for d in Dof}
    steps = {
        Dof.X: [(0.0, grid_step[Dof.X]), (0.0, 0.1), (0.0, lim[Dof.X]), (lim[Dof.X], -lim[Dof.X])],
        Dof.YAW: [
            (0.0, grid_step[Dof.YAW]),
            (0.0, 0.25),
            (0.0, lim[Dof.YAW]),
            (lim[Dof.YAW], -lim[Dof.YAW]),
        ],
    }
    cam = cfg.camera
    dist = cam.desired_distance + cam.forward_offset
    return {
        "sample_time": cfg.sample_time,
        "top_surge": terminal_surge(cfg),
        "top_yaw_rate": terminal_yaw_rate(cfg),
        "steps": {d.value: [settle(d, a, b, cfg) for a, b in steps[d]] for d in Dof},
        "one_sample": {d.value: one_sample_effect(d, cfg) for d in Dof},
        "coupling": coupling(cfg),
        "target": {
            "speed": cfg.target.speed,
            "speed_over_surge_limit": cfg.target.speed / lim[Dof.X],
            "bearing_rate_crossing_at_1m": cfg.target.speed / dist,
            "bearing_rate_over_yaw_limit": cfg.target.speed / dist / lim[Dof.YAW],
        },
        "camera": {
            "latency_samples": cam.latency_samples,
            "velocity_estimate_delay_s": cfg.sample_time * (cam.latency_samples + 0.5),
        },
        "closed_loop_pd": closed_loop(cfg, range(10)),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m plant_sim.uris.fidelity", description=__doc__)
    ap.add_argument("--config", help="UrisConfig JSON/TOML file (default: built-in defaults)")
    ap.add_argument("--json", type=Path, help="write the figures here too")
    args = ap.parse_args(argv)
    cfg = UrisConfig.from_file(args.config) if args.config else UrisConfig()
    r = report(cfg)
    print(
        f"sample time {r['sample_time']} s; top surge {r['top_surge']:.3f} m/s, "
        f"top yaw rate {r['top_yaw_rate']:.3f} rad/s"
    )
    for dof, rows in r["steps"].items():
        for s in rows:
            print(
                f"{dof:>3} step {s['from']:+.3f} -> {s['to']:+.3f}: 90 % in {s['t90_s']:.2f} s "
                f"({s['t90_s'] / r['sample_time']:.1f} samples), "
                f"{100 * s['done_after_one_sample']:.0f} % done after one sample"
            )
    cp = r["coupling"]
    print(
        f"yaw step {cp['yaw']} rad/s with a surge step {cp['surge']} m/s at once: yaw 90 % in "
        f"{cp['yaw_t90_s']:.2f} s, {cp['yaw_rate_after_one_sample']:.3f} rad/s after one sample"
    )
    for dof, e in r["one_sample"].items():
        print(
            f"{dof:>3} next velocity state (scale {e['velocity_state_scale']}): all actions "
            f"span {e['action_span']:.3f}, one action step {e['one_action_step']:.4f}, "
            f"prior vehicle velocity -lim..+lim {e['hidden_velocity_span']:.3f}, "
            f"finite-difference noise std {e['finite_difference_noise_std']:.3f}"
        )
    t = r["target"]
    print(
        f"target {t['speed']} m/s = {100 * t['speed_over_surge_limit']:.0f} % of the surge "
        f"limit; crossing at 1 m: {t['bearing_rate_crossing_at_1m']:.3f} rad/s = "
        f"{100 * t['bearing_rate_over_yaw_limit']:.0f} % of the yaw limit"
    )
    c = r["camera"]
    print(
        f"camera latency {c['latency_samples']} samples; the finite-difference velocity "
        f"is {c['velocity_estimate_delay_s']:.2f} s old on average"
    )
    for dof in ("x", "yaw"):
        cl = r["closed_loop_pd"][dof]
        print(
            f"{dof:>3} under PD: |set-point - velocity| at the sample instants median "
            f"{cl['median_error_steps']:.2f}, p90 {cl['p90_error_steps']:.2f} action steps; "
            f"{100 * cl['share_within_one_step']:.0f} % within one step"
        )
    cl = r["closed_loop_pd"]
    print(
        f"target moving {100 * cl['target_share_moving']:.0f} % of the samples, at "
        f"{cl['target_speed_moving']:.3f} m/s"
    )
    if args.json:
        args.json.write_text(json.dumps(r, indent=1, default=str))


if __name__ == "__main__":
    main()
