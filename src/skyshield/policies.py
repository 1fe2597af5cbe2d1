"""The policy protocol every SkyShield policy satisfies, and the fixed-parameter planner."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from skyshield.envs.simulator import OBS_DIM, PARAM_HIGH, PARAM_LOW, params_to_action
from skyshield.errors import ConfigError


@runtime_checkable
class Policy(Protocol):
    """Anything that maps observations to actions.

    ``predict`` takes one observation ``(9,)`` or a batch ``(B, 9)`` and returns actions of
    the same leading shape, ``(3,)`` or ``(B, 3)``, in the env's normalised action space
    [−1, 1]³. Rollouts, attacks, evaluation and the meta-policy only ever call this.
    """

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray: ...


def check_observation_batch(obs: np.ndarray) -> tuple[np.ndarray, bool]:
    """``obs`` as a float ``(B, 9)`` array, and whether it was a single observation."""
    obs = np.asarray(obs, dtype=np.float64)
    single = obs.ndim == 1
    batch = obs[None, :] if single else obs
    if batch.ndim != 2 or batch.shape[1] != OBS_DIM:
        raise ValueError(
            f"observations must have shape ({OBS_DIM},) or (B, {OBS_DIM}), got {obs.shape}"
        )
    return batch, single


class FixedIFDSPlanner:
    """The IFDS planner with fixed parameters (no learning): the paper's non-RL baseline.

    It ignores the observation, so it is unaffected by observation attacks (a GNSS-spoofed
    position still misleads its flow field); non-finite observations are accepted and get
    the same fixed action.

    Args:
        rho0, sigma0, theta: the IFDS parameters, each in [0.1, 3]; default (1, 1.5, 1.5).
    """

    #: Its action does not depend on the observation (attacks on the observation skip it).
    ignores_observation = True

    def __init__(self, rho0: float = 1.0, sigma0: float = 1.5, theta: float = 1.5) -> None:
        params = np.array([rho0, sigma0, theta], dtype=np.float64)
        if (
            not np.all(np.isfinite(params))
            or np.any(params < PARAM_LOW)
            or np.any(params > PARAM_HIGH)
        ):
            raise ConfigError(
                f"planner parameters must be in [{PARAM_LOW}, {PARAM_HIGH}], got {params.tolist()}"
            )
        self.params = params
        self.action = params_to_action(params).astype(np.float32)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        batch, single = check_observation_batch(obs)
        actions = np.broadcast_to(self.action, (batch.shape[0], 3)).copy()
        return actions[0] if single else actions

    def __repr__(self) -> str:
        rho0, sigma0, theta = self.params
        return f"FixedIFDSPlanner(rho0={rho0:g}, sigma0={sigma0:g}, theta={theta:g})"
