"""A trained agent as a :class:`~skyshield.policies.Policy`, saved and loaded without pickle.

``TrainedAgent.load(DIR)`` reads ``DIR/agent.json`` and the ``DIR/agent-<hash>.safetensors``
that it names. It acts with its agent network μ (the adversary is a training device; it is
kept for the value-shift estimates of the meta-policy, eq 17). The actor and critic are
ordinary ``torch.nn`` modules on *normalised* observations, so white-box attacks can
differentiate through them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from skyshield.agents.algorithms import ALGORITHMS, MemberSpec
from skyshield.agents.checkpoint import expect_shape, read_checkpoint, write_checkpoint
from skyshield.agents.normalizer import RunningNormalizer, standardize
from skyshield.config import TrainConfig
from skyshield.envs.simulator import ACT_DIM, OBS_DIM
from skyshield.errors import CheckpointError, ConfigError
from skyshield.networks import Actor, Critic, actor_actions
from skyshield.policies import check_observation_batch

AGENT_FILE = "agent"
AGENT_FORMAT = "skyshield-agent"


class TrainedAgent:
    """One trained member: agent μ, adversary ν (if α > 0), critic Q and normaliser.

    Args:
        spec: algorithm, α, seed and name.
        config: the training config (network widths among others).
        actor, adversary, critic: networks on normalised observations.
        normalizer: the observation statistics seen in training.
        progress: training counters recorded with the weights.
    """

    def __init__(
        self,
        spec: MemberSpec,
        config: TrainConfig,
        actor: Actor,
        adversary: Actor | None,
        critic: Critic,
        normalizer: RunningNormalizer,
        progress: dict[str, Any] | None = None,
    ) -> None:
        self.spec, self.config = spec, config
        self.actor, self.adversary, self.critic = actor, adversary, critic
        for module in (actor, adversary, critic):
            if module is not None:
                module.eval().requires_grad_(False)
        self.normalizer = normalizer
        self.progress = dict(progress or {})
        self._mean, self._std = normalizer.tensors()

    @property
    def alpha(self) -> float:
        return self.spec.alpha

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def obs_mean(self) -> torch.Tensor:
        """Per-dimension mean of the normaliser (float32)."""
        return self._mean

    @property
    def obs_std(self) -> torch.Tensor:
        """Per-dimension std of the normaliser: one normalised unit in raw units."""
        return self._std

    def normalize(self, obs: torch.Tensor) -> torch.Tensor:
        """Raw ``(…, 9)`` observations to the network's normalised, clipped inputs."""
        return standardize(obs, self._mean, self._std, self.normalizer.clip)

    def mixed_action(self, z: torch.Tensor) -> torch.Tensor:
        """``(1−α)μ(z) + αν(z)`` on normalised observations (eq D5; μ alone if α = 0)."""
        mu = self.actor(z)
        if self.adversary is None or self.alpha == 0.0:
            return mu
        return (1.0 - self.alpha) * mu + self.alpha * self.adversary(z)

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions of the agent network μ for ``(9,)`` or ``(B, 9)`` raw observations.

        Raises:
            ValueError: for non-finite observations (a learned policy has no defined action
                there; the meta-policy falls back safely instead).
        """
        batch, single = check_observation_batch(obs)
        if not np.isfinite(batch).all():
            raise ValueError("observations contain NaN or inf; a trained agent cannot act on them")
        with torch.no_grad():
            z = self.normalize(torch.from_numpy(batch).float())
        action = actor_actions(self.actor, z).numpy().astype(np.float64)
        return action[0] if single else action

    def __repr__(self) -> str:
        return (
            f"TrainedAgent({self.spec.name!r}, algorithm={self.spec.algorithm!r}, "
            f"alpha={self.alpha:g}, seed={self.spec.seed})"
        )

    # ------------------------------------------------------------------ files
    def save(self, directory: str | Path) -> Path:
        """Write ``agent.json`` and ``agent-<hash>.safetensors`` into ``directory`` atomically."""
        tensors = {f"actor.{k}": v for k, v in self.actor.state_dict().items()}
        tensors.update({f"critic.{k}": v for k, v in self.critic.state_dict().items()})
        if self.adversary is not None:
            tensors.update({f"adversary.{k}": v for k, v in self.adversary.state_dict().items()})
        norm = self.normalizer
        meta = {
            "spec": self.spec.to_dict(),
            "config": self.config.to_dict(),
            "obs_dim": OBS_DIM,
            "act_dim": ACT_DIM,
            "normalizer": {
                "mean": norm.mean.tolist(),
                "var": norm.var.tolist(),
                "count": float(norm.count),
                "clip": norm.clip,
                "eps": norm.eps,
            },
            "progress": self.progress,
        }
        return write_checkpoint(Path(directory) / AGENT_FILE, AGENT_FORMAT, tensors, meta)

    @classmethod
    def load(cls, directory: str | Path) -> TrainedAgent:
        """Read an agent written by :meth:`save` (CheckpointError on any problem)."""
        directory = Path(directory)
        if directory.is_file():
            raise CheckpointError(
                f"'{directory}' is a file; an agent is a directory (the one holding "
                f"{AGENT_FILE}.json)"
            )
        if not directory.is_dir():
            raise CheckpointError(f"agent directory '{directory}' does not exist")
        meta, tensors = read_checkpoint(directory / AGENT_FILE, AGENT_FORMAT)
        where = f"agent '{directory}'"
        try:
            raw_spec = meta["spec"]
            spec = MemberSpec(
                str(raw_spec["algorithm"]),
                float(raw_spec["alpha"]),
                int(raw_spec["seed"]),
                str(raw_spec["name"]),
            )
            if spec.algorithm not in ALGORITHMS:
                raise CheckpointError(f"{where}: unknown algorithm {spec.algorithm!r}")
            config = TrainConfig.from_dict(meta["config"], where=f"{where} config")
            if (meta["obs_dim"], meta["act_dim"]) != (OBS_DIM, ACT_DIM):
                raise CheckpointError(
                    f"{where}: made for observations/actions of size "
                    f"{meta['obs_dim']}/{meta['act_dim']}, not "
                    f"{OBS_DIM}/{ACT_DIM}"
                )
            n = meta["normalizer"]
            normalizer = RunningNormalizer(OBS_DIM, clip=float(n["clip"]), eps=float(n["eps"]))
            normalizer.load_state_dict(
                {
                    "mean": np.asarray(n["mean"], float),
                    "var": np.asarray(n["var"], float),
                    "count": np.asarray(n["count"], float),
                }
            )
            progress = dict(meta.get("progress", {}))
        except CheckpointError:
            raise
        except (KeyError, TypeError, ValueError, ConfigError) as exc:
            raise CheckpointError(f"{where}: bad metadata ({exc})") from None
        actor = Actor(OBS_DIM, ACT_DIM, config.hidden)
        critic = Critic(OBS_DIM, ACT_DIM, config.hidden)
        adversary = Actor(OBS_DIM, ACT_DIM, config.hidden) if spec.alpha > 0 else None
        for prefix, module in (("actor", actor), ("critic", critic), ("adversary", adversary)):
            if module is not None:
                load_module(module, tensors, prefix, where)
        return cls(spec, config, actor, adversary, critic, normalizer, progress)


def load_module(
    module: torch.nn.Module, tensors: dict[str, torch.Tensor], prefix: str, where: str
) -> None:
    """Fill ``module`` from ``tensors[prefix.*]`` after checking every name and shape."""
    expected = module.state_dict()
    state = {
        k: expect_shape(tensors, f"{prefix}.{k}", tuple(v.shape), where)
        for k, v in expected.items()
    }
    module.load_state_dict(state)


def member_modules(population, member: int) -> tuple[Actor, Actor | None, Critic]:
    """Member ``member`` of a :class:`~skyshield.agents.population.Population` as modules."""
    hidden = population.config.hidden
    actor, critic = Actor(OBS_DIM, ACT_DIM, hidden), Critic(OBS_DIM, ACT_DIM, hidden)
    adversary = Actor(OBS_DIM, ACT_DIM, hidden) if population.specs[member].alpha > 0 else None
    pairs = [(actor.net, population.actor), (critic.net, population.critic)]
    if adversary is not None:
        pairs.append((adversary.net, population.adversary))
    with torch.no_grad():
        for net, stacked in pairs:
            linears = [m for m in net if isinstance(m, torch.nn.Linear)]
            for i, linear in enumerate(linears):
                linear.weight.copy_(stacked.params[2 * i][member].T)
                linear.bias.copy_(stacked.params[2 * i + 1][member, 0])
    return actor, adversary, critic


def member_agent(population, member: int, progress: dict[str, Any] | None = None) -> TrainedAgent:
    """Member ``member`` of a population as a :class:`TrainedAgent` (copies of its weights)."""
    actor, adversary, critic = member_modules(population, member)
    return TrainedAgent(
        population.specs[member],
        population.config,
        actor,
        adversary,
        critic,
        population.normalizer.member(member),
        progress,
    )
