"""Meta-policy decision latency, next to one plain member forward, and PGD-50 cost.

A decision of the ``online`` meta-policy with K = 6 arms (the DDPG reference and the five
AR-DDPG members, paper networks 3 × 128), a window of 32 live states and a Frank–Wolfe attack of 10
iterations: the self-induced shift on the window, p_true, the sampler update and the next
pick. Timed on one torch thread; the median of many decisions. Untrained (freshly initialised)
networks are used: latency does not depend on the weights.

The white-box attack on a meta-policy (every row through the member acting on it): PGD-50 on
100 states spread over the six arms, as one batched pass over the acting members
(``PerRowTargets``) against one PGD call per member, in the same run.

A decision of the ``adaptive`` meta-policy, both ways: with a condition table (the default:
the input-consistency detector on the last 10 inputs, then the table's arm), and without
(GLR-klUCB over the same six arms, horizon 360 decisions, 300 decisions already taken so that
the change detector scans realistic histories: the onboard feedback of the step, the
interval reward, the GLR test and the kl-UCB pick). Each timed as one ``predict`` call with a
decision due, the member's forward included.

The run-time assurance shield's overhead per decision: the adaptive meta-policy (detector)
behind ``ShieldedPolicy`` with its default configuration, on the navigation data of a real
test-scenario state (the monitor's prediction of the proposal every step, and the recovery
candidates' when it breaches), against the same meta-policy alone, in the same run.

The decision and PGD-50 on one and on 1024 states are also timed with the torch passes
instead of the compiled small-batch kernels (``mlp_kernels.disabled``), in blocks
alternating with them in the same run (``…_torch_ms``; ``kernel_speedup`` is the decision's ratio).
The decision is timed once more against its self-induced attack and values run as two
compiled calls with the operations between them, as composed before they were one
(``decision_composed_ms``; ``fusion_speedup`` is the ratio), in alternating blocks.

Prints one JSON line: decision_ms (target ≤ 3), decision_torch_ms, kernel_speedup,
decision_composed_ms, fusion_speedup,
adaptive_detector_decision_ms,
adaptive_bandit_decision_ms, shielded_decision_ms, shield_overhead_ms,
nominal_shielded_decision_ms (the same state behind the shield without its assured levels),
member_forward_ms,
pgd50_b1_ms, pgd50_b1_torch_ms, pgd50_b1024_ms, pgd50_b1024_torch_ms,
pgd50_white_box_meta_b100_ms, pgd50_per_member_b100_ms, white_box_speedup,
pgd50_single_target_b100_ms.
"""

from __future__ import annotations

import json
import time

import numpy as np
import torch

from skyshield import mlp_kernels
from skyshield.agents.algorithms import make_spec
from skyshield.agents.population import Population
from skyshield.attacks import PerRowTargets, PGDAttack
from skyshield.config import PRESETS
from skyshield.envs.simulator import DeconflictionSim, OnboardFeedback
from skyshield.meta import build_meta_policy
from skyshield.meta.conditions import ConditionTable
from skyshield.meta.shift import SelfInducedValues
from skyshield.safety import ShieldConfig, ShieldedPolicy
from skyshield.testing import agents_from_population

CONFIG = PRESETS["paper"]


def ensemble():
    specs = [make_spec("ddpg", 0), *(make_spec("ar-ddpg", 0, a) for a in (0.1, 0.2, 0.3, 0.4, 0.5))]
    agents = agents_from_population(Population(specs, CONFIG))
    return agents[0], agents[1:]


def median_ms(fn, repeats: int) -> float:
    for _ in range(5):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1e3)


def paired_median_ms(fast, slow, repeats: int, blocks: int = 4) -> tuple[float, float]:
    """Medians of two callables timed in alternating blocks of ``repeats / blocks`` calls:
    the machine's load hits both alike, and neither evicts the other's data from the caches
    between two of its own calls."""
    for _ in range(5):
        fast(), slow()
    times: tuple[list[float], list[float]] = ([], [])
    for _ in range(blocks):
        for fn, out in ((fast, times[0]), (slow, times[1])):
            for _ in range(max(1, repeats // blocks)):
                start = time.perf_counter()
                fn()
                out.append(time.perf_counter() - start)
    return float(np.median(times[0]) * 1e3), float(np.median(times[1]) * 1e3)


def torch_passes(fn):
    """``fn`` with the torch passes instead of the compiled small-batch kernels."""

    def run():
        with mlp_kernels.disabled():
            return fn()

    return run


def main() -> None:
    torch.set_num_threads(1)
    reference, members = ensemble()
    rng = np.random.default_rng(0)
    states = rng.normal(size=(64, 9))

    def online_decision(fuse: bool = True):
        meta = build_meta_policy(
            reference, members, mode="online", switch_every=1, window=32, fw_steps=10, eps=1.0
        )
        meta.reset(1)
        if not fuse:
            meta._shift_values = SelfInducedValues(reference, members, fuse=False)
        for row in states[:32]:  # fill the window
            meta.predict(row)
        return lambda: meta.predict(states[rng.integers(64)])

    decision, decision_torch = paired_median_ms(
        online_decision(), torch_passes(online_decision()), 400
    )
    fused, composed = paired_median_ms(online_decision(), online_decision(fuse=False), 800, 8)
    adaptive = build_meta_policy(
        reference,
        members,
        "glr-klucb",
        mode="adaptive",
        switch_every=1,
        sampler_params={"horizon": 360},
    )
    adaptive.reset(1)
    live = np.ones(1, dtype=bool)

    def adaptive_step():
        onboard = OnboardFeedback(rng.normal(1.1, 0.2, 1), rng.uniform(0.5, 1.0, 1))
        adaptive.feedback(onboard, live)
        adaptive.predict(states[rng.integers(64)])

    for _ in range(300):
        adaptive_step()
    adaptive_ms = median_ms(adaptive_step, 50)
    arms = [reference, *members]
    table = ConditionTable(
        [a.name for a in arms], [0.0, 1.0, 2.0], rng.normal(size=(3, len(arms))), 0.3, 2.2
    )
    detector = build_meta_policy(
        reference, members, mode="adaptive", switch_every=1, conditions=table
    )
    detector.reset(1)
    for row in states[:32]:
        detector.predict(row)
    detector_ms = median_ms(lambda: detector.predict(states[rng.integers(64)]), 200)
    sim = DeconflictionSim.from_options("test", 1)
    sim.reset(np.ones(1, dtype=bool), [np.random.default_rng(0)])
    for _ in range(40):  # into the encounter region, where the monitor has work to do
        sim.step(np.zeros((1, 3)))
    shielded = ShieldedPolicy(detector)
    shielded.reset(1)
    observation = sim.observe()

    def shielded_step():
        shielded.navigate(sim.navigation())
        shielded.predict(observation)

    shielded_ms = median_ms(shielded_step, 200)
    # The same behind the shield's nominal levels only (no reachable sets, no escape, no
    # protection level), in the same run: what the assured levels cost.
    nominal = ShieldedPolicy(
        detector, ShieldConfig(reach_steps=0, escape=False, protection_level=False)
    )
    nominal.reset(1)

    def nominal_step():
        nominal.navigate(sim.navigation())
        nominal.predict(observation)

    nominal_ms = median_ms(nominal_step, 200)
    alone_ms = median_ms(lambda: detector.predict(observation), 200)
    forward = median_ms(lambda: reference.predict(states[0]), 500)
    pgd = PGDAttack(1.0, steps=50)
    one, one_torch = paired_median_ms(
        lambda: pgd.perturb(states[:1], reference),
        torch_passes(lambda: pgd.perturb(states[:1], reference)),
        40,
    )
    big = rng.normal(size=(1024, 9))
    many, many_torch = paired_median_ms(
        lambda: pgd.perturb(big, reference), torch_passes(lambda: pgd.perturb(big, reference)), 8
    )
    rows = rng.normal(size=(100, 9))
    index = rng.integers(len(arms), size=100)
    targets = PerRowTargets(arms)
    batched = median_ms(lambda: pgd.perturb(rows, targets.select(index)), 7)

    def per_member():
        for k, arm in enumerate(arms):
            pgd.perturb(rows[index == k], arm)

    looped = median_ms(per_member, 7)
    single = median_ms(lambda: pgd.perturb(rows, reference), 7)
    print(
        json.dumps(
            {
                "decision_ms": round(decision, 3),
                "decision_torch_ms": round(decision_torch, 3),
                "kernel_speedup": round(decision_torch / decision, 2),
                "decision_composed_ms": round(composed, 3),
                "fusion_speedup": round(composed / fused, 3),
                "adaptive_detector_decision_ms": round(detector_ms, 3),
                "adaptive_bandit_decision_ms": round(adaptive_ms, 3),
                "shielded_decision_ms": round(shielded_ms, 3),
                "shield_overhead_ms": round(shielded_ms - alone_ms, 3),
                "nominal_shielded_decision_ms": round(nominal_ms, 3),
                "member_forward_ms": round(forward, 4),
                "pgd50_b1_ms": round(one, 2),
                "pgd50_b1_torch_ms": round(one_torch, 2),
                "pgd50_b1024_ms": round(many, 1),
                "pgd50_b1024_torch_ms": round(many_torch, 1),
                "pgd50_white_box_meta_b100_ms": round(batched, 1),
                "pgd50_per_member_b100_ms": round(looped, 1),
                "white_box_speedup": round(looped / batched, 2),
                "pgd50_single_target_b100_ms": round(single, 1),
            }
        )
    )


if __name__ == "__main__":
    main()
