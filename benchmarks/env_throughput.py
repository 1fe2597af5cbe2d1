"""Env throughput: the batched vector env against a straightforward one-UAV implementation.

Prints one JSON line. ``batched_steps_per_s`` is env-steps per second of
``DeconflictionVectorEnv`` with 1024 envs in the 4-obstacle test scenario (full physics,
kinematic limits, rewards, metrics and autoreset, through the public ``step``), on its
compiled kernels (:mod:`skyshield.envs.ifds_jit`); ``numpy_steps_per_s`` is the same env on
the NumPy reference kernel (inside ``ifds_jit.disabled()``), and ``compiled_over_numpy`` their
quotient; ``single_steps_per_s`` is the same equations for one UAV in plain NumPy with a Python
loop over obstacles (``skyshield.testing.reference``); ``ratio`` is batched over single. All
are measured in this run, the two batched kernels in alternating repeats; each figure is the
best of its repeats, to damp the noise of a shared machine.

    python benchmarks/env_throughput.py [--envs 1024] [--repeats 5]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import time

import numpy as np

from skyshield.envs import DeconflictionVectorEnv, get_scenario, ifds_jit
from skyshield.testing.reference import ReferenceDeconfliction


def batched_steps_per_s(num_envs: int, steps: int, repeats: int) -> tuple[float, float]:
    """Env-steps per second on the compiled kernels and on the NumPy reference."""
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, num_envs, 3))
    best = {True: np.inf, False: np.inf}
    for _ in range(repeats):
        for compiled in (True, False):
            with contextlib.nullcontext() if compiled else ifds_jit.disabled():
                env = DeconflictionVectorEnv(num_envs, scenario="test")
                env.reset(seed=0)
                env.step(actions[0])  # the first call compiles (or loads the cache)
                start = time.perf_counter()
                for k in range(steps):
                    env.step(actions[k])
                best[compiled] = min(best[compiled], time.perf_counter() - start)
    return num_envs * steps / best[True], num_envs * steps / best[False]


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
    batched, numpy_kernel = batched_steps_per_s(args.envs, args.steps, args.repeats)
    single = single_steps_per_s(args.steps, args.repeats)
    print(
        json.dumps(
            {
                "benchmark": "env_throughput",
                "num_envs": args.envs,
                "num_obstacles": 4,
                "batched_steps_per_s": round(batched),
                "numpy_steps_per_s": round(numpy_kernel),
                "compiled_over_numpy": round(batched / numpy_kernel, 2),
                "single_steps_per_s": round(single),
                "ratio": round(batched / single, 1),
                "targets": {"ratio": 200, "batched_steps_per_s": 1_000_000},
            }
        )
    )


if __name__ == "__main__":
    main()
