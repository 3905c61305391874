"""URIS underwater robot in its tank: pure dynamics, camera, target, reward, gym envs, node.

Importing the package registers the gymnasium ids sonqld/UrisX-v0, sonqld/UrisYaw-v0 (one
learnt DOF, the other under PD) and sonqld/Uris-v0 (both); the env module loads on first make.
"""

import gymnasium as gym

from plant_sim.uris.camera import Camera, project
from plant_sim.uris.config import Dof, TargetMotion, UrisConfig
from plant_sim.uris.dynamics import VehicleState
from plant_sim.uris.sim import Observation, UrisSim
from sonqld.behaviours.uris import Detection, reward, state

__all__ = [
    "Camera",
    "Detection",
    "Dof",
    "Observation",
    "TargetMotion",
    "UrisConfig",
    "UrisSim",
    "VehicleState",
    "project",
    "reward",
    "state",
]

for _name, _dof in (("UrisX", "x"), ("UrisYaw", "yaw"), ("Uris", "both")):
    gym.register(
        id=f"sonqld/{_name}-v0", entry_point="plant_sim.uris.envs:UrisEnv", kwargs={"dof": _dof}
    )
