"""The policy protocol, the fixed planner, batched rollouts and the navigation-sensor hook."""

import numpy as np
import pytest

from skyshield import FixedIFDSPlanner, Policy
from skyshield.envs import DeconflictionEnv, DeconflictionSim, get_scenario, params_to_action
from skyshield.errors import ConfigError
from skyshield.evaluation import rollout


def test_planner_satisfies_the_protocol_and_batches():
    planner = FixedIFDSPlanner()
    assert isinstance(planner, Policy)
    single = planner.predict(np.zeros(9))
    batch = planner.predict(np.zeros((5, 9)))
    assert single.shape == (3,) and batch.shape == (5, 3)
    assert np.allclose(single, params_to_action([1.0, 1.5, 1.5]))
    assert np.isfinite(planner.predict(np.full((2, 9), np.nan))).all()  # ignores observations
    with pytest.raises(ValueError, match="shape"):
        planner.predict(np.zeros((2, 8)))
    with pytest.raises(ConfigError, match="planner parameters"):
        FixedIFDSPlanner(rho0=5.0)


def test_rollout_reproduces_single_env_episodes():
    planner = FixedIFDSPlanner()
    results, trajectories = rollout(planner, "test", [3, 4, 5], capture=True)
    for result, trajectory in zip(results, trajectories, strict=True):
        env = DeconflictionEnv(scenario="test")
        obs, info = env.reset(seed=result.seed)
        total, done = 0.0, False
        while not done:
            obs, reward, term, trunc, info = env.step(planner.predict(obs))
            total += reward
            done = term or trunc
        assert info["steps"] == result.steps and info["conflicts"] == result.conflicts
        assert np.isclose(total, result.total_reward, rtol=1e-9)
        assert np.allclose(env.trajectory.positions, trajectory.positions, atol=1e-9)


def test_planner_beats_passive_parameters_on_the_test_scenario():
    """Sanity of the benchmark: the default planner is conflict-free on most test episodes."""
    results, _ = rollout(FixedIFDSPlanner(), "test", range(16))
    assert sum(r.conflict_free for r in results) >= 12
    assert all(r.reached_goal for r in results)


class ConstantBias:
    """A navigation sensor that reports the position shifted by a constant bias."""

    def __init__(self, bias):
        self.bias = np.asarray(bias, dtype=np.float64)

    def reset(self, mask):
        pass

    def measure(self, true_position):
        return true_position + self.bias


def test_sensor_changes_only_the_believed_position():
    sc = get_scenario("train")
    plain = DeconflictionSim(sc, 1)
    biased = DeconflictionSim(sc, 1, sensor=ConstantBias([0.5, -0.5, 0.0]))
    for sim in (plain, biased):
        sim.reset(np.ones(1, bool), [np.random.default_rng(0)])
    assert np.array_equal(plain.position, biased.position)
    assert np.allclose(biased.believed_position - biased.position, [[0.5, -0.5, 0.0]])
    obs_plain, obs_biased = plain.observe(), biased.observe()
    assert np.allclose(
        obs_plain[:, :6] - obs_biased[:, :6], [[0.5, -0.5, 0, 0.5, -0.5, 0]], atol=1e-6
    )
    assert np.array_equal(obs_plain[:, 6:], obs_biased[:, 6:])  # obstacle velocity untouched
    action = np.zeros((1, 3))
    for _ in range(50):
        plain.step(action)
        biased.step(action)
    assert not np.allclose(plain.position, biased.position)  # it flew by the wrong field
    assert np.allclose(biased.believed_position - biased.position, [[0.5, -0.5, 0.0]])
