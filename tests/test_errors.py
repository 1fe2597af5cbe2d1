"""Every error path of the env layer raises a clear error naming the problem."""

import gymnasium as gym
import numpy as np
import pytest

from skyshield.agents import ReplayBuffer
from skyshield.cli import main
from skyshield.envs import DeconflictionSim, DeconflictionVectorEnv, IFDSConstants, RewardParams
from skyshield.envs.options import coerce_options
from skyshield.errors import ConfigError
from skyshield.evaluation import rollout


@pytest.mark.parametrize(
    ("make", "error", "message"),
    [
        (lambda: IFDSConstants(max_speed=0.0), ConfigError, "physics.max_speed"),
        (lambda: IFDSConstants(max_turn_deg=200.0), ConfigError, "physics.max_turn_deg"),
        (lambda: IFDSConstants(min_climb_deg=-95.0), ConfigError, "physics.min_climb_deg"),
        (lambda: RewardParams(threat_margin=-0.1), ConfigError, "reward.threat_margin"),
        (
            lambda: coerce_options(IFDSConstants, {"kinematic_limits": 1}, "physics"),
            ConfigError,
            "physics.kinematic_limits: must be true or false",
        ),
        (
            lambda: coerce_options(IFDSConstants, {"dt": "0.1"}, "physics"),
            ConfigError,
            "physics.dt: must be a number",
        ),
        (
            lambda: coerce_options(IFDSConstants, {"dt": float("nan")}, "physics"),
            ConfigError,
            "physics.dt: must be finite",
        ),
        (
            lambda: coerce_options(RewardParams, [1, 2], "reward"),
            ConfigError,
            "reward: expected a table",
        ),
        (
            lambda: DeconflictionVectorEnv(2, autoreset_mode="sometimes"),
            ConfigError,
            "autoreset_mode must be one of",
        ),
        (
            lambda: DeconflictionVectorEnv(2, render_mode="rgb_array"),
            ConfigError,
            "does not render",
        ),
        (lambda: DeconflictionVectorEnv(2).reset(seed=[1, 2, 3]), ValueError, "expected 2 seeds"),
        (
            lambda: DeconflictionVectorEnv(2).reset(seed=1, options={"reset_mask": [True, True]}),
            ValueError,
            "either seed or reset_mask",
        ),
        (
            lambda: DeconflictionVectorEnv(2).reset(options={"reset_mask": [True]}),
            ValueError,
            "reset_mask must have shape",
        ),
        (
            lambda: DeconflictionVectorEnv(2).step(np.zeros((2, 3))),
            gym.error.ResetNeeded,
            "reset()",
        ),
        (lambda: DeconflictionSim.from_options("train", 0), ValueError, "num_envs"),
        (lambda: rollout(lambda: None, "train", []), ValueError, "at least one seed"),
        (lambda: ReplayBuffer(0, 9, 3), ValueError, "capacity"),
    ],
)
def test_bad_values_are_rejected(make, error, message):
    with pytest.raises(error) as info:
        make()
    assert message in str(info.value)


def test_bad_reset_overrides_and_sensor_output():
    sim = DeconflictionSim.from_options("train", 2)
    rngs = [np.random.default_rng(i) for i in range(2)]
    with pytest.raises(ValueError, match="path_set must be in"):
        sim.reset(np.ones(2, bool), rngs, path_set=8)
    with pytest.raises(ValueError, match="start must be finite"):
        sim.reset(np.ones(2, bool), rngs, start=[0.0, np.inf, 0.0])

    class Broken:
        def reset(self, mask):
            pass

        def measure(self, true_position):
            return np.full_like(true_position, np.nan)

    with pytest.raises(ValueError, match="navigation sensor"):
        DeconflictionSim.from_options("train", 2, sensor=Broken()).reset(np.ones(2, bool), rngs)


def test_policy_returning_wrong_shape_is_reported():
    class Wrong:
        def predict(self, obs, deterministic=True):
            return np.zeros((len(obs), 2))

    with pytest.raises(ValueError, match="policy returned actions of shape"):
        rollout(Wrong(), "train", [0])


def test_too_many_episodes_is_a_usage_error(capsys):
    assert main(["fly", "--episodes", "100001"]) == 2
    assert "at most 100000" in capsys.readouterr().err
