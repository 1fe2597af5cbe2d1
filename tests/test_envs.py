"""Gymnasium API: check_env, determinism, vector env == single envs, rendering."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import skyshield  # noqa: F401  (registers the env)
from skyshield.envs import DeconflictionEnv, DeconflictionVectorEnv, Scenario
from skyshield.envs.scenarios import Obstacle, training_scenario
from skyshield.errors import ConfigError

ENV_ID = "skyshield/Deconfliction-v0"


def short_scenario(max_steps: int = 25) -> Scenario:
    base = training_scenario()
    return Scenario(
        name="short", obstacles=base.obstacles, path_sets=base.path_sets, max_steps=max_steps
    )


@pytest.mark.parametrize("scenario", ["train", "test"])
def test_check_env_passes_without_warnings(scenario):
    env = gym.make(ENV_ID, scenario=scenario, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped, skip_render_check=False)


def test_reset_and_step_are_deterministic():
    def run(seed):
        env = gym.make(ENV_ID, scenario="test")
        obs, _ = env.reset(seed=seed)
        env.action_space.seed(seed)
        trace = [obs]
        for _ in range(60):
            obs, reward, *_ = env.step(env.action_space.sample())
            trace.append(np.append(obs, reward))
        return np.concatenate(trace)

    assert np.array_equal(run(3), run(3))
    assert not np.array_equal(run(3), run(4))


def close(a, b) -> bool:
    """Equal up to rounding: SIMD loops treat batches of different sizes with different
    instruction paths (vector body vs scalar tail), so results may differ in the last bit."""
    return np.allclose(a, b, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_equals_single_envs_across_autoresets(mode):
    n, steps, seed = 4, 80, 11  # several episodes of 25 steps each
    vec = gym.make_vec(
        ENV_ID,
        num_envs=n,
        vectorization_mode="vector_entry_point",
        scenario=short_scenario(),
        autoreset_mode=mode,
    )
    assert isinstance(vec.unwrapped, DeconflictionVectorEnv) and vec.num_envs == n
    assert vec.single_observation_space.shape == (9,)
    singles = [DeconflictionEnv(scenario=short_scenario()) for _ in range(n)]
    obs_v, _ = vec.reset(seed=seed)
    obs_s = [env.reset(seed=seed + i)[0] for i, env in enumerate(singles)]
    assert np.array_equal(obs_v, np.stack(obs_s))
    rng = np.random.default_rng(0)
    pending = np.zeros(n, bool)
    for _ in range(steps):
        actions = rng.uniform(-1.5, 1.5, (n, 3)).astype(np.float32)
        obs_v, rew_v, term_v, trunc_v, info_v = vec.step(actions)
        for i, env in enumerate(singles):
            if mode == AutoresetMode.NEXT_STEP and pending[i]:
                obs, _ = env.reset()
                assert rew_v[i] == 0 and not term_v[i] and not trunc_v[i]
                assert info_v["cost"][i] == 0.0
                assert np.array_equal(obs_v[i], obs)  # a fresh start is drawn exactly
                continue
            obs, rew, term, trunc, info = env.step(actions[i])
            assert close(rew_v[i], rew) and term_v[i] == term and trunc_v[i] == trunc
            if mode == AutoresetMode.SAME_STEP and (term or trunc):
                assert info_v["_final_obs"][i]
                assert close(info_v["final_obs"][i], obs)
                assert info_v["final_info"]["conflicts"][i] == info["conflicts"]
                assert info_v["final_info"]["cost"][i] == info["cost"] == info_v["cost"][i]
                obs, _ = env.reset()
            else:
                assert close(info_v["min_separation"][i], info["min_separation"])
                assert info_v["cost"][i] == info["cost"]
            assert close(obs_v[i], obs)
        pending = term_v | trunc_v
    assert vec.unwrapped.sim.steps.max() <= 25


def test_the_cost_counts_the_steps_inside_a_sphere_or_the_margin_and_leaves_the_reward():
    def fly(margin):
        env = DeconflictionEnv(scenario="train", cost_margin=margin)
        _, info = env.reset(seed=0, options={"path_set": 6, "start": [0.0, 2.0, 5.0]})
        assert info["cost"] == 0.0
        costs, rewards, gaps, done = [], [], [], False
        while not done:
            # The weakest repulsion flies through the intruder's protection sphere.
            _, reward, term, trunc, info = env.step(np.array([-1.0, -1.0, 0.0]))
            costs.append(info["cost"])
            rewards.append(reward)
            gaps.append(env.sim._clearance()[1].min())
            done = term or trunc
        return np.array(costs), np.array(rewards), np.array(gaps), info

    costs, rewards, gaps, info = fly(0.0)
    assert set(np.unique(costs)) == {0.0, 1.0}
    assert costs.sum() == info["steps_in_conflict"] > 0
    np.testing.assert_array_equal(costs == 1.0, gaps <= 0.0)
    wide, wide_rewards, wide_gaps, _ = fly(0.5)
    np.testing.assert_array_equal(wide == 1.0, wide_gaps <= 0.5)
    assert wide.sum() > costs.sum()
    np.testing.assert_array_equal(rewards, wide_rewards)  # the reward is the paper's
    for bad in (-0.1, float("nan"), "1", True):
        with pytest.raises(ConfigError, match="cost_margin"):
            DeconflictionEnv(cost_margin=bad)
    with pytest.raises(ConfigError, match="cost_margin"):
        DeconflictionVectorEnv(2, cost_margin=-1.0)


def test_disabled_autoreset_uses_the_reset_mask():
    vec = DeconflictionVectorEnv(2, scenario=short_scenario(3), autoreset_mode="Disabled")
    vec.reset(seed=0)
    for _ in range(3):
        *_, trunc, _ = vec.step(np.zeros((2, 3)))
    assert trunc.all()
    with pytest.raises(gym.error.ResetNeeded, match="reset_mask"):
        vec.step(np.zeros((2, 3)))
    vec.reset(options={"reset_mask": np.array([True, False])})
    with pytest.raises(gym.error.ResetNeeded):
        vec.step(np.zeros((2, 3)))  # env 1 still needs a reset


def test_info_carries_the_conflict_metrics():
    env = DeconflictionEnv(scenario="train")
    _, info = env.reset(seed=0, options={"path_set": 6, "start": [0.0, 2.0, 5.0]})
    keys = {
        "conflicts",
        "steps_in_conflict",
        "min_separation",
        "reached_goal",
        "path_length",
        "steps",
        "total_reward",
        "path_set",
    }
    assert keys <= set(info) and info["path_set"] == 6
    total, terminated = 0.0, False
    while not terminated:
        _, reward, terminated, truncated, info = env.step(np.array([-0.4, 0.0, 0.0]))
        total += reward
        assert not truncated
    assert info["reached_goal"] and info["total_reward"] == pytest.approx(total)
    assert info["path_length"] > 12.0 and info["steps"] > 100


def test_rendering_returns_an_image_of_the_episode():
    env = DeconflictionEnv(scenario="test", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(20):
        env.step(env.action_space.sample())
    image = env.render()
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    assert image.std() > 10  # not a blank canvas


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ConfigError, match="unknown scenario"):
        DeconflictionEnv(scenario="nowhere")
    with pytest.raises(ConfigError, match=r"physics\.warp"):
        DeconflictionEnv(physics={"warp": 9})
    with pytest.raises(ConfigError, match=r"physics\.dt"):
        DeconflictionEnv(physics={"dt": -1.0})
    with pytest.raises(ConfigError, match="render_mode"):
        DeconflictionEnv(render_mode="human")
    env = DeconflictionEnv()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(3))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([np.nan, 0, 0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4))
    with pytest.raises(ConfigError, match="reset option"):
        env.reset(options={"colour": 1})
    with pytest.raises(ConfigError, match="num_envs"):
        DeconflictionVectorEnv(0)


def test_custom_obstacle_shapes_fly():
    scenario = Scenario(
        name="shapes",
        obstacles=(
            Obstacle(
                axes=(1.0, 1.0, 2.0),
                exponents=(1.0, 1.0, 4.0),
                protection_radius=2.3,
                shape="cylinder",
            ),
        ),
        path_sets=(training_scenario().path_sets[2],),
    )
    env = DeconflictionEnv(scenario=scenario)
    env.reset(seed=1)
    for _ in range(200):
        obs, reward, term, _, _ = env.step(np.zeros(3))
        assert np.isfinite(obs).all() and np.isfinite(reward)
        if term:
            break
