"""Determinism on CPU: training, calibration and evaluation give identical results for the
same seed, run twice in one process, and different results for different seeds.

(Across processes and executors: test_reproduce.py compares a local and a Ray reproduction
byte for byte; test_crash_safety.py compares subprocess runs with in-process ones.)
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from skyshield.agents import make_spec, train
from skyshield.agents.algorithms import ALGORITHMS
from skyshield.attacks import PGDAttack
from skyshield.config import PRESETS
from skyshield.evaluation.harness import AttackSpec, evaluate
from skyshield.meta import build_meta_policy, calibrate, collect_states
from skyshield.policies import FixedIFDSPlanner

CONFIG = PRESETS["smoke"].replace(episodes=7, exploration_episodes=5, hidden=(16, 16))


def _specs(seed: int):
    return [
        make_spec(name, seed, 0.2 if info.uses_alpha else None) for name, info in ALGORITHMS.items()
    ]


def _train(seed: int):
    return train(_specs(seed), CONFIG)


def _weights(result) -> dict[str, torch.Tensor]:
    agent = result.agent
    out = {f"actor.{k}": v for k, v in agent.actor.state_dict().items()}
    out.update({f"critic.{k}": v for k, v in agent.critic.state_dict().items()})
    return out


def _episodes(result) -> list[dict]:
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in result.episodes]


@pytest.fixture(scope="module")
def trained():
    return {"a": _train(0), "b": _train(0), "c": _train(1)}


def test_training_every_algorithm_twice_is_identical_and_seeds_differ(trained):
    for a, b, c in zip(trained["a"], trained["b"], trained["c"], strict=True):
        wa, wb, wc = _weights(a), _weights(b), _weights(c)
        assert all(torch.equal(wa[k], wb[k]) for k in wa), a.spec.name
        assert _episodes(a) == _episodes(b) and a.evaluation == b.evaluation, a.spec.name
        assert not torch.equal(wa["actor.net.0.weight"], wc["actor.net.0.weight"]), a.spec.name
        assert [r["reward"] for r in a.episodes] != [r["reward"] for r in c.episodes]


def _ensemble(results):
    agents = {r.spec.name: r.agent for r in results}
    return agents["ddpg"], [agents["ar-ddpg-alpha0.2"], agents["nr-mdp-alpha0.2"]]


def _calibration(results, seed: int):
    reference, members = _ensemble(results)
    states = collect_states(reference, "train", 48, seed=seed)
    result = calibrate(
        reference,
        members,
        states,
        schedule=(0.5, 2.0),
        steps_per_segment=40,
        samplers=("dts", "ts", "ucb", "epsilon-greedy"),
        fw_steps=3,
        seed=seed,
    )
    return states, result


def test_calibration_twice_is_identical_and_seeds_differ(trained):
    states_a, a = _calibration(trained["a"], 0)
    states_b, b = _calibration(trained["a"], 0)
    states_c, c = _calibration(trained["a"], 1)
    assert np.array_equal(states_a, states_b) and not np.array_equal(states_a, states_c)
    assert a.to_dict() == b.to_dict()
    assert all(np.array_equal(a.regret[k], b.regret[k]) for k in a.regret)
    assert a.to_dict()["posteriors"] != c.to_dict()["posteriors"]
    assert not np.array_equal(a.shifts, c.shifts)


ALL_CELLS = ("none", "pgd", "fgsm", "uniform", "gnss-constant", "gnss-drift")


def _evaluation(results, episode_seed: int, attack_seed: int, cells=ALL_CELLS):
    reference, members = _ensemble(results)
    methods = {
        "ddpg": reference,
        "planner": FixedIFDSPlanner(),
        **{m.name: m for m in members},
        "meta dts online": build_meta_policy(
            reference, members, "dts", mode="online", seed=attack_seed, window=4
        ),
        "meta ucb": build_meta_policy(reference, members, "ucb", seed=attack_seed),
    }
    attacks = {
        "none": AttackSpec("none"),
        "pgd": AttackSpec(PGDAttack(2.0, steps=3, seed=attack_seed), 2.0),
        "fgsm": AttackSpec("fgsm", 1.0),
        "uniform": AttackSpec("uniform", 1.0),
        "gnss-constant": AttackSpec("gnss-constant"),
        "gnss-drift": AttackSpec("gnss-drift"),
    }
    attacks = [attacks[name] for name in cells]
    return evaluate(
        methods,
        attacks,
        [episode_seed, episode_seed + 1],
        scenario="train",
        surrogate=reference,
        attack_seed=attack_seed,
    )


def test_evaluation_twice_is_identical_and_seeds_differ(trained):
    a = _evaluation(trained["a"], 1_000_000, 0)
    b = _evaluation(trained["a"], 1_000_000, 0)
    assert a == b
    other_episodes = _evaluation(trained["a"], 2_000_000, 0, cells=("none",))
    other_attacks = _evaluation(
        trained["a"], 1_000_000, 7, cells=("none", "uniform", "gnss-constant")
    )

    def rewards(rows, attack, method="ddpg"):
        return [r["total_reward"] for r in rows if r["attack"] == attack and r["method"] == method]

    assert rewards(a, "none") != rewards(other_episodes, "none")
    for attack in ("uniform", "gnss-constant"):  # the attack's own random draws
        assert rewards(a, attack) != rewards(other_attacks, attack), attack
    assert rewards(a, "none") == rewards(other_attacks, "none")  # nothing random to change
    assert rewards(a, "none", "meta dts online") != rewards(
        other_attacks, "none", "meta dts online"
    )  # the sampler's own draws
