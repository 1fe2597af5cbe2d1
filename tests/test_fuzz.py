"""Fuzzing: no state, action or geometry makes the env emit NaN or inf."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from skyshield.envs import DeconflictionEnv, DeconflictionSim, HarmonicPath, Obstacle, Scenario
from skyshield.envs.ifds import IFDSConstants, ifds_velocity, limit_velocity, obstacle_geometry

finite = st.floats(-1e4, 1e4, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)
huge_action = st.floats(allow_nan=False, allow_infinity=True)
SPECIAL_OFFSETS = [  # degenerate geometries relative to an obstacle of radius 1
    (0.0, 0.0, 0.0),  # at the centre
    (0.0, 0.0, 1.0),  # on the surface, straight above the centre
    (0.0, 0.0, -3.0),  # straight below
    (1.0, 0.0, 0.0),  # on the surface (Γ = 1)
    (1e-9, 0.0, 0.5),  # inside, almost above
]


@st.composite
def kernel_inputs(draw):
    n = draw(st.integers(1, 5))
    goal = np.array(draw(vec3))
    centres = np.array([draw(vec3) for _ in range(n)])
    choice = draw(st.sampled_from(["free", "at_goal", "special"]))
    if choice == "free":
        position = np.array(draw(vec3))
    elif choice == "at_goal":
        position = goal.copy()
    else:
        position = centres[draw(st.integers(0, n - 1))] + draw(st.sampled_from(SPECIAL_OFFSETS))
    if draw(st.booleans()):
        goal = centres[0].copy()  # goal inside an obstacle
    velocities = np.array([draw(vec3) for _ in range(n)])
    radius = draw(st.floats(0.05, 50.0))
    exponents = draw(st.sampled_from([(1.0, 1.0, 1.0), (1.0, 1.0, 4.0), (10.0, 10.0, 10.0)]))
    action = np.clip(np.array([draw(huge_action) for _ in range(3)]), -1.0, 1.0)
    return position, goal, centres, velocities, radius, exponents, action


@settings(max_examples=300, deadline=None, derandomize=True, database=None)
@given(kernel_inputs(), st.booleans())
def test_kernel_is_finite_everywhere(inputs, limits):
    position, goal, centres, velocities, radius, exponents, action = inputs
    n = len(centres)
    axes = np.full((3, n, 1), radius)
    exps = np.array(exponents)[:, None, None].repeat(n, axis=1)
    params = 0.1 + 0.5 * (action + 1.0) * 2.9
    rho0, sigma0, theta = (np.array([p]) for p in params)
    c = IFDSConstants(kinematic_limits=limits)
    geometry = obstacle_geometry(position[:, None], centres.T[:, :, None], axes, exps)
    for part in geometry:
        assert np.isfinite(part).all()
    v = ifds_velocity(
        position[:, None],
        goal[:, None],
        centres.T[:, :, None],
        velocities.T[:, :, None],
        axes,
        exps,
        rho0,
        sigma0,
        theta,
        c,
        geometry=geometry,
    )
    assert np.isfinite(v).all()
    applied, direction = limit_velocity(v, np.array([[0.0], [0.0], [1.0]]), c)
    assert np.isfinite(applied).all() and np.linalg.norm(applied) <= c.max_speed + 1e-9
    assert np.isclose(np.linalg.norm(direction), 1.0)


@st.composite
def touching_scenarios(draw):
    start = np.array([0.0, 2.0, 5.0])
    goal = np.array([10.0, 10.0, 5.5])
    n = draw(st.integers(1, 4))
    paths, obstacles = [], []
    for _ in range(n):
        where = draw(st.sampled_from(["start", "goal", "line", "static"]))
        radius = draw(st.floats(0.1, 5.0))
        if where in ("start", "goal"):
            anchor = start if where == "start" else goal
            paths.append(
                HarmonicPath.static(
                    tuple(
                        anchor + draw(st.sampled_from([(0, 0, 0), (radius, 0, 0), (0, 0, radius)]))
                    )
                )
            )
        elif where == "line":
            paths.append(
                HarmonicPath.line(draw(vec3), tuple(draw(st.floats(-50, 50)) for _ in range(3)))
            )
        else:
            paths.append(HarmonicPath.static(draw(vec3)))
        exponents = draw(st.sampled_from([(1.0, 1.0, 1.0), (1.0, 1.0, 4.0), (4.0, 4.0, 4.0)]))
        obstacles.append(
            Obstacle(axes=(radius,) * 3, exponents=exponents, protection_radius=radius * 1.8)
        )
    return Scenario(
        name="fuzz",
        obstacles=tuple(obstacles),
        path_sets=(tuple(paths),),
        start_noise=draw(st.sampled_from([0.0, 1.0])),
        max_steps=60,
    )


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(touching_scenarios(), st.integers(0, 2**31 - 1), st.booleans())
def test_env_outputs_are_always_finite(scenario, seed, limits):
    env = DeconflictionEnv(scenario=scenario, physics={"kinematic_limits": limits})
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    assert np.isfinite(obs).all() and all(np.isfinite(v) for v in info.values())
    for _ in range(60):
        action = rng.choice([-1e30, -1.0, 0.0, 1.0, 1e30, np.inf, -np.inf], size=3)
        obs, reward, term, trunc, info = env.step(action)
        assert np.isfinite(obs).all() and np.isfinite(reward)
        assert all(np.isfinite(v) for v in info.values())
        assert env.observation_space.contains(obs)
        if term or trunc:
            break


def _crowded() -> Scenario:
    """Obstacles on the start, on the goal, crossing fast, and a box."""
    return Scenario(
        name="crowded",
        obstacles=(
            Obstacle.sphere(1.0),
            Obstacle.sphere(0.5),
            Obstacle.sphere(2.0),
            Obstacle(axes=(1.0, 1.0, 1.0), exponents=(4.0, 4.0, 4.0), protection_radius=1.8),
        ),
        path_sets=(
            (
                HarmonicPath.static((0.0, 2.0, 5.0)),
                HarmonicPath.static((10, 10, 5.5)),
                HarmonicPath.line((10, 0, 5), (-4, 4, 0)),
                HarmonicPath((5, 6, 5), amplitude=(3, 3, 1), frequency=(2, 2, 3)),
            ),
        ),
    )


def _random_scenario(rng: np.random.Generator) -> Scenario:
    """A random world: obstacles on the start or the goal, fast crossings, odd shapes."""
    start, goal = np.array([0.0, 2.0, 5.0]), np.array([10.0, 10.0, 5.5])
    obstacles, paths = [], []
    for _ in range(rng.integers(1, 6)):
        radius = float(rng.uniform(0.05, 4.0))
        exponents = tuple(float(e) for e in rng.choice([1.0, 2.0, 4.0, 10.0], size=3))
        obstacles.append(
            Obstacle(
                axes=tuple(radius * rng.uniform(0.5, 1.5, 3)),
                exponents=exponents,
                protection_radius=radius * 2,
            )
        )
        kind = rng.integers(4)
        if kind == 0:
            paths.append(
                HarmonicPath.static(
                    tuple(
                        (start if rng.random() < 0.5 else goal) + rng.choice([0.0, radius], size=3)
                    )
                )
            )
        elif kind == 1:
            paths.append(
                HarmonicPath.line(tuple(rng.uniform(-20, 20, 3)), tuple(rng.uniform(-30, 30, 3)))
            )
        else:
            paths.append(
                HarmonicPath(
                    tuple(rng.uniform(0, 10, 3)),
                    velocity=tuple(rng.uniform(-2, 2, 3)),
                    amplitude=tuple(rng.uniform(0, 5, 3)),
                    frequency=tuple(rng.uniform(0, 3, 3)),
                    phase=tuple(rng.uniform(0, 6.3, 3)),
                    reverse_at=float(rng.uniform(0, 10)),
                )
            )
    return Scenario(
        name="random",
        obstacles=tuple(obstacles),
        path_sets=(tuple(paths),),
        start_noise=float(rng.choice([0.0, 1.0, 5.0])),
        max_steps=60,
    )


def _extreme(far: bool) -> Scenario:
    """Kilometres from the goal, or a 10 km obstacle and a 1 mm one crossing at 1 km/s."""
    if far:
        return Scenario(
            name="far",
            obstacles=(Obstacle.sphere(1.0), Obstacle.sphere(30.0)),
            path_sets=(
                (
                    HarmonicPath.static((5e4, 0.0, 0.0)),
                    HarmonicPath.line((-1e5, 1e5, 1e3), (1e3, -1e3, 0.0)),
                ),
            ),
            start=(1e5, -1e5, 3e4),
            goal=(-1e5, 1e5, 0.0),
            start_noise=100.0,
        )
    return Scenario(
        name="huge",
        obstacles=(Obstacle.sphere(1e4), Obstacle.sphere(1e-3)),
        path_sets=(
            (
                HarmonicPath.static((5.0, 6.0, -1e4)),
                HarmonicPath(
                    (5.0, 6.0, 5.0),
                    velocity=(1e3, 0.0, 0.0),
                    amplitude=(1e3, 1e3, 0.0),
                    frequency=(50.0, 50.0, 0.0),
                ),
            ),
        ),
    )


def test_100k_seeded_fuzzed_steps_are_finite():
    """A crowded world, 7 random ones and 2 extreme ones × 256 envs × 60 steps = 153,600
    wild steps."""
    rng = np.random.default_rng(2026)
    steps = 0
    for world in range(10):
        scenario = (
            _crowded()
            if world == 0
            else _extreme(world == 8)
            if world >= 8
            else _random_scenario(rng)
        )
        sim = DeconflictionSim(scenario, 256, IFDSConstants(kinematic_limits=bool(world % 2)))
        sim.reset(np.ones(256, bool), [np.random.default_rng(world * 1000 + i) for i in range(256)])
        for _ in range(60):
            action = rng.choice([-1e30, -3.0, -1.0, 0.0, 0.5, 1.0, 1e30, np.inf], size=(256, 3))
            reward, *_ = sim.step(action)
            steps += 256
            assert np.isfinite(reward).all() and np.isfinite(sim.observe()).all(), world
        for value in sim.metrics().values():
            assert np.isfinite(value).all()
    assert steps == 153_600
