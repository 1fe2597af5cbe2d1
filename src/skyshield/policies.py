"""The policy protocols every layer shares, and the fixed-parameter planner.

* :class:`Policy`: ``predict`` — what rollouts, evaluation and the meta-policy call.
* :class:`Differentiable`: the torch networks behind a policy, on normalised observations —
  what a white-box attack differentiates through.
* :class:`DifferentiablePolicy`: both, plus a name and the action its critic values — an arm
  of the meta-policy (every :class:`~skyshield.agents.TrainedAgent`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from skyshield.envs.simulator import (
    ACT_DIM,
    OBS_DIM,
    PARAM_HIGH,
    PARAM_LOW,
    OnboardFeedback,
    params_to_action,
)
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


class StatefulPolicy(Policy, Protocol):
    """The stateful-policy protocol: every hook a rollout (:func:`skyshield.rollout.rollout`)
    calls on a policy that has it, in the order of one flight of ``B`` episodes. All are
    optional; :func:`policy_hooks` is the one place that looks them up.

    * ``reset(num_envs)`` — once, before the first step: a new batch of ``B`` episodes.
    * each step, before ``predict``: ``set_live(live)`` — the ``(B,)`` rows whose episode is
      still running (the others' actions are discarded); ``navigate(nav)`` — the step's
      :class:`~skyshield.envs.simulator.NavigationData` (computed only for a policy that
      has the hook: a shield);
    * ``predict(obs)`` — the actions (the :class:`Policy` protocol);
    * after ``predict``: ``command()`` — ``(B, 3)`` velocity commands that replace the
      flow field's where finite, or None (a shield's escape);
    * after the step: ``feedback(onboard, live)`` — the
      :class:`~skyshield.envs.simulator.OnboardFeedback` of the step just flown (computed
      only for a policy that has the hook: an adaptive meta-policy).

    Attributes read beside them: ``ignores_observation`` (an observation attack skips the
    policy), ``arms`` and ``next_arms(obs)`` (a switching policy: a white-box attack
    differentiates each row through its acting arm). A wrapper forwards them with
    :class:`PolicyWrapper`.
    """

    def reset(self, num_envs: int) -> None: ...

    def set_live(self, live: np.ndarray) -> None: ...


#: The per-step hooks whose data a rollout computes only for a policy that has them.
ROLLOUT_HOOKS = ("feedback", "navigate", "command")


@dataclass(frozen=True)
class PolicyHooks:
    """A policy's stateful-policy hooks (:class:`StatefulPolicy`), None where it has none."""

    reset: Callable[[int], None] | None
    set_live: Callable[[np.ndarray], None] | None
    navigate: Callable[[Any], None] | None
    command: Callable[[], np.ndarray | None] | None
    feedback: Callable[[OnboardFeedback, np.ndarray], None] | None


def policy_hooks(policy: Any) -> PolicyHooks:
    """The hooks ``policy`` has (the one place the protocol's optional methods are found)."""

    def hook(name: str) -> Any:
        found = getattr(policy, name, None)
        return found if callable(found) else None

    return PolicyHooks(*(hook(f.name) for f in fields(PolicyHooks)))


def forward_hooks(wrapper: Any, inner: Any, names: tuple[str, ...] = ROLLOUT_HOOKS) -> None:
    """Give ``wrapper`` each of ``inner``'s rollout hooks ``names`` it has, as is: a wrapper
    that only passes a hook on must not have it otherwise, so that the rollout computes a
    hook's data (the navigation data, the onboard feedback) only for a policy that reads it."""
    for name in names:
        hook = getattr(inner, name, None)
        if callable(hook):
            setattr(wrapper, name, hook)


class PolicyWrapper:
    """A policy around another (``self.policy``), as :class:`gymnasium.Wrapper` is around an
    env: ``reset`` and ``set_live`` are passed on (a subclass that keeps state of its own
    extends them and calls ``super()``), ``predict`` flies the inner policy, and the per-step
    hooks of :data:`FORWARDED` the inner policy has become the wrapper's own, as they are (a
    hook the inner policy lacks stays absent, so the rollout does not compute its data).

    :class:`~skyshield.attacks.AttackedPolicy`, :class:`~skyshield.safety.ShieldedPolicy`
    and the attack campaigns' phased policy are wrappers."""

    #: The per-step hooks taken over from the inner policy (a subclass that has its own
    #: ``navigate``, the shield, forwards fewer).
    FORWARDED: tuple[str, ...] = ROLLOUT_HOOKS

    def __init__(self, policy: Any) -> None:
        self.policy = policy
        self._inner = policy_hooks(policy)  # looked up once: set_live runs every step
        forward_hooks(self, policy, self.FORWARDED)

    def reset(self, num_envs: int) -> None:
        if self._inner.reset is not None:
            self._inner.reset(num_envs)

    def set_live(self, live: np.ndarray) -> None:
        if self._inner.set_live is not None:
            self._inner.set_live(live)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        return self.policy.predict(obs, deterministic)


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


class PolicyBlocks:
    """Several policies flown side by side in one batch: policy ``i`` acts on the ``i``-th
    block of ``block`` rows (``rollout(PolicyBlocks(ps, b), scenario, seeds * len(ps))`` flies
    every policy on the same ``b`` episodes). An attack on the blocks is one batched attack
    over all of them, which is what makes this worth doing: the attacks' small matrix
    products cost per call, not per row.

    It is a switching policy (:class:`~skyshield.attacks.base.SwitchingPolicy`) whose arms
    are every policy's own networks and every switching policy's arms (each once), so a
    white-box attacker differentiates each row through what acts on it, as when each policy
    is attacked alone; a block whose policy is neither differentiable nor switching has no
    arm (−1: a white-box attack leaves it alone, so give such a policy its own flight).
    ``reset``, ``set_live`` and the onboard ``feedback`` are passed to each policy for its
    block; a policy that reads the navigation data (a shield) must fly alone. Once every
    episode of a block has ended (``set_live``) its policy is no longer called, as its own
    rollout would have stopped there: a stateful policy (a meta-policy deciding for the
    finished episodes of its batch, a sampler carried to the next flight) ends each flight in
    the state it would have alone.
    """

    def __init__(self, policies: list[Any], block: int) -> None:
        if not policies or block < 1:
            raise ValueError("PolicyBlocks needs at least one policy and block ≥ 1")
        if any(policy_hooks(p).navigate is not None for p in policies):
            raise ValueError("a policy that reads the navigation data must fly alone")
        self.policies, self.block = list(policies), int(block)
        self._hooks = [policy_hooks(p) for p in self.policies]  # set_live runs every step
        self._live: np.ndarray | None = None
        self.arms: list[Any] = []
        self._arm_maps: list[np.ndarray] = []
        for policy in self.policies:
            own = getattr(policy, "arms", None)
            if own is not None and callable(getattr(policy, "next_arms", None)):
                self._arm_maps.append(np.array([self._arm(a) for a in own], dtype=np.int64))
            elif isinstance(policy, Differentiable) and not getattr(
                policy, "ignores_observation", False
            ):
                self._arm_maps.append(np.array([self._arm(policy)], dtype=np.int64))
            else:
                self._arm_maps.append(np.zeros(0, dtype=np.int64))
        if any(h.feedback is not None for h in self._hooks):
            self.feedback = self._feedback

    def _arm(self, net: Any) -> int:
        for k, arm in enumerate(self.arms):
            if arm is net:
                return k
        self.arms.append(net)
        return len(self.arms) - 1

    def blocks(self):
        """``(policy, rows)`` for every block."""
        for i, policy in enumerate(self.policies):
            yield policy, slice(i * self.block, (i + 1) * self.block)

    def split(self, values: Sequence[Any]) -> list[list[Any]]:
        """A rollout's per-row results (seed order) cut into one list per policy."""
        values = list(values)
        if len(values) != self.block * len(self.policies):
            raise ValueError(f"expected {self.block * len(self.policies)} rows, got {len(values)}")
        return [values[rows] for _, rows in self.blocks()]

    def _check(self, rows: int) -> None:
        if rows != self.block * len(self.policies):
            raise ValueError(
                f"PolicyBlocks of {len(self.policies)} × {self.block} rows got a batch of {rows}"
            )

    def reset(self, num_envs: int) -> None:
        self._check(num_envs)
        self._live = None
        for hooks in self._hooks:
            if hooks.reset is not None:
                hooks.reset(self.block)

    def set_live(self, live: np.ndarray) -> None:
        self._live = np.asarray(live, dtype=bool)
        for hooks, (_, rows) in zip(self._hooks, self.blocks(), strict=True):
            if hooks.set_live is not None:
                hooks.set_live(self._live[rows])

    def _flying(self, rows: slice, batch: int) -> bool:
        """Whether the block ``rows`` has an episode still running (as far as it is known)."""
        live = self._live
        return live is None or live.shape != (batch,) or bool(live[rows].any())

    def _feedback(self, onboard: OnboardFeedback, live: np.ndarray) -> None:
        for hooks, (_, rows) in zip(self._hooks, self.blocks(), strict=True):
            if hooks.feedback is not None:
                hooks.feedback(OnboardFeedback(*(x[rows] for x in onboard)), live[rows])

    def next_arms(self, obs: np.ndarray) -> np.ndarray:
        batch, _ = check_observation_batch(obs)
        self._check(batch.shape[0])
        out = np.full(batch.shape[0], -1, dtype=np.int64)
        for (policy, rows), arm_map in zip(self.blocks(), self._arm_maps, strict=True):
            if not arm_map.size or not self._flying(rows, batch.shape[0]):
                continue
            if callable(getattr(policy, "next_arms", None)):
                own = np.asarray(policy.next_arms(batch[rows]))
                out[rows] = np.where(own >= 0, arm_map[np.maximum(own, 0)], -1)
            else:
                finite = np.isfinite(batch[rows]).all(axis=1)
                out[rows] = np.where(finite, arm_map[0], -1)
        return out

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        batch, single = check_observation_batch(obs)
        self._check(batch.shape[0])
        actions = np.zeros((batch.shape[0], ACT_DIM))  # a finished block's are discarded
        for policy, rows in self.blocks():
            if self._flying(rows, batch.shape[0]):
                actions[rows] = policy.predict(batch[rows], deterministic)
        return actions[0] if single else actions

    def __repr__(self) -> str:
        return f"PolicyBlocks({len(self.policies)} policies × {self.block} rows)"
