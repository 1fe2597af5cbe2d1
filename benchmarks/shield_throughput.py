"""The run-time assurance shield: its monitor compiled against the NumPy reference.

A shielded rollout — a fixed constant-action policy (the weakest repulsion, so that the
monitor breaches and the recovery and its 27 candidates run too) behind ``ShieldedPolicy`` at
its defaults — of ``--episodes`` test-scenario episodes in one batch, flown with the compiled
monitor (``ShieldConfig(compiled=True)``, the default) and with the NumPy reference
(``compiled=False``), in the same run, plus the unshielded rollout for scale and one UAV's
decision (the latency a single vehicle sees). The two monitors agree to float rounding, so
they take the same decisions bar a prediction within 1e-6 of a threshold: the line reports
the largest difference of an episode's reward between them. Best of ``--repeats`` runs each.

Prints one JSON line: reference_s, compiled_s, speedup, unshielded_s, max_reward_difference,
decision_b1_reference_ms, decision_b1_compiled_ms, decision_b1_speedup.

    python benchmarks/shield_throughput.py [--episodes 100] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from skyshield.envs.simulator import DeconflictionSim
from skyshield.rollout import rollout
from skyshield.safety import ShieldConfig, ShieldedPolicy


class WeakRepulsion:
    """The weakest repulsion and tangential flow: the shield has work to do."""

    def predict(self, obs, deterministic=True):
        return np.tile(np.array([-1.0, -1.0, 0.0]), (np.atleast_2d(obs).shape[0], 1))


def best_of(fn, repeats: int) -> tuple[float, object]:
    best, result = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def decision_ms(compiled: bool, repeats: int = 50) -> float:
    """One UAV's shielded decision, 40 steps into a test episode (the encounter region)."""
    sim = DeconflictionSim.from_options("test", 1)
    sim.reset(np.ones(1, dtype=bool), [np.random.default_rng(0)])
    for _ in range(40):
        sim.step(np.zeros((1, 3)))
    shield = ShieldedPolicy(WeakRepulsion(), ShieldConfig(compiled=compiled))
    shield.reset(1)
    obs = sim.observe()

    def step():
        shield.navigate(sim.navigation())
        shield.predict(obs)

    for _ in range(3):
        step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    seeds = list(range(args.episodes))

    def fly(compiled: bool):
        policy = ShieldedPolicy(WeakRepulsion(), ShieldConfig(compiled=compiled))
        return [r.total_reward for r in rollout(policy, "test", seeds)[0]]

    fly(True)  # load (or compile) the kernel once
    compiled_s, compiled = best_of(lambda: fly(True), args.repeats)
    reference_s, reference = best_of(lambda: fly(False), args.repeats)
    unshielded_s, _ = best_of(lambda: rollout(WeakRepulsion(), "test", seeds), args.repeats)
    b1_reference, b1_compiled = decision_ms(False), decision_ms(True)
    print(
        json.dumps(
            {
                "episodes": args.episodes,
                "reference_s": round(reference_s, 2),
                "compiled_s": round(compiled_s, 2),
                "speedup": round(reference_s / compiled_s, 2),
                "unshielded_s": round(unshielded_s, 3),
                "max_reward_difference": float(np.max(np.abs(np.subtract(compiled, reference)))),
                "decision_b1_reference_ms": round(b1_reference, 2),
                "decision_b1_compiled_ms": round(b1_compiled, 2),
                "decision_b1_speedup": round(b1_reference / b1_compiled, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
