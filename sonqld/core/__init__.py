"""The SONQL core: configuration, Q-network, sample database, policy and update. No I/O.

Importing this package needs numpy only, so the control loop stays free of torch; the update
(`sonqld.core.sonql.SONQL`) and the torch network forms are imported from their modules.
"""

from sonqld.core.config import LearningSettings, SONQLConfig
from sonqld.core.database import SampleDatabase
from sonqld.core.network import Layers, forward_numpy, init_layers, q_values
from sonqld.core.policy import epsilon_greedy, greedy

__all__ = [
    "Layers",
    "LearningSettings",
    "SONQLConfig",
    "SampleDatabase",
    "epsilon_greedy",
    "forward_numpy",
    "greedy",
    "init_layers",
    "q_values",
]
