"""The policy protocols every layer shares, and the fixed-parameter planner.

* :class:`Policy`: ``predict`` — what rollouts, evaluation and the meta-policy call.
* :class:`Differentiable`: the torch networks behind a policy, on normalised observations —
  what a white-box attack differentiates through.
* :class:`DifferentiablePolicy`: both, plus a name and the action its critic values — an arm
  of the meta-policy (every :class:`~skyshield.agents.TrainedAgent`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from skyshield.envs.simulator import ACT_DIM, OBS_DIM, PARAM_HIGH, PARAM_LOW, params_to_action
from skyshield.errors import ConfigError

if TYPE_CHECKING:
    from torch import Tensor


@runtime_checkable
class Policy(Protocol):
    """Anything that maps observations to actions.

    ``predict`` takes one observation ``(9,)`` or a batch ``(B, 9)`` and returns actions of
    the same leading shape, ``(3,)`` or ``(B, 3)``, in the env's normalised action space
    [−1, 1]³. Rollouts, attacks, evaluation and the meta-policy only ever call this.
    """

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray: ...


@runtime_checkable
class Differentiable(Protocol):
    """Torch networks on normalised observations ``z = normalize(obs)``.

    ``actor(z)`` is the action μ(z) ∈ [−1, 1]³, ``critic(z, a)`` the value Q(z, a), and
    ``obs_std`` the size of one normalised unit in raw units (``(9,)``), in which the
    attacks' ε is measured.
    """

    def normalize(self, obs: Tensor) -> Tensor: ...

    @property
    def obs_std(self) -> Tensor: ...

    @property
    def actor(self) -> Callable[[Tensor], Tensor]: ...

    @property
    def critic(self) -> Callable[[Tensor, Tensor], Tensor]: ...


@runtime_checkable
class DifferentiablePolicy(Differentiable, Policy, Protocol):
    """A named policy with its networks: an arm of the meta-policy.

    ``mixed_action(z)`` is the action its critic was trained to value (``(1−α)μ + αν`` for an
    action-robust member, eq D5; μ otherwise), used by the value-shift estimate (eq 15).
    """

    @property
    def name(self) -> str: ...

    def mixed_action(self, z: Tensor) -> Tensor: ...


#: Optional per-step hooks a rollout calls on a policy that has them (``skyshield.rollout``).
ROLLOUT_HOOKS = ("feedback", "navigate")


def forward_hooks(wrapper: Any, inner: Any, names: tuple[str, ...] = ROLLOUT_HOOKS) -> None:
    """Give ``wrapper`` each of ``inner``'s rollout hooks ``names`` it has, as is: a wrapper
    that only passes a hook on must not have it otherwise, so that the rollout computes a
    hook's data (the navigation data, the onboard feedback) only for a policy that reads it."""
    for name in names:
        hook = getattr(inner, name, None)
        if callable(hook):
            setattr(wrapper, name, hook)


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
        actions = np.broadcast_to(self.action, (batch.shape[0], ACT_DIM)).copy()
        return actions[0] if single else actions

    def __repr__(self) -> str:
        rho0, sigma0, theta = self.params
        return f"FixedIFDSPlanner(rho0={rho0:g}, sigma0={sigma0:g}, theta={theta:g})"
