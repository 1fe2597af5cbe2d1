"""A user-written observation attack, evaluated against a trained agent in a few lines.

    python examples/custom_attack.py [AGENT_DIR]

Without an agent directory it trains a tiny DDPG first (seconds, the smoke preset).

Hiding the goal's distance can *raise* the reward of that tiny agent: trained for seconds,
its actions are close to arbitrary, and the scaled goal vector happens to move them toward
IFDS parameters that score better (20 test episodes: clean −77.3, ε = 9 −66.9). An
attack is judged on the agents one deploys: on the committed paper-preset DDPG
(``python examples/custom_attack.py models/paper-3seeds/seed0/ensemble/ddpg-seed0``) the
reward falls with ε (clean −55.4, ε = 9 −61.8).
"""

import sys

import numpy as np

from skyshield.agents import TrainedAgent, make_spec, train
from skyshield.attacks import AttackedPolicy, ObservationAttack
from skyshield.config import PRESETS
from skyshield.rollout import rollout


class GoalBlindness(ObservationAttack):
    """Hides how far the goal is: scales the goal vector (obs[0:3]) toward zero by ε/10."""

    name = "goal-blindness"
    white_box = False  # needs no gradients, only the observations

    def perturb(self, obs, target=None):
        out = np.array(obs, dtype=np.float64)
        out[:, :3] *= max(0.0, 1.0 - self.eps / 10)
        return out


if __name__ == "__main__":
    if len(sys.argv) > 1:
        agent = TrainedAgent.load(sys.argv[1])
    else:
        (result,) = train([make_spec("ddpg", 0)], PRESETS["smoke"])
        agent = result.agent
    seeds = range(20)
    for label, policy in [
        ("clean", agent),
        *((f"eps={e}", AttackedPolicy(agent, GoalBlindness(e))) for e in (2.0, 5.0, 9.0)),
    ]:
        episodes, _ = rollout(policy, "test", seeds)
        print(
            f"{label:>8}: mean reward {np.mean([e.total_reward for e in episodes]):7.2f}, "
            f"conflict-free {sum(e.conflict_free for e in episodes)}/20, "
            f"goal reached {sum(e.reached_goal for e in episodes)}/20"
        )
