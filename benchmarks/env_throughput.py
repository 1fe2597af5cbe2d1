"""Env throughput: the batched vector env against a straightforward one-UAV implementation.

Prints one JSON line. ``batched_steps_per_s`` is env-steps per second of
``DeconflictionVectorEnv`` with 1024 envs in the 4-obstacle test scenario (full physics,
kinematic limits, rewards, metrics and autoreset, through the public ``step``);
``single_steps_per_s`` is the same equations for one UAV in plain NumPy with a Python loop
over obstacles (``skyshield.testing.reference``); ``ratio`` is their quotient, both measured in
this run. Each figure is the best of several repeats, to damp the noise of a shared machine.

    python benchmarks/env_throughput.py [--envs 1024] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from skyshield.envs import DeconflictionVectorEnv, get_scenario
from skyshield.testing.reference import ReferenceDeconfliction


def batched_steps_per_s(num_envs: int, steps: int, repeats: int) -> float:
    env = DeconflictionVectorEnv(num_envs, scenario="test")
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, num_envs, 3))
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for k in range(steps):
            env.step(actions[k])
        best = min(best, time.perf_counter() - start)
    return num_envs * steps / best


def single_steps_per_s(steps: int, repeats: int) -> float:
    scenario = get_scenario("test")
    ref = ReferenceDeconfliction(scenario)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 3))
    best = np.inf
    for _ in range(repeats):
        ref.reset(np.array(scenario.start), 0)
        start = time.perf_counter()
        for k in range(steps):
            ref.step(actions[k])
        best = min(best, time.perf_counter() - start)
    return steps / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    batched = batched_steps_per_s(args.envs, args.steps, args.repeats)
    single = single_steps_per_s(args.steps, args.repeats)
    print(
        json.dumps(
            {
                "benchmark": "env_throughput",
                "num_envs": args.envs,
                "num_obstacles": 4,
                "batched_steps_per_s": round(batched),
                "single_steps_per_s": round(single),
                "ratio": round(batched / single, 1),
                "targets": {"ratio": 200, "batched_steps_per_s": 1_000_000},
            }
        )
    )


if __name__ == "__main__":
    main()
