"""Learning agents: one off-policy core for DDPG, AR-DDPG (SGLD), PR-MDP, NR-MDP and AdvDDPG.

See ``docs/agents.md``. The entry points::

    spec = make_spec("ar-ddpg", seed=0, alpha=0.2)
    (result,) = train([spec], resolve_config("demo"), ["runs/ar"])
    agent = TrainedAgent.load("runs/ar")    # a Policy
"""

from skyshield.agents.algorithms import ALGORITHMS, MemberSpec, make_spec
from skyshield.agents.buffer import ReplayBuffer, Transitions
from skyshield.agents.ensemble import build_ensemble, entropy_gap, load_ensemble, reward_entropy
from skyshield.agents.normalizer import RunningNormalizer
from skyshield.agents.policy import TrainedAgent
from skyshield.agents.population import Population
from skyshield.agents.trainer import Callback, TrainResult, train
from skyshield.networks import Actor, Critic, mlp

__all__ = [
    "ALGORITHMS",
    "Actor",
    "Callback",
    "Critic",
    "MemberSpec",
    "Population",
    "ReplayBuffer",
    "RunningNormalizer",
    "TrainResult",
    "TrainedAgent",
    "Transitions",
    "build_ensemble",
    "entropy_gap",
    "load_ensemble",
    "make_spec",
    "mlp",
    "reward_entropy",
    "train",
]
