"""The SONQL core: configuration, Q-network, sample database, policy and update. No I/O.

Importing this package needs numpy only, so the control loop stays free of torch and numba;
the update (`sonqld.core.sonql.SONQL`), the sample database (`sonqld.core.database`, compiled
with numba) and the torch network forms are imported from their modules.
"""

from sonqld.core.config import LearningSettings, SONQLConfig
from sonqld.core.network import Layers, forward_numpy, init_layers, q_values
from sonqld.core.policy import epsilon_greedy, greedy

__all__ = [
    "Layers",
    "LearningSettings",
    "SONQLConfig",
    "epsilon_greedy",
    "forward_numpy",
    "greedy",
    "init_layers",
    "q_values",
]
