"""The attack interface: observation attacks wrap a policy, sensor attacks wrap the env.

An **observation attack** maps a batch of clean observations to perturbed ones::

    class MyAttack(ObservationAttack):
        white_box = False
        def perturb(self, obs, target=None):
            return obs + 0.1                      # (B, 9) -> (B, 9)

    rollout(AttackedPolicy(policy, MyAttack(eps=1.0)), "test", seeds)

``AttackedPolicy`` feeds the perturbed observations to any :class:`~skyshield.policies.Policy`
without changing the policy or the env. White-box attacks (``white_box = True``) also get a
*target*: a :class:`~skyshield.policies.Differentiable` (``normalize``, ``obs_std``,
``actor``, ``critic`` on normalised observations; every
:class:`~skyshield.agents.TrainedAgent`). By default the target is the attacked policy itself
(white-box); a switching policy
(:class:`SwitchingPolicy`, the meta-policy) is attacked at each step through the member that
acts at that step, and a policy that ignores its observation (the planner) is left alone.
Give a ``target`` to attack through a surrogate instead, e.g. the DDPG reference (the paper's
grey-box threat, Appendix F).

ε is in **normalised observation units** of the target (per-dimension running std), so a
perturbation ``δ`` with ``‖δ‖∞ ≤ ε`` in those units is ``δ·std`` in metres. A **sensor
attack** (GNSS spoofing) is a :class:`~skyshield.envs.simulator.NavigationSensor` passed to
the env or the rollout (``sensor=``); it is black-box.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Sequence
from typing import Any, Protocol, cast, runtime_checkable

import numpy as np
import torch

from skyshield.errors import ConfigError
from skyshield.policies import (
    Differentiable,
    Policy,
    PolicyWrapper,
    check_observation_batch,
)


@runtime_checkable
class SwitchingPolicy(Protocol):
    """A policy that acts through one of its ``arms`` per env (the meta-policy).

    ``next_arms(obs)`` returns, for each row of the batch it is about to be given, the index
    of the arm that will act on it (−1 for rows it will not pass to an arm), taking any
    decision due at this step first: a white-box attacker that knows the switcher's choice.
    """

    arms: list

    def next_arms(self, obs: np.ndarray) -> np.ndarray: ...

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray: ...


class ObservationAttack:
    """Base class of observation attacks; subclasses implement :meth:`perturb`.

    Args:
        eps: L∞ budget in normalised observation units (≥ 0).
        seed: seed of the attack's own random generator (random starts, noise).
    """

    name = "attack"
    white_box = True

    def __init__(self, eps: float, seed: int = 0) -> None:
        if not (isinstance(eps, int | float) and math.isfinite(eps) and eps >= 0):
            raise ConfigError(f"attack eps must be a finite number ≥ 0, got {eps!r}")
        self.eps = float(eps)
        self.seed = int(seed)
        self.torch_rng = torch.Generator().manual_seed(int(seed))

    @functools.cached_property
    def rng(self) -> np.random.Generator:
        """The attack's NumPy generator, seeded with ``seed`` (made at first use: the
        gradient attacks draw from ``torch_rng`` only, and the online meta-policy makes one
        attack per decision)."""
        return np.random.default_rng(self.seed)

    def perturb(self, obs: np.ndarray, target: Differentiable | None = None) -> np.ndarray:
        """Perturbed copies of raw observations ``obs`` ``(B, 9)``."""
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(eps={self.eps:g})"


class PerRowTargets:
    """Several white-box targets, one per row of a batch: the acting members of a switching
    policy. ``select(index)`` gives the :class:`Differentiable` in which row ``i`` is
    normalised with, and differentiated through, ``targets[index[i]]``; the gradient attacks
    do all rows in one batched pass (:func:`~skyshield.attacks.actor_loss_gradient`)."""

    def __init__(self, targets: Sequence[Differentiable]) -> None:
        self.targets = list(targets)
        self.index = torch.zeros(0, dtype=torch.long)
        self._stds = torch.stack([t.obs_std for t in self.targets])
        # The gradient code's cache (the targets' stacked weights), shared by every view
        # that select() makes.
        self.cache: dict[str, Any] = {}

    def select(self, index: np.ndarray) -> PerRowTargets:
        view = copy.copy(self)
        view.index = torch.as_tensor(np.asarray(index, dtype=np.int64))
        return view

    def groups(self):
        """``(k, rows)`` for every target present in the batch."""
        for k in torch.unique(self.index).tolist():
            yield int(k), self.index == k

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        out = torch.empty_like(obs)
        for k, rows in self.groups():
            out[rows] = self.targets[k].normalize(obs[rows])
        return out

    @property
    def obs_std(self) -> torch.Tensor:
        return self._stds[self.index]

    @property
    def actor(self):
        return lambda z: self._per_row(z, lambda t, x: t.actor(x))

    @property
    def critic(self):
        return lambda z, a: self._per_row(
            torch.cat([z, a], dim=-1), lambda t, x: t.critic(x[:, : z.shape[1]], x[:, z.shape[1] :])
        )

    def _per_row(self, x, fn):
        parts = {k: fn(self.targets[k], x[rows]) for k, rows in self.groups()}
        first = next(iter(parts.values()))
        out = first.new_empty((x.shape[0], *first.shape[1:]))
        for k, rows in self.groups():
            out[rows] = parts[k]
        return out


def normalised_delta_to_raw(
    target: Differentiable, obs: np.ndarray, delta: torch.Tensor
) -> np.ndarray:
    """Raw observations ``obs + δ·std`` for a perturbation ``δ`` in normalised units."""
    return obs + (delta.detach() * target.obs_std).numpy().astype(np.float64)


class AttackedPolicy(PolicyWrapper):
    """``policy`` flying on observations perturbed by ``attack`` (a policy wrapper).

    Args:
        policy: any policy.
        attack: the observation attack.
        target: the white-box target (default: ``policy`` if it has a critic; for a
            :class:`SwitchingPolicy`, the arm acting at each step).
    """

    def __init__(
        self, policy: Policy, attack: ObservationAttack, target: Differentiable | None = None
    ) -> None:
        # The onboard feedback and the navigation data are passed on untouched: they come
        # from the navigation channel, which an observation attack does not reach (§8).
        super().__init__(policy)
        self.attack = attack
        self.ignored = bool(getattr(policy, "ignores_observation", False))
        self.through_acting_arm = (
            target is None and attack.white_box and isinstance(policy, SwitchingPolicy)
        )
        if target is None and attack.white_box and not self.ignored and not self.through_acting_arm:
            if not isinstance(policy, Differentiable):
                raise ConfigError(
                    f"{attack!r} is white-box: {policy!r} has no actor/critic; "
                    "give a surrogate target (e.g. the DDPG reference)"
                )
            target = policy
        self.target = target
        self._arms: PerRowTargets | None = None
        self._live: np.ndarray | None = None

    def reset(self, num_envs: int) -> None:
        super().reset(num_envs)
        self._live = None

    def set_live(self, live: np.ndarray) -> None:
        """The rows whose episode is still running (the rollout's hook): the next
        ``predict`` perturbs only those; the others' actions are discarded by the caller.
        Passed on to the policy if it takes it."""
        self._live = np.asarray(live, dtype=bool)
        super().set_live(self._live)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        batch, single = check_observation_batch(obs)
        if self.ignored:  # no perturbation can change its action
            return self.policy.predict(obs, deterministic)
        finite = np.isfinite(batch).all(axis=1)
        if self._live is not None and self._live.shape == finite.shape:
            finite &= self._live
        perturbed = batch.copy()
        if self.through_acting_arm:
            switcher = cast(SwitchingPolicy, self.policy)  # checked in __init__
            arms = np.asarray(switcher.next_arms(batch))
            rows = finite & (arms >= 0)
            if rows.any():
                if self._arms is None or self._arms.targets != list(switcher.arms):
                    self._arms = PerRowTargets(switcher.arms)
                perturbed[rows] = self.attack.perturb(batch[rows], self._arms.select(arms[rows]))
        elif finite.any():
            perturbed[finite] = self.attack.perturb(batch[finite], self.target)
        action = self.policy.predict(perturbed, deterministic)
        return action[0] if single else action

    def __repr__(self) -> str:
        return f"{self.policy!r} under {self.attack!r}"
