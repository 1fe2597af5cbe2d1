import os

import matplotlib
import pytest

matplotlib.use("Agg")
os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(scope="module")
def ensemble():
    """A smoke-trained DDPG reference and two AR-DDPG members (α 0.1, 0.3), per test module."""
    from skyshield.agents import make_spec, train
    from skyshield.config import PRESETS

    config = PRESETS["smoke"].replace(episodes=7, exploration_episodes=5, hidden=(32, 32))
    specs = [make_spec("ddpg", 0), make_spec("ar-ddpg", 0, 0.1), make_spec("ar-ddpg", 0, 0.3)]
    agents = [r.agent for r in train(specs, config)]
    return agents[0], agents[1:]
