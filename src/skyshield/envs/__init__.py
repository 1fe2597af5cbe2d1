"""The deconfliction environment: IFDS physics, obstacles, scenarios, Gymnasium envs."""

from skyshield._lazy import lazy_exports

#: Where each public name lives: a name is imported when first used, so that importing the
#: package (and ``skyshield`` with it) pulls in neither NumPy kernels nor Numba.
_EXPORTS = {
    "DeconflictionEnv": "deconfliction",
    "IFDSConstants": "ifds",
    "PATH_LIBRARY": "paths",
    "HarmonicPath": "paths",
    "Trajectory": "render",
    "plot_trajectory": "render",
    "save_figure": "render",
    "Obstacle": "scenarios",
    "Scenario": "scenarios",
    "get_scenario": "scenarios",
    "load_scenario": "scenarios",
    "DeconflictionSim": "simulator",
    "NavigationSensor": "simulator",
    "RewardParams": "simulator",
    "action_to_params": "simulator",
    "params_to_action": "simulator",
    "DeconflictionVectorEnv": "vector",
}


__getattr__, __dir__ = lazy_exports(
    __name__, {name: f"skyshield.envs.{module}" for name, module in _EXPORTS.items()}
)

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
