"""A preallocated replay buffer fed by a vector env, sampled as a NamedTuple of tensors."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Transitions(NamedTuple):
    """A batch of transitions; ``terminated`` is 1.0 where the episode ended at the goal.

    Truncated episodes are stored with ``terminated = 0`` and their true final observation,
    so the critic bootstraps through the time limit (the step limit is not part of the state).
    """

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


class ReplayBuffer:
    """A ring buffer of ``capacity`` transitions, float32 throughout.

    Args:
        capacity: maximum number of transitions kept; the oldest are overwritten.
        obs_dim, act_dim: sizes of one observation and one action.
    """

    def __init__(self, capacity: int, obs_dim: int, act_dim: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be ≥ 1, got {capacity}")
        self.capacity = int(capacity)
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros((capacity, act_dim), dtype=np.float32)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.terminated = np.zeros(capacity, dtype=np.float32)
        self.position = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, actions, rewards, next_obs, terminated) -> None:
        """Append a batch of ``B`` transitions (one per env of a vector env)."""
        obs = np.asarray(obs, dtype=np.float32).reshape(-1, self.obs.shape[1])
        b = obs.shape[0]
        if b > self.capacity:
            raise ValueError(f"batch of {b} transitions exceeds the capacity {self.capacity}")
        rows = (self.position + np.arange(b)) % self.capacity
        self.obs[rows] = obs
        self.actions[rows] = np.asarray(actions, dtype=np.float32).reshape(b, -1)
        self.rewards[rows] = np.asarray(rewards, dtype=np.float32).reshape(b)
        self.next_obs[rows] = np.asarray(next_obs, dtype=np.float32).reshape(b, -1)
        self.terminated[rows] = np.asarray(terminated, dtype=np.float32).reshape(b)
        self.position = int((self.position + b) % self.capacity)
        self.size = min(self.size + b, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> Transitions:
        """``batch_size`` transitions drawn uniformly with replacement using ``rng``."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        rows = rng.integers(0, self.size, size=batch_size)
        return Transitions(*(torch.from_numpy(a[rows]) for a in
                             (self.obs, self.actions, self.rewards, self.next_obs,
                              self.terminated)))

    def state_dict(self) -> dict[str, np.ndarray]:
        """The filled part of the buffer, in insertion order (oldest first)."""
        order = (np.arange(self.size) + (self.position if self.size == self.capacity else 0)) \
            % self.capacity
        return {name: getattr(self, name)[order] for name in
                ("obs", "actions", "rewards", "next_obs", "terminated")}

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        """Refill from :meth:`state_dict` output (keeps the newest ``capacity`` rows)."""
        self.position, self.size = 0, 0
        keep = slice(-self.capacity, None)
        self.add(state["obs"][keep], state["actions"][keep], state["rewards"][keep],
                 state["next_obs"][keep], state["terminated"][keep])
