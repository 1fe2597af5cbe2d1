"""Built-in and user-defined scenarios, and their error messages."""

import math

import numpy as np
import pytest

from skyshield.envs import DeconflictionEnv, get_scenario, load_scenario
from skyshield.envs.paths import PATH_LIBRARY
from skyshield.envs.scenarios import TEST_PATH_SETS
from skyshield.errors import ConfigError

CROSSING_TOML = """
name = "crossing"
goal = [10, 10, 5.5]
max_steps = 300

[[obstacles]]
shape = "sphere"
radius = 1.0
path = 3

[[obstacles]]
shape = "cylinder"
radius = 0.8
half_height = 2.0
path = { kind = "line", start = [10, 0, 5], velocity = [-0.5, 0.5, 0] }

[[obstacles]]
shape = "box"
axes = [0.5, 0.5, 0.5]
protection_radius = 1.0
path = { kind = "static", centre = [5, 5, 8] }
"""

CROSSING_YAML = """
name: crossing-yaml
start: [0, 2, 5]
obstacles:
  - {shape: sphere, radius: 1.0}
  - {shape: ellipsoid, axes: [1.0, 0.5, 0.5]}
path_sets:
  - [1, 2]
  - [{kind: harmonic, centre: [5, 5, 5], amplitude: [1, 0, 0], frequency: [1, 0, 0]}, 7]
"""


def test_builtin_scenarios_match_the_design():
    train, test = get_scenario("train"), get_scenario("test")
    assert train.num_obstacles == 1 and train.protection_radii[0] == 1.5
    assert len(train.path_sets) == len(PATH_LIBRARY)
    assert test.num_obstacles == 4 and np.all(test.protection_radii == 1.0)
    assert len(test.path_sets) == len(TEST_PATH_SETS)
    assert train.start == (0.0, 2.0, 5.0) and train.goal == (10.0, 10.0, 5.5)
    assert train.max_steps == 500 and train.goal_tolerance == 0.2


def test_training_draws_every_library_path():
    env = DeconflictionEnv(scenario="train")
    seen = {env.reset(seed=s)[1]["path_set"] for s in range(200)}
    assert seen == set(range(len(PATH_LIBRARY)))


def test_toml_scenario_loads_and_flies(tmp_path):
    path = tmp_path / "crossing.toml"
    path.write_text(CROSSING_TOML)
    sc = load_scenario(path)
    assert sc.name == "crossing" and sc.num_obstacles == 3 and sc.max_steps == 300
    assert sc.obstacles[1].exponents == (1.0, 1.0, 4.0)
    assert math.isclose(sc.obstacles[1].protection_radius, math.sqrt(0.8**2 * 2 + 4.0))
    assert sc.obstacles[2].protection_radius == 1.0
    env = DeconflictionEnv(scenario=str(path))
    obs, _ = env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(3))
    assert np.isfinite(obs).all() and info["steps"] == 1


def test_yaml_scenario_with_path_sets(tmp_path):
    path = tmp_path / "crossing.yaml"
    path.write_text(CROSSING_YAML)
    sc = get_scenario(path)
    assert sc.name == "crossing-yaml" and len(sc.path_sets) == 2
    assert sc.path_sets[1][1] == PATH_LIBRARY[7]
    assert sc.obstacles[1].protection_radius == 1.0  # the largest semi-axis


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("obstacles = []", "obstacles: must be a non-empty list"),
        ('colour = "red"\n' + CROSSING_TOML, "colour: unknown key"),
        (
            "[[obstacles]]\nshape = 'blob'\nradius = 1\npath = 1",
            "obstacles[0].shape: unknown shape",
        ),
        ("[[obstacles]]\nradius = -1\npath = 1", "obstacles[0].radius: must be positive"),
        ("[[obstacles]]\nradius = 'big'\npath = 1", "obstacles[0].radius: must be a number"),
        ("[[obstacles]]\nradius = 1", "obstacles[0].path: missing"),
        ("[[obstacles]]\nradius = 1\npath = 9", "obstacles[0].path.id: unknown library path"),
        (
            "[[obstacles]]\nradius = 1\npath = {kind = 'line', start = [0, 0]}",
            "obstacles[0].path.start: must be a list of 3 numbers",
        ),
        (
            "[[obstacles]]\nradius = 1\npath = {kind = 'line', start = [0, 0, 0]}",
            "obstacles[0].path.velocity: missing",
        ),
        ("max_steps = 0\n[[obstacles]]\nradius = 1\npath = 1", "max_steps: must be a positive"),
        ("goal = [0, 0, 'x']\n[[obstacles]]\nradius = 1\npath = 1", "goal[2]: must be a number"),
        (
            "[[obstacles]]\nshape = 'superquadric'\naxes = [1, 1, 1]\npath = 1",
            "exponents: required",
        ),
        (
            "[[obstacles]]\nshape = 'box'\naxes = [1, 1, 1]\nexponents = [0.5, 1, 1]\npath = 1",
            "exponents: each must be in",
        ),
        ("this is = = not toml", "cannot be parsed"),
    ],
)
def test_malformed_files_name_the_problem(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"bad\.toml") as info:
        load_scenario(path)
    assert message in str(info.value)
    assert "\n" not in str(info.value)


def test_unknown_names_and_missing_files(tmp_path):
    with pytest.raises(ConfigError, match="unknown scenario 'mars'"):
        get_scenario("mars")
    with pytest.raises(ConfigError, match="does not exist"):
        get_scenario(tmp_path / "missing.toml")
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("obstacles: [1, 2\n")
    with pytest.raises(ConfigError, match="cannot be parsed"):
        get_scenario(bad_yaml)
