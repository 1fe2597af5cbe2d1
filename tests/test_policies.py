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


class _Counter:
    """A stateful policy that counts its calls and the rows it was given."""

    def __init__(self, action):
        self.action, self.calls, self.resets, self.lives = np.asarray(action), 0, [], []

    def reset(self, num_envs):
        self.resets.append(num_envs)

    def set_live(self, live):
        self.lives.append(np.asarray(live).copy())

    def predict(self, obs, deterministic=True):
        self.calls += 1
        return np.tile(self.action, (len(obs), 1))


def test_policy_blocks_fly_each_policy_on_its_block_as_alone():
    from skyshield.policies import PolicyBlocks

    slow, fast = _Counter([-1.0, -1.0, -1.0]), FixedIFDSPlanner()
    seeds = [3, 4, 5]
    blocks = PolicyBlocks([slow, fast], len(seeds))
    together = blocks.split(rollout(blocks, "test", seeds * 2)[0])
    for policy, got in zip([_Counter(slow.action), fast], together, strict=True):
        alone = rollout(policy, "test", seeds)[0]
        assert [e.total_reward for e in got] == pytest.approx([e.total_reward for e in alone])
        assert [e.steps for e in got] == [e.steps for e in alone]
        if isinstance(policy, _Counter):  # called exactly as often as alone
            assert slow.calls == policy.calls and slow.resets == [3]
            assert all(live.shape == (3,) for live in slow.lives)
    assert blocks.arms == [] and (blocks.next_arms(np.zeros((6, 9))) == -1).all()
    with pytest.raises(ValueError, match="batch of 4"):
        blocks.predict(np.zeros((4, 9)))
    with pytest.raises(ValueError, match="expected 6 rows"):
        blocks.split([1, 2])
    with pytest.raises(ValueError, match="at least one policy"):
        PolicyBlocks([], 3)

    class Shielded(_Counter):
        def navigate(self, nav):
            pass

    with pytest.raises(ValueError, match="navigation data must fly alone"):
        PolicyBlocks([Shielded([0, 0, 0])], 2)


def test_policy_blocks_map_each_row_to_the_networks_that_act_on_it():
    from skyshield.policies import PolicyBlocks

    class Agent:  # differentiable (the protocol's members), its own arm
        obs_std = actor = critic = np.ones(9)

        def normalize(self, obs):
            return obs

        def predict(self, obs, deterministic=True):
            return np.zeros((len(obs), 3))

    a, b = Agent(), Agent()

    class Switcher:
        def __init__(self):
            self.arms = [b, a]

        def next_arms(self, obs):
            return np.array([0, 1, -1])[: len(obs)]

        def predict(self, obs, deterministic=True):
            return np.zeros((len(obs), 3))

    blocks = PolicyBlocks([a, Switcher(), FixedIFDSPlanner()], 3)
    assert blocks.arms == [a, b]
    obs = np.zeros((9, 9))
    obs[1] = np.nan  # a non-finite row of the agent's block: no arm
    assert blocks.next_arms(obs).tolist() == [0, -1, 0, 1, 0, -1, -1, -1, -1]


def test_a_policy_wrapper_forwards_the_stateful_protocol_and_only_the_hooks_it_has():
    from skyshield.policies import FixedIFDSPlanner, PolicyWrapper, policy_hooks

    calls = []

    class Stateful(FixedIFDSPlanner):
        def reset(self, num_envs):
            calls.append(("reset", num_envs))

        def set_live(self, live):
            calls.append(("set_live", live.tolist()))

        def feedback(self, onboard, live):
            calls.append(("feedback",))

    plain = policy_hooks(PolicyWrapper(FixedIFDSPlanner()))
    assert (plain.navigate, plain.feedback, plain.command) == (None, None, None)
    wrapped = PolicyWrapper(PolicyWrapper(Stateful()))  # wrappers nest
    hooks = policy_hooks(wrapped)
    assert hooks.feedback is not None and hooks.navigate is None
    hooks.reset(3)
    hooks.set_live(np.array([True, False, True]))
    hooks.feedback(None, None)
    assert calls == [("reset", 3), ("set_live", [True, False, True]), ("feedback",)]
    obs = np.zeros((3, 9))
    assert np.array_equal(wrapped.predict(obs), FixedIFDSPlanner().predict(obs))
