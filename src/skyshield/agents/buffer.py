"""Preallocated replay buffers for a population of agents, sampled as tensors.

Member ``p`` of a population owns slice ``p`` of every array; members fill and sample their
own slices only (with their own random generators), so a member's data never depends on the
others. A single agent is ``members = 1``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

FIELDS = ("obs", "actions", "rewards", "next_obs", "terminated")
#: The extra field of a constrained learner's buffer: the step's safety cost.
COST_FIELD = "costs"


class Transitions(NamedTuple):
    """A batch of transitions, ``(P, N, …)``; ``terminated`` is 1.0 where the goal was reached.

    Truncated episodes are stored with ``terminated = 0`` and their true final observation,
    so the critic bootstraps through the time limit (the step limit is not part of the state).
    ``costs`` (the steps' safety costs) only from a buffer that keeps them.
    """

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    costs: torch.Tensor | None = None


class ReplayBuffer:
    """One ring buffer of ``capacity`` transitions per member, float32 throughout.

    Args:
        capacity: transitions kept per member; the oldest are overwritten.
        obs_dim, act_dim: sizes of one observation and one action.
        members: number of agents ``P``.
        costs: also keep each transition's safety cost (constrained learners).
    """

    def __init__(
        self, capacity: int, obs_dim: int, act_dim: int, members: int = 1, costs: bool = False
    ) -> None:
        if capacity < 1 or members < 1:
            raise ValueError(f"capacity and members must be ≥ 1, got {capacity}, {members}")
        self.capacity, self.members = int(capacity), int(members)
        p = self.members
        self.obs = np.zeros((p, capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((p, capacity, act_dim), dtype=np.float32)
        self.rewards = np.zeros((p, capacity), dtype=np.float32)
        self.next_obs = np.zeros((p, capacity, obs_dim), dtype=np.float32)
        self.terminated = np.zeros((p, capacity), dtype=np.float32)
        self.fields = (*FIELDS, COST_FIELD) if costs else FIELDS
        if costs:
            self.costs = np.zeros((p, capacity), dtype=np.float32)
        self.position = np.zeros(p, dtype=np.int64)
        self.size = np.zeros(p, dtype=np.int64)

    def add(
        self,
        obs,
        actions,
        rewards,
        next_obs,
        terminated,
        mask: np.ndarray | None = None,
        costs=None,
    ) -> None:
        """Append ``E`` transitions per member (arrays shaped ``(P, E, …)``) where ``mask``;
        ``costs`` is required by a buffer that keeps them, and refused by one that does not."""
        if (costs is None) != (COST_FIELD not in self.fields):
            raise ValueError(
                "this buffer keeps costs: pass them"
                if costs is None
                else "this buffer keeps no costs"
            )
        obs = np.asarray(obs, dtype=np.float32)
        p, e = obs.shape[:2]
        if p != self.members:
            raise ValueError(f"expected transitions for {self.members} members, got {p}")
        if e > self.capacity:
            raise ValueError(f"batch of {e} transitions exceeds the capacity {self.capacity}")
        members = np.arange(p) if mask is None else np.flatnonzero(mask)
        if members.size == 0:
            return
        rows = (self.position[members, None] + np.arange(e)) % self.capacity  # (M, E)
        m = members[:, None]
        self.obs[m, rows] = obs[members]
        self.actions[m, rows] = np.asarray(actions, dtype=np.float32)[members]
        self.rewards[m, rows] = np.asarray(rewards, dtype=np.float32)[members]
        self.next_obs[m, rows] = np.asarray(next_obs, dtype=np.float32)[members]
        self.terminated[m, rows] = np.asarray(terminated, dtype=np.float32)[members]
        if costs is not None:
            self.costs[m, rows] = np.asarray(costs, dtype=np.float32)[members]
        self.position[members] = (self.position[members] + e) % self.capacity
        self.size[members] = np.minimum(self.size[members] + e, self.capacity)

    def sample(
        self, batch_size: int, rngs: Sequence[np.random.Generator], mask: np.ndarray | None = None
    ) -> Transitions:
        """``batch_size`` transitions per member, uniform with replacement, member ``p``
        drawing from ``rngs[p]``. Members outside ``mask`` draw nothing (their generators do
        not advance) and get row 0 repeated; so do members with an empty buffer."""
        rows = np.zeros((self.members, batch_size), dtype=np.int64)
        for p, (rng, n) in enumerate(zip(rngs, self.size, strict=True)):
            if (mask is None or mask[p]) and n > 0:
                rows[p] = rng.integers(0, int(n), size=batch_size)
        m = np.arange(self.members)[:, None]
        return Transitions(*(torch.from_numpy(getattr(self, f)[m, rows]) for f in self.fields))

    def member_state(self, member: int) -> dict[str, np.ndarray]:
        """Member ``member``'s filled slots in storage order, and its write position."""
        n = int(self.size[member])
        state = {f: getattr(self, f)[member, :n] for f in self.fields}
        state["position"] = np.array([self.position[member]], dtype=np.int64)
        return state

    def load_member_state(self, member: int, state: dict[str, np.ndarray]) -> None:
        """Refill member ``member`` from :meth:`member_state` output: the same slots and
        write position, so sampling continues exactly as it would have.

        Raises:
            ValueError: the state does not fit this buffer.
        """
        n = len(state["rewards"])
        position = (
            int(np.asarray(state["position"]).reshape(-1)[0])
            if "position" in state
            else n % self.capacity
        )
        full = n == self.capacity
        if n > self.capacity or (full and not 0 <= position < n) or (not full and position != n):
            raise ValueError(
                f"replay state of {n} transitions at position {position} does "
                f"not fit a buffer of capacity {self.capacity}"
            )
        for f in self.fields:
            if f not in state:
                raise ValueError(f"replay state has no {f!r} field")
            if len(state[f]) != n:
                raise ValueError(f"replay field {f!r} has {len(state[f])} rows, expected {n}")
            getattr(self, f)[member, :n] = np.asarray(state[f])
        self.size[member] = n
        self.position[member] = position
