"""What bounds ``per_member_ratio_27_per_core`` (``ensemble_throughput.py``) on this machine.

That ratio is ``cores × t_alone / t_member``: ``t_alone`` is one AR-DDPG member's time per env
step training alone (one thread), ``t_member`` a member's time per env step in one core's
population (every ``cores``-th of the 27 agents of the 3-seed paper run, one thread). This
script measures both in one run (one population on one core, the other cores idle), splits
``t_member`` into the compiled gradient kernels (``update_kernels.critic_gradient`` and
``player_gradients``, timed around each call) and the rest, and prices the kernels'
hidden-to-hidden products two ways:

* float32, as the kernels compute them: ``np.dot`` of ``batch × hidden`` by ``hidden ×
  hidden`` through the BLAS Numba calls, on one thread;
* bfloat16, as a population could compute them: one ``torch.bmm`` over the population's
  members (the mean of the forward, ``gWᵀ`` and ``xᵀg`` layouts), bare, and with both
  operands cast to bfloat16 and the product back to float32 (a conservative price: a kernel
  would cast each weight once per update and fuse the activations' casts into its
  elementwise passes).

The products per update and member kind are counted by running one update of each kind with
Numba's JIT off and ``np.dot`` counted (a subprocess, ``--count-products``). It prints one JSON
line: the measured times (ms per member-step), the products, and these ratios:

* ``ratio_now``: ``cores × t_alone / t_member``, as measured here;
* ``ratio_bf16_products`` (``…_cast``): the same with the population's products in
  bfloat16 (``t_member`` less the products' float32 time, plus their bare bfloat16 time, or
  with the casts), the alone member kept at float32, its faster setting;
* ``ceiling_fp32`` and ``ceiling_bf16``: every cost outside the kernels removed from both
  sides (the most batching could ever amortise), with float32 products and with bare
  bfloat16 ones.

    python benchmarks/population_bound.py [--episodes 3]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np
import torch

from ensemble_throughput import _Clock, paper_run_specs, steps_per_s
from meta_latency import median_ms
from skyshield import mlp_kernels
from skyshield.agents import update_kernels
from skyshield.agents.algorithms import make_spec
from skyshield.agents.population import Population
from skyshield.agents.trainer import train
from skyshield.config import PRESETS
from skyshield.envs.simulator import ACT_DIM, OBS_DIM

#: Each member kind of the paper run, with the α of its AR-DDPG member (None: its default).
KINDS: dict[str, float | None] = {
    "ddpg": None,
    "ar-ddpg": 0.3,
    "pr-mdp": None,
    "nr-mdp": None,
    "adv-ddpg": None,
}


def count_products() -> dict[str, int]:
    """Hidden-to-hidden products of one update per member kind (run with Numba's JIT off,
    so that the kernels' ``np.dot`` calls are Python calls that can be counted)."""
    real = np.dot
    shapes: list[tuple] = []

    def counted(a, b, *rest):
        shapes.append((a.shape, b.shape))
        return real(a, b, *rest)

    np.dot = counted  # the kernels, run as Python, look it up at each call
    config = PRESETS["paper"]
    hidden = min(config.hidden)
    counts = {}
    for kind, alpha in KINDS.items():
        pop = Population([make_spec(kind, 0, alpha)], config)
        rng = np.random.default_rng(0)
        obs = rng.normal(size=(1, 2 * config.batch_size, OBS_DIM))
        actions = rng.uniform(-1, 1, (1, obs.shape[1], ACT_DIM))
        pop.normalizer.update(obs)
        pop.buffer.add(obs, actions, rng.normal(size=obs.shape[:2]), obs, np.zeros(obs.shape[:2]))
        shapes.clear()
        pop.update(np.ones(1, dtype=bool))
        counts[kind] = sum(1 for a, b in shapes if len(a) == len(b) == 2 and min(*a, *b) >= hidden)
    return counts


def product_costs(members: int, rows: int, hidden: int) -> dict[str, float]:
    """µs per member of one ``rows × hidden × hidden`` product: float32 through the kernels'
    BLAS, bfloat16 as one batched product over ``members``."""

    def median_us(fn, repeats: int) -> float:
        return median_ms(fn, repeats) * 1e3

    rng = np.random.default_rng(0)
    x = rng.normal(size=(rows, hidden)).astype(np.float32)
    w = rng.normal(size=(hidden, hidden)).astype(np.float32)
    with mlp_kernels.one_blas_thread:
        fp32 = median_us(lambda: np.dot(x, w), 2000)
    xs = torch.randn(members, rows, hidden)
    xb, wb = xs.bfloat16(), torch.randn(members, hidden, hidden).bfloat16()
    layouts = (
        lambda: torch.bmm(xb, wb),
        lambda: torch.bmm(xb, wb.transpose(1, 2)),
        lambda: torch.bmm(xb.transpose(1, 2), xb),
    )
    bf16 = np.mean([median_us(f, 200) for f in layouts]) / members
    weights = torch.randn(members, hidden, hidden)
    casts = (
        median_us(lambda: xs.bfloat16(), 200)
        + median_us(lambda: weights.bfloat16(), 200)
        + median_us(lambda: xb.float(), 200)
    )
    return {
        "fp32_product_us": fp32,
        "bf16_product_us": float(bf16),
        "bf16_product_cast_us": float(bf16 + casts / members),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="learning episodes per member")
    parser.add_argument("--count-products", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    if args.count_products:
        print(json.dumps(count_products()))
        return
    counted = subprocess.run(
        [sys.executable, __file__, "--count-products"],
        env={**os.environ, "NUMBA_DISABLE_JIT": "1"},
        check=True,
        capture_output=True,
        text=True,
    )
    products = json.loads(counted.stdout.splitlines()[-1])

    torch.set_num_threads(1)
    config = PRESETS["paper"].replace(
        exploration_episodes=2,
        episodes=2 + args.episodes,
        eval_episodes=0,
        checkpoint_every=0,
        torch_threads=1,
    )
    cores = os.cpu_count() or 1
    specs = paper_run_specs()[::cores]  # one core's population
    # The member alone: three times the learning episodes, measured first and last (as
    # ensemble_throughput.py does: one member's learning phase is short, the machine drifts).
    alone_config = config.replace(episodes=2 + 3 * args.episodes)
    alone = [make_spec("ar-ddpg", 0, 0.3)]
    alone_first = steps_per_s(True, alone_config, alone)

    # Kernels run only in a member's learning phase (updates start after exploration), so
    # their time over the learning steps is their cost per member-step.
    spent = {"kernel_s": 0.0, "products": 0}
    originals = {n: getattr(update_kernels, n) for n in ("critic_gradient", "player_gradients")}

    def timed(name):
        def run(*a, **k):
            start = time.perf_counter()
            out = originals[name](*a, **k)
            spent["kernel_s"] += time.perf_counter() - start
            if name == "critic_gradient":  # once per gradient step: its members' products
                members = a[11]  # the population passes every argument by position
                assert members.dtype == np.int64 and members.max() < len(specs)
                spent["products"] += sum(products[specs[m].algorithm] for m in members)
            return out

        return run

    for name in originals:
        setattr(update_kernels, name, timed(name))
    try:
        clock = _Clock(config.exploration_episodes)
        train(specs, config, callbacks=[clock])
    finally:
        for name, kernel in originals.items():
            setattr(update_kernels, name, kernel)
    steps, wall = clock.learning()
    alone_last = steps_per_s(True, alone_config, alone)

    costs = product_costs(len(specs), config.batch_size, min(config.hidden))
    t_alone = 2e3 / (alone_first + alone_last)
    t_member = wall * 1e3 / steps
    kernels = spent["kernel_s"] * 1e3 / steps
    outside = t_member - kernels
    per_step = spent["products"] / steps
    fp32 = per_step * costs["fp32_product_us"] / 1e3
    bf16 = per_step * costs["bf16_product_us"] / 1e3
    bf16_cast = per_step * costs["bf16_product_cast_us"] / 1e3
    print(
        json.dumps(
            {
                "cores": cores,
                "members": len(specs),
                "alone_step_ms": round(t_alone, 3),
                "alone_first_last_steps_per_s": [round(alone_first, 1), round(alone_last, 1)],
                "member_step_ms": round(t_member, 3),
                "kernel_ms": round(kernels, 3),
                "outside_kernels_ms": round(outside, 3),
                "products_per_update": products,
                "products_per_member_step": round(per_step, 2),
                **{k: round(v, 2) for k, v in costs.items()},
                "products_fp32_ms": round(fp32, 3),
                "products_bf16_ms": round(bf16, 3),
                "products_bf16_cast_ms": round(bf16_cast, 3),
                "ratio_now": round(cores * t_alone / t_member, 3),
                "ratio_bf16_products": round(cores * t_alone / (t_member - fp32 + bf16), 3),
                "ratio_bf16_products_cast": round(
                    cores * t_alone / (t_member - fp32 + bf16_cast), 3
                ),
                "ceiling_fp32": round(cores * (t_alone - outside) / kernels, 3),
                "ceiling_bf16": round(cores * (t_alone - outside) / (kernels - fp32 + bf16), 3),
            }
        )
    )


if __name__ == "__main__":
    main()
