"""Physics of the batched IFDS kernel (eqs 1–3, A1–A9) against its definition."""

import contextlib
import copy
import math

import numpy as np
import pytest

from skyshield.envs import ifds_jit
from skyshield.envs.ifds import (
    IFDSConstants,
    ifds_velocity,
    limit_velocity,
    obstacle_geometry,
    obstacle_weights,
    superquadric,
    tangent_direction,
)
from skyshield.envs.paths import PATH_LIBRARY, HarmonicPath, PathState, evaluate_paths, stack_paths
from skyshield.envs.scenarios import Obstacle, Scenario, get_scenario, training_scenario
from skyshield.envs.simulator import DeconflictionSim, action_to_params, params_to_action
from skyshield.testing.reference import ReferenceDeconfliction

PLANNER = params_to_action([1.0, 1.5, 1.5])


def far_away_scenario(start_noise: float = 0.0) -> Scenario:
    # The IFDS influence decays only like Γ^{-1/ρ}: an obstacle 1 km away still removes
    # ~0.4% of the normal velocity component. At 1e15 m (Γ clipped at 1e30) the normal term
    # is ~1e-11 and the tangential one ~1e-8 of the speed.
    return Scenario(
        name="empty",
        obstacles=(Obstacle.sphere(1.0),),
        path_sets=((HarmonicPath.static((1e15, 1e15, 1e15)),),),
        start_noise=start_noise,
    )


def fly(sim: DeconflictionSim, action=PLANNER, steps: int = 500):
    """Positions and per-step flags until every episode ended."""
    b = sim.num_envs
    positions, done, end = [sim.position], np.zeros(b, bool), np.full(b, -1)
    for k in range(steps):
        _, term, trunc = sim.step(np.tile(action, (b, 1)))
        positions.append(sim.position)
        newly = (term | trunc) & ~done
        end[newly] = k + 1
        done |= newly
        if done.all():
            break
    return np.stack(positions), end


def test_no_obstacle_flies_straight_to_goal_in_expected_steps():
    sc = far_away_scenario()
    sim = DeconflictionSim(sc, 1)
    sim.reset(np.ones(1, bool), [np.random.default_rng(0)])
    positions, end = fly(sim)
    distance = np.linalg.norm(np.subtract(sc.goal, sc.start))
    expected = math.ceil((distance - sc.goal_tolerance) / 0.1)  # speed C = 1, ΔT = 0.1
    assert end[0] == expected
    path = positions[: end[0] + 1, 0]
    direction = (np.array(sc.goal) - np.array(sc.start)) / distance
    off_line = (path - sc.start) - np.outer((path - sc.start) @ direction, direction)
    assert np.abs(off_line).max() < 1e-6
    assert np.allclose(np.linalg.norm(np.diff(path, axis=0), axis=1), 0.1, rtol=1e-6)


def test_weights_are_non_negative_and_sum_to_one():
    rng = np.random.default_rng(1)
    gamma = np.concatenate(
        [rng.uniform(0, 3, (5, 200)), np.ones((5, 10)), 10.0 ** rng.uniform(-3, 30, (5, 50))],
        axis=1,
    )
    gamma[:, :5] = 1.0  # several obstacles touching at once
    w = obstacle_weights(gamma)
    assert np.all(w >= 0) and np.all(np.isfinite(w))
    assert np.allclose(w.sum(axis=0), 1.0)
    assert np.all(obstacle_weights(gamma[:1]) == 1.0)  # one obstacle: w = 1 (A3)


def test_weights_match_eq_a3_away_from_surfaces():
    gamma = np.array([[2.0], [5.0], [1.5]])
    g = gamma[:, 0] - 1.0
    raw = [np.prod([g[i] / (g[i] + g[n]) for i in range(3) if i != n]) for n in range(3)]
    assert np.allclose(obstacle_weights(gamma)[:, 0], np.array(raw) / sum(raw))


def test_tangent_is_unit_and_orthogonal_to_the_gradient():
    rng = np.random.default_rng(2)
    grad = rng.normal(size=(3, 4, 300))
    grad[:2, 0, :50] = 0.0  # straight above/below a centre
    theta = rng.uniform(0.1, 3.0, 300)
    h = tangent_direction(grad, theta)
    assert np.allclose(np.linalg.norm(h, axis=0), 1.0)
    assert np.abs(np.einsum("inb,inb->nb", h, grad)).max() < 1e-12
    # ϑ = 0 gives ĥ1 = [Γy, −Γx, 0] / |·| (eq A5)
    h0 = tangent_direction(grad[:, 1:2, :5], np.zeros(5))
    h1 = np.stack([grad[1, 1, :5], -grad[0, 1, :5], np.zeros(5)])
    assert np.allclose(h0[:, 0], h1 / np.linalg.norm(h1, axis=0))


def test_superquadric_is_one_on_the_surface_and_radial_distance_is_exact():
    axes = np.array([[1.5, 0.8, 1.0]]).T[:, :, None]
    for exponents in ([1.0, 1.0, 1.0], [1.0, 1.0, 4.0], [4.0, 4.0, 4.0]):
        e = np.array([exponents]).T[:, :, None]
        rng = np.random.default_rng(3)
        direction = rng.normal(size=(3, 100))
        direction /= np.linalg.norm(direction, axis=0)
        # the surface point along each direction, found by bisection on Γ
        lo, hi = np.zeros(100), np.full(100, 10.0)
        for _ in range(80):
            mid = (lo + hi) / 2
            g, _ = superquadric((direction * mid)[:, None, :], axes, e)
            lo, hi = np.where(g[0] < 1, mid, lo), np.where(g[0] < 1, hi, mid)
        surface = (lo + hi) / 2
        gamma, _ = superquadric((direction * surface)[:, None, :], axes, e)
        assert np.allclose(gamma, 1.0, atol=1e-9)
        point = direction * (surface + 0.7)
        geometry = obstacle_geometry(point, np.zeros((3, 1, 100)), axes, e)
        assert np.allclose(geometry.surface_distance[0], 0.7, atol=1e-6)


def test_gradient_matches_finite_differences():
    axes = np.array([[1.2, 1.0, 0.7]]).T[:, :, None]
    e = np.array([[1.0, 2.0, 3.0]]).T[:, :, None]
    offset = np.random.default_rng(4).normal(size=(3, 1, 20))
    _, grad = superquadric(offset, axes, e)
    for j in range(3):
        step = np.zeros((3, 1, 1))
        step[j] = 1e-6
        fd = superquadric(offset + step, axes, e)[0] - superquadric(offset - step, axes, e)[0]
        assert np.allclose(grad[j], fd / 2e-6, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "numpy"])
def test_kernel_matches_the_straightforward_reference(compiled):
    with contextlib.nullcontext() if compiled else ifds_jit.disabled():
        fly_against_the_reference()


def fly_against_the_reference():
    sc = get_scenario("test")
    s = len(sc.path_sets)
    rng = np.random.default_rng(5)
    starts = np.array(sc.start) + rng.uniform(-1, 1, (s, 3))
    sim = DeconflictionSim(sc, s)
    sim.reset(
        np.ones(s, bool),
        [np.random.default_rng(i) for i in range(s)],
        path_set=np.arange(s),
        start=starts,
    )
    refs = [ReferenceDeconfliction(sc) for _ in range(s)]
    for k in range(s):
        refs[k].reset(starts[k], k)
    done = np.zeros(s, bool)
    for _ in range(150):
        action = rng.uniform(-1, 1, (s, 3))
        reward, term, trunc = sim.step(action)
        obs = sim.observe()
        for k in np.flatnonzero(~done):
            ref_obs, ref_reward, ref_term, _ = refs[k].step(action[k])
            assert np.abs(refs[k].position - sim.position[k]).max() < 1e-5
            assert abs(ref_reward - reward[k]) < 1e-5
            assert np.abs(ref_obs - obs[k]).max() < 1e-4
            assert ref_term == term[k]
        done |= term | trunc


def test_kinematic_limits_hold_on_every_step():
    c = IFDSConstants()
    sim = DeconflictionSim(get_scenario("test"), 64, c)
    sim.reset(np.ones(64, bool), [np.random.default_rng(i) for i in range(64)])
    rng = np.random.default_rng(6)
    previous = sim._dir.copy()
    for _ in range(200):
        before = sim.position
        sim.step(rng.uniform(-1, 1, (64, 3)))
        velocity = (sim.position - before) / c.dt
        speed = np.linalg.norm(velocity, axis=1)
        assert np.all(speed <= c.max_speed + 1e-9)
        direction = velocity / speed[:, None]
        heading = np.arctan2(direction[:, 1], direction[:, 0])
        heading_prev = np.arctan2(previous[1], previous[0])
        turn = np.abs((heading - heading_prev + np.pi) % (2 * np.pi) - np.pi)
        climb = np.arcsin(np.clip(direction[:, 2], -1, 1))
        climb_prev = np.arcsin(np.clip(previous[2], -1, 1))
        assert np.all(np.degrees(turn) <= c.max_turn_deg + 1e-6)
        assert np.all(np.degrees(np.abs(climb - climb_prev)) <= c.max_turn_deg + 1e-6)
        assert np.all(np.degrees(climb) >= c.min_climb_deg - 1e-6)
        previous = direction.T


def test_limit_velocity_turns_by_exactly_the_limit_and_keeps_heading_when_vertical():
    c = IFDSConstants()
    prev = np.array([[1.0], [0.0], [0.0]])
    v, d = limit_velocity(np.array([[0.0], [3.0], [0.0]]), prev, c)  # 90° turn asked
    assert np.isclose(np.degrees(np.arctan2(d[1, 0], d[0, 0])), 10.0)
    assert np.isclose(np.linalg.norm(v), 3.0)
    v, d = limit_velocity(np.array([[0.0], [0.0], [9.0]]), prev, c)  # straight up
    assert np.isclose(np.degrees(np.arcsin(d[2, 0])), 10.0) and d[1, 0] == 0.0
    assert np.isclose(np.linalg.norm(v), c.max_speed)
    off = IFDSConstants(kinematic_limits=False)
    v, _ = limit_velocity(np.array([[0.0], [3.0], [0.0]]), prev, off)
    assert np.allclose(v[:, 0], [0.0, 3.0, 0.0])


def test_head_on_obstacle_is_avoided_by_the_planner():
    sc = training_scenario()
    head_on = [p.name for s in sc.path_sets for p in s].index("head-on")
    # Without avoidance the straight path would hit it:
    t = np.arange(0, 20, 0.1)
    straight = np.array(sc.start) + np.outer(
        np.minimum(t, 12.8),
        (np.subtract(sc.goal, sc.start)) / np.linalg.norm(np.subtract(sc.goal, sc.start)),
    )
    centres, _ = evaluate_paths(stack_paths([PATH_LIBRARY[7]]).T[:, :, None].repeat(len(t), 2), t)
    assert (np.linalg.norm(straight.T - centres[:, 0], axis=0) - 1.5).min() < 0
    sim = DeconflictionSim(sc, 1)
    sim.reset(np.ones(1, bool), [np.random.default_rng(0)], path_set=head_on, start=sc.start)
    fly(sim)
    assert sim.conflicts[0] == 0 and sim.steps_in_conflict[0] == 0
    assert sim.reached_goal[0] and sim.min_separation[0] > 0


def test_path_state_matches_closed_form_and_its_velocity_is_the_derivative():
    paths = [
        *PATH_LIBRARY.values(),
        HarmonicPath((0, 0, 0), amplitude=(1, 0, 0), frequency=(1, 0, 0), reverse_at=3.05),
    ]
    params = stack_paths(paths).T[:, :, None].repeat(2, axis=2)  # (P, N, 2)
    state = PathState(np.zeros_like(params), 0.1)
    state.reset(np.arange(2), params)
    for k in range(1, 501):
        t = np.full(2, k * 0.1)
        centres, velocities = state.advance(t)
        exact, exact_v = evaluate_paths(params, t)
        assert np.abs(centres - exact).max() < 1e-9
        assert np.abs(velocities - exact_v).max() < 1e-9
    t = np.array([2.0, 9.0])
    eps = 1e-6
    plus, _ = evaluate_paths(params, t + eps)
    minus, _ = evaluate_paths(params, t - eps)
    _, rate = evaluate_paths(params, t)
    assert np.allclose((plus - minus) / (2 * eps), rate, atol=1e-6)


@pytest.mark.parametrize("number", sorted(PATH_LIBRARY))
def test_library_paths_follow_their_table(number):
    t = 1.7
    table = {
        1: (5 + 2 * math.cos(t), 5 + 2 * math.sin(t), 5),
        2: (9 - 0.5 * t, 9 - 0.5 * t, 5.5 + math.sin(2 * t)),
        3: (5, 10 - t, 5.5 + math.sin(2 * t)),
        4: (6 + 3 * math.cos(0.5 * t), 6 + 3 * math.sin(0.5 * t), 5 + math.sin(2 * t)),
        5: (5 + 3 * math.sin(0.5 * t), 8 + 3 * math.cos(0.5 * t), 5 + math.sin(0.5 * t)),
        6: (5 + 3 * math.sin(0.5 * t), 6 + math.cos(0.5 * t), 5 + math.sin(0.5 * t)),
        7: (10 - t, 10 - t, 5),
        8: (3 + 5 * math.sin(math.pi / 2 + 0.3 * t), 10 + 5 * math.cos(math.pi / 2 + 0.3 * t), 5),
    }
    centre, _ = evaluate_paths(PATH_LIBRARY[number].as_array()[:, None, None], np.array([t]))
    assert np.allclose(centre[:, 0, 0], table[number])


def superquadric_scenario() -> Scenario:
    """A superquadric, a cylinder and a sphere (the compiled kernels' general branch)."""
    return Scenario(
        name="mixed-shapes",
        obstacles=(
            Obstacle((1.2, 0.8, 1.0), (2.0, 1.5, 3.0), 1.2, "superquadric"),
            Obstacle((0.8, 0.8, 2.0), (1.0, 1.0, 4.0), 0.8, "cylinder"),
            Obstacle.sphere(1.0),
        ),
        path_sets=(
            (
                HarmonicPath.line((4, 5, 5), (0.2, -0.3, 0.0)),
                HarmonicPath.line((7, 3, 5), (-0.4, 0.4, 0.1)),
                PATH_LIBRARY[3],
            ),
        ),
    )


def flown_states(scenario: Scenario, physics: dict | None = None, n: int = 24, steps: int = 150):
    """A sim of ``n`` UAVs flying random actions, at every step (after the step, before the
    ended episodes restart: the collisions and the goals reached are among the states)."""
    sim = DeconflictionSim.from_options(scenario, n, physics)
    sim.reset(np.ones(n, bool), [np.random.default_rng(i) for i in range(n)])
    rng = np.random.default_rng(3)
    for _ in range(steps):
        _, term, trunc = sim.step(rng.uniform(-1, 1, (n, 3)))
        yield sim
        if (term | trunc).any():
            sim.reset(term | trunc, [np.random.default_rng(100 + i) for i in range(n)])


@pytest.mark.parametrize("case", ["test", "realistic", "mixed-shapes", "no-limits"])
def test_the_compiled_step_is_the_numpy_kernel(case):
    """The simulator's compiled kernels (:mod:`skyshield.envs.ifds_jit`) against the NumPy
    reference of :mod:`skyshield.envs.ifds`, on the states of a flight: the geometry and the
    paths bit for bit where they are (ellipsoids; every path), the flow and the limits to
    the float32 rounding of the reference's transcendentals."""
    scenario = {"mixed-shapes": superquadric_scenario(), "no-limits": "test"}.get(case, case)
    physics = {"kinematic_limits": False} if case == "no-limits" else None
    rng = np.random.default_rng(11)
    for sim in flown_states(scenario, physics):
        args = (sim._believed, sim._rep_centres, sim._rep_axes, sim._rep_exponents)
        compiled, reference = ifds_jit.obstacle_geometry(*args), obstacle_geometry(*args)
        observation = sim.observe()
        compiled_sim, reference_sim = copy.deepcopy(sim), copy.deepcopy(sim)
        reward = compiled_sim._reward_and_conflicts()
        with ifds_jit.disabled():
            np.testing.assert_array_equal(observation, sim.observe())
            np.testing.assert_array_equal(reward, reference_sim._reward_and_conflicts())
        for key, value in reference_sim.metrics().items():
            np.testing.assert_array_equal(compiled_sim.metrics()[key], value)
        np.testing.assert_array_equal(compiled_sim._inside, reference_sim._inside)
        for got, want in zip(compiled, reference, strict=True):
            if case == "mixed-shapes":
                np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
            else:
                np.testing.assert_array_equal(got, want)
        params = action_to_params(rng.uniform(-1, 1, (sim.num_envs, 3)))
        flow = (sim._believed, sim._goal, sim._rep_centres, sim._rep_velocities)
        shapes = (sim._rep_axes, sim._rep_exponents)
        velocity, direction = ifds_jit.flow_velocity(
            *flow, *shapes, params, sim._dir, sim.constants, geometry=reference
        )
        commanded = ifds_velocity(*flow, *shapes, *params.T, sim.constants, geometry=reference)
        want_velocity, want_direction = limit_velocity(commanded, sim._dir, sim.constants)
        np.testing.assert_allclose(velocity, want_velocity, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(direction, want_direction, rtol=1e-5, atol=1e-6)


def test_compiled_paths_are_the_numpy_paths_bit_for_bit():
    paths = [
        *PATH_LIBRARY.values(),
        HarmonicPath((0, 0, 0), amplitude=(1, 0, 0), frequency=(1, 0, 0), reverse_at=3.05),
    ]
    params = stack_paths(paths).T[:, :, None].repeat(3, axis=2)  # (P, N, 3)
    compiled, reference = PathState(params.copy(), 0.1), PathState(params.copy(), 0.1)
    compiled.reset(np.arange(3), params)
    reference.reset(np.arange(3), params)
    start = np.array([0, 7, 29])  # the clocks cross the reversals at different steps
    for k in range(1, 121):
        t = (start + k) * 0.1
        got = compiled.advance(t)
        with ifds_jit.disabled():
            want = reference.advance(t)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)


def test_the_compiled_sim_flies_the_numpy_sims_episodes():
    """Whole episodes, both kernels, same seeds: the trajectories agree far below any
    physical effect and end at the same steps with the same metrics."""

    def run():
        sim = DeconflictionSim(get_scenario("test"), 32)
        sim.reset(np.ones(32, bool), [np.random.default_rng(i) for i in range(32)])
        positions, end = fly(sim, steps=300)
        return positions, end, sim.metrics()

    positions, end, metrics = run()
    with ifds_jit.disabled():
        want_positions, want_end, want_metrics = run()
    np.testing.assert_array_equal(end, want_end)
    assert (end > 0).all()
    np.testing.assert_allclose(positions, want_positions, atol=1e-6)
    for key in ("conflicts", "steps_in_conflict", "reached_goal", "steps"):
        np.testing.assert_array_equal(metrics[key], want_metrics[key])
    np.testing.assert_allclose(metrics["min_separation"], want_metrics["min_separation"], atol=1e-6)
