"""NaN, inf, huge and malformed observations into every policy, attack and the meta-policy.

The documented behaviour (docs/reliability.md):

* the fixed IFDS planner ignores the observation: its fixed action, always;
* a trained agent raises ``ValueError`` naming NaN/inf; huge finite values are clipped by its
  normaliser (the action at the clip boundary);
* an attacked policy passes non-finite rows on unperturbed (so its policy's rule applies) and
  perturbs huge rows within the budget;
* the meta-policy holds a non-finite row's last action (the planner's before any finite one);
* malformed shapes and non-numbers are a ``ValueError`` naming the expected shape.

No case may crash otherwise or return a NaN or out-of-range action.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from skyshield.agents import make_spec, train
from skyshield.agents.policy import TrainedAgent
from skyshield.attacks import OBSERVATION_ATTACKS, AttackedPolicy
from skyshield.config import PRESETS
from skyshield.meta import build_meta_policy
from skyshield.policies import FixedIFDSPlanner

BIG = np.finfo(np.float64).max
BAD = {
    "nan": np.nan,
    "+inf": np.inf,
    "-inf": -np.inf,
    "1e30": 1e30,
    "-1e30": -1e30,
    "1e300": 1e300,
    "float max": BIG,
    "-float max": -BIG,
    "subnormal": 5e-324,
}
PLACES = ("whole row", "one element", "single observation")
BASE = np.random.default_rng(0).normal(size=(4, 9)) * 50


@pytest.fixture(scope="module")
def agents(tmp_path_factory):
    config = PRESETS["smoke"].replace(episodes=6, exploration_episodes=5, hidden=(16, 16))
    specs = [make_spec("ddpg", 0), make_spec("ar-ddpg", 0, 0.1), make_spec("ar-ddpg", 0, 0.3)]
    root = tmp_path_factory.mktemp("agents")
    train(specs, config, [root / s.name for s in specs])
    return [TrainedAgent.load(root / s.name) for s in specs]  # as users get them: from disk


def _policies(agents):
    reference, members = agents[0], agents[1:]
    yield "planner", FixedIFDSPlanner()
    for agent in agents:
        yield agent.spec.name, agent
    for name, cls in OBSERVATION_ATTACKS.items():
        yield f"{name} on ddpg", AttackedPolicy(reference, cls(1.0, seed=0))
        yield (
            f"{name} on meta",
            AttackedPolicy(
                build_meta_policy(reference, members, "ts", switch_every=2),
                cls(1.0, seed=0),
                target=reference,
            ),
        )
    for sampler, mode in itertools.product(
        ("dts", "ucb", "epsilon-greedy"), ("calibrated", "online")
    ):
        yield (
            f"meta {sampler} {mode}",
            build_meta_policy(reference, members, sampler, mode=mode, switch_every=1, window=4),
        )


def _observation(value: float, place: str) -> np.ndarray:
    obs = BASE.copy()
    if place == "whole row":
        obs[1] = value
    elif place == "one element":
        obs[2, 3] = value
    else:
        obs = obs[0].copy()
        obs[5] = value
    return obs


def _raises_for_non_finite(name: str) -> bool:
    """Learned agents (alone or attacked) have no action for NaN/inf; the rest do."""
    return not (name == "planner" or "meta" in name)


def test_every_policy_on_every_bad_value(agents):
    planner_action = FixedIFDSPlanner().predict(BASE[0])
    for name, policy in _policies(agents):
        for (label, value), place in itertools.product(BAD.items(), PLACES):
            obs = _observation(value, place)
            bad_rows = ~np.isfinite(np.atleast_2d(obs)).all(axis=1)
            if bad_rows.any() and _raises_for_non_finite(name):
                with pytest.raises(ValueError, match="NaN or inf"):
                    policy.predict(obs)
                continue
            if hasattr(policy, "reset"):
                policy.reset(np.atleast_2d(obs).shape[0])
            first = policy.predict(obs)  # before any finite observation of that row
            clean = policy.predict(np.where(np.isfinite(obs), obs, 1.0))
            again = policy.predict(obs)  # after one
            for action in (first, clean, again):
                where = f"{name}, {label} in {place}"
                assert action.shape == (*obs.shape[:-1], 3), where
                assert np.isfinite(action).all() and np.abs(action).max() <= 1.0, where
            if "meta" in name and "on meta" not in name and bad_rows.any():
                rows = np.flatnonzero(bad_rows)
                if obs.ndim == 1:
                    assert np.array_equal(first, planner_action)
                    assert np.array_equal(again, clean)  # holds its last action
                else:
                    assert np.array_equal(first[rows], np.tile(planner_action, (rows.size, 1)))
                    assert np.array_equal(again[rows], clean[rows])


def test_huge_values_act_like_the_clip_boundary(agents):
    for agent in agents:
        mean, std = agent.normalizer.mean, agent.normalizer.std
        for sign, value in ((1, 1e30), (-1, -1e300), (1, BIG)):
            obs = BASE.copy()
            obs[:, 4] = value
            edge = BASE.copy()
            edge[:, 4] = mean[4] + sign * agent.normalizer.clip * std[4] * 1.001
            assert np.allclose(agent.predict(obs), agent.predict(edge), atol=1e-6)


@pytest.mark.parametrize("name", list(OBSERVATION_ATTACKS))
def test_attacks_keep_bad_rows_to_themselves(agents, name):
    reference = agents[0]
    std = reference.obs_std.numpy()
    for label, value in BAD.items():
        obs = _observation(value, "whole row")
        out = OBSERVATION_ATTACKS[name](1.0, seed=0).perturb(obs, reference)
        good = [0, 2, 3]
        assert np.isfinite(out[good]).all(), label  # other rows are not contaminated
        assert np.all(np.abs(out[good] - obs[good]) <= std + 1e-6), label
        if np.isfinite(value):
            assert np.isfinite(out[1]).all(), label
            if abs(value) < 1e300:  # where obs + δ is representable, δ is within the budget
                assert np.all(np.abs(out[1] - obs[1]) <= std * (1 + 1e-6)), label


@pytest.mark.parametrize(
    "obs",
    [
        np.zeros(8),
        np.zeros((2, 10)),
        np.zeros((2, 9, 1)),
        np.zeros((0, 9, 2)),
        np.array(3.0),
        [["x"] * 9],
        None,
    ],
    ids=["8 values", "10 columns", "3-d", "empty 3-d", "scalar", "strings", "None"],
)
def test_malformed_observations_are_a_clear_error(agents, obs):
    for _, policy in _policies(agents):
        with pytest.raises(ValueError, match=r"shape|could not convert|NaN or inf"):
            policy.predict(obs)
