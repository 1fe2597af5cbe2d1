"""Learning agents. So far: the shared building blocks of the off-policy core."""

from skyshield.agents.buffer import ReplayBuffer, Transitions
from skyshield.agents.networks import Actor, Critic, mlp
from skyshield.agents.normalizer import RunningNormalizer

__all__ = ["Actor", "Critic", "ReplayBuffer", "RunningNormalizer", "Transitions", "mlp"]
