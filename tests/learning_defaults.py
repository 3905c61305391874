"""Per-DOF configs for the tests: the learning settings the tests were written against.

Before the behaviour contract a `DofConfig` defaulted to the paper's network and rates (one
hidden layer of 6, γ 0.9, ε 0.3, τ 0.3, the sequential update with α 0.1); now a DOF's
`learning` table defaults to the core's own defaults, so the tests name these explicitly.
"""

from __future__ import annotations

from typing import Any

from sonqld.appconfig import AppConfig, DofConfig
from sonqld.core import SONQLConfig

LEARNING: dict[str, Any] = {
    "hidden": [6],
    "gamma": 0.9,
    "epsilon": 0.3,
    "density": 0.3,
    "update": "sequential",
    "learning_rate": 0.1,
}
"""What the old `DofConfig` defaulted to."""


def dof_config(
    controller: str = "sonql", explore_hold: int = 1, **learning_overrides: Any
) -> DofConfig:
    """A DOF driven by `controller`, learning with `LEARNING` and `learning_overrides`."""
    return DofConfig.model_validate(
        {
            "controller": controller,
            "explore_hold": explore_hold,
            "learning": LEARNING | learning_overrides,
        }
    )


def sonql_config(name: str = "yaw", **learning_overrides: Any) -> SONQLConfig:
    """The core's config of URIS target following's DOF `name` learnt with `LEARNING` and
    `learning_overrides` (what `DofConfig(...).sonql(Dof(name))` gave)."""
    cfg = AppConfig(dofs={name: dof_config(**learning_overrides)})
    return cfg.sonql(cfg.behaviour(), name)
