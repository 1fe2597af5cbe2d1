"""The deconfliction environment: IFDS physics, obstacles, scenarios, Gymnasium envs."""

from skyshield.envs import encounters as encounters  # registers the [encounters] table
from skyshield.envs.deconfliction import DeconflictionEnv
from skyshield.envs.ifds import IFDSConstants
from skyshield.envs.paths import PATH_LIBRARY, HarmonicPath
from skyshield.envs.render import Trajectory, plot_trajectory, save_figure
from skyshield.envs.scenarios import Obstacle, Scenario, get_scenario, load_scenario
from skyshield.envs.simulator import (
    DeconflictionSim,
    NavigationSensor,
    RewardParams,
    action_to_params,
    params_to_action,
)
from skyshield.envs.vector import DeconflictionVectorEnv

ENV_ID = "skyshield/Deconfliction-v0"


def register_envs() -> None:
    """Register ``skyshield/Deconfliction-v0`` (single and vector entry points); idempotent."""
    import gymnasium as gym

    if ENV_ID in gym.registry:
        return
    gym.register(
        id=ENV_ID,
        entry_point="skyshield.envs.deconfliction:DeconflictionEnv",
        vector_entry_point="skyshield.envs.vector:DeconflictionVectorEnv",
    )


__all__ = [
    "ENV_ID",
    "PATH_LIBRARY",
    "DeconflictionEnv",
    "DeconflictionSim",
    "DeconflictionVectorEnv",
    "HarmonicPath",
    "IFDSConstants",
    "NavigationSensor",
    "Obstacle",
    "RewardParams",
    "Scenario",
    "Trajectory",
    "action_to_params",
    "get_scenario",
    "load_scenario",
    "params_to_action",
    "plot_trajectory",
    "register_envs",
    "save_figure",
]
