"""Run-time assurance: the monitor's prediction, the shield's recovery and its hysteresis."""

import numpy as np
import pytest
from gymnasium.utils import seeding

from skyshield.attacks import AttackedPolicy, PGDAttack
from skyshield.envs.simulator import DeconflictionSim, params_to_action
from skyshield.errors import ConfigError
from skyshield.policies import FixedIFDSPlanner
from skyshield.rollout import rollout
from skyshield.safety import (
    HarmonicTracker,
    ReportTracker,
    ShieldConfig,
    ShieldedPolicy,
    extrapolate,
    predict_clearance,
)

HEAD_ON = """
name = "head-on"
start = [0, 2, 5]
start_noise = 0.0
goal = [10, 10, 5.5]
max_steps = 400

[[obstacles]]
shape = "sphere"
radius = 1.0
path = { kind = "line", start = [10, 10, 5.5], velocity = [-0.62, -0.5, -0.03] }

[[obstacles]]
shape = "sphere"
radius = 0.8
path = { kind = "line", start = [2, 9, 5], velocity = [0.3, -0.45, 0.0] }
"""


class WeakRepulsion:
    """Always the weakest repulsion and tangential flow the action space allows."""

    def predict(self, obs, deterministic=True):
        return np.tile(np.array([-1.0, -1.0, 0.0]), (np.atleast_2d(obs).shape[0], 1))


@pytest.fixture
def head_on(tmp_path):
    path = tmp_path / "head-on.toml"
    path.write_text(HEAD_ON)
    return str(path)


def _sim(scenario, n=3):
    sim = DeconflictionSim.from_options(scenario, n)
    sim.reset(np.ones(n, dtype=bool), [seeding.np_random(s)[0] for s in range(n)])
    return sim


def test_the_prediction_is_the_kernels_rollout_for_straight_line_intruders(head_on):
    horizon = 12
    sim = _sim(head_on)
    actions = np.array([[-1.0, -1.0, 0.0], [0.0, 0.3, -0.5], [0.9, -0.2, 0.4]])
    navs, gaps, closed = [], [], []
    for _ in range(60):
        navs.append(sim.navigation())
        before = sim.position
        sim.step(actions)
        offset = sim.position[:, None, :] - sim.obstacle_centres
        distance = np.linalg.norm(offset, axis=2)
        gaps.append((distance - navs[-1].radii).min(axis=1))
        # The gap less 0.5 s of the approach speed (the UAV's step velocity against the
        # intruder's), where they close.
        relative = (sim.position - before)[:, None, :] / sim.constants.dt
        relative = relative - sim.obstacle_velocities
        approach = -(offset * relative).sum(axis=2) / distance
        closed.append((distance - navs[-1].radii - 0.5 * np.maximum(approach, 0)).min(axis=1))
    gaps, closed = np.array(gaps), np.array(closed)
    for t in range(0, 60 - horizon, 7):
        # The compiled rollout (the default) is the simulator's own arithmetic (its compiled
        # step); the NumPy kernel agrees with it to float32-transcendental rounding.
        for reference, atol in ((False, 1e-12), (True, 1e-6)):
            predicted = predict_clearance(
                navs[t], actions[:, None, :], horizon, reference=reference
            )[:, 0]
            want = gaps[t : t + horizon].min(axis=0)
            np.testing.assert_allclose(predicted, want, rtol=0, atol=atol)
            allowed = predict_clearance(
                navs[t], actions[:, None, :], horizon, reference=reference, closing=0.5
            )[:, 0]
            want = closed[t : t + horizon].min(axis=0)
            np.testing.assert_allclose(allowed, want, rtol=0, atol=atol)
    assert (closed < gaps - 0.1).any()  # the intruders close: the allowance is felt
    # With a backup after the first step: the candidate, then the backup, is the rollout of
    # that sequence (checked against the first step alone being the candidate's).
    backup = predict_clearance(navs[0], actions[:, None, :], 1, backup=actions[0])
    np.testing.assert_allclose(backup, predict_clearance(navs[0], actions[:, None, :], 1))
    # Several candidates per UAV, a subset of the UAVs, and the look-ahead growth.
    both = np.stack([actions, actions[::-1]], axis=1)[1:]
    multi = predict_clearance(navs[0], both, horizon, rows=np.array([1, 2]))
    assert multi.shape == (2, 2)
    np.testing.assert_allclose(
        multi[:, 0],
        predict_clearance(navs[0], actions[1:, None], horizon, rows=np.array([1, 2]))[:, 0],
    )
    grown = predict_clearance(navs[0], actions[:, None, :], horizon, growth=1.0)
    assert (grown <= predict_clearance(navs[0], actions[:, None, :], horizon) + 1e-12).all()
    # A forecast's error bound shrinks the gap by itself; beyond its trusted steps an
    # intruder sets no constraint (none trusted at all: +inf).
    plain = extrapolate(navs[0], horizon)
    ball = np.full((horizon + 1, 3, 2), 0.25)
    spread = predict_clearance(
        navs[0], actions[:, None], horizon, None, plain._replace(spread=ball)
    )
    np.testing.assert_allclose(spread, predict_clearance(navs[0], actions[:, None], horizon) - 0.25)
    blind = plain._replace(steps=np.zeros((3, 2), dtype=int))
    assert np.isinf(predict_clearance(navs[0], actions[:, None], horizon, None, blind)).all()


MIXED_SHAPES = """
name = "mixed-shapes"
start = [0, 0, 5]
goal = [10, 10, 5.5]

[[obstacles]]
shape = "superquadric"
axes = [1.2, 0.8, 1.0]
exponents = [2.0, 1.5, 3.0]
path = { kind = "line", start = [4, 5, 5], velocity = [0.2, -0.3, 0.0] }

[[obstacles]]
shape = "cylinder"
radius = 0.8
half_height = 2.0
path = { kind = "line", start = [7, 3, 5], velocity = [-0.4, 0.4, 0.1] }

[[obstacles]]
shape = "sphere"
radius = 1.0
path = 3
"""


@pytest.mark.parametrize("scenario", ["test", "realistic", "mixed-shapes", "no-limits"])
def test_the_compiled_monitor_is_the_numpy_kernel(scenario, tmp_path):
    """The compiled rollout (:mod:`skyshield.envs.ifds_jit`) against the NumPy reference:
    random actions, a subset of UAVs, several candidates, the backup, the forecast's error
    bound and trusted steps, the growth, the closing allowance, a drift of the UAV's own
    motion, an onboard picture
    for the flow with a cross-check range; spheres,
    superquadrics and cylinders, with and without the kinematic limits."""
    physics = None
    if scenario == "mixed-shapes":
        scenario = str(tmp_path / "mixed.toml")
        (tmp_path / "mixed.toml").write_text(MIXED_SHAPES)
    elif scenario == "no-limits":
        scenario, physics = "test", {"kinematic_limits": False}
    n, horizon = 12, 40
    sim = DeconflictionSim.from_options(scenario, n, physics)
    sim.reset(np.ones(n, dtype=bool), [seeding.np_random(s)[0] for s in range(n)])
    rng = np.random.default_rng(7)
    for t in range(45):
        sim.step(rng.uniform(-1, 1, (n, 3)))
        if t % 11:
            continue
        nav = sim.navigation()
        n_obs = nav.centres.shape[1]
        forecast = extrapolate(nav, horizon, rng.normal(0, 0.2, nav.velocities.shape))
        forecast = forecast._replace(
            spread=np.abs(rng.normal(0, 0.1, (horizon + 1, n, n_obs))),
            steps=rng.integers(0, horizon + 1, (n, n_obs)),
        )
        rows = np.sort(rng.choice(n, 8, replace=False))
        actions = rng.uniform(-1, 1, (8, 3, 3))
        drift = rng.normal(0, 0.1, (horizon, n, 3))
        # An onboard picture the flow reads, off the forecast, and a cross-check range
        # within which it reads the forecast.
        pictured = forecast._replace(
            picture_centres=forecast.centres + rng.normal(0, 0.5, forecast.centres.shape),
            picture_velocities=forecast.velocities + rng.normal(0, 0.2, forecast.centres.shape),
            sensed_range=2.5,
        )
        for extra, used in (
            ({}, forecast),
            ({"backup": np.array([0.2, -0.3, 0.1])}, forecast),
            ({"growth": 0.3}, forecast),
            ({"closing": 0.2, "drift": drift}, forecast),
            ({"drift": drift}, forecast),
            ({}, pictured),
        ):
            args = (nav, actions, horizon, rows, used)
            compiled = predict_clearance(*args, **extra)
            reference = predict_clearance(*args, reference=True, **extra)
            assert np.isfinite(reference).any()
            np.testing.assert_array_equal(np.isinf(compiled), np.isinf(reference))
            finite = np.isfinite(reference)
            np.testing.assert_allclose(compiled[finite], reference[finite], atol=1e-6)


STEADY_WIND = """
[sensors]
gnss_noise = 0.0
gnss_vertical_noise = 0.0
odometry_noise = 0.0
odometry_bias_walk = 0.0
integrity = false  # it normalises by the (here zero) GNSS noise
wind_gust = 0.15
wind_time = 1.0e9  # a gust that does not change: a steady wind
report_period = 1
report_latency = 0
report_drop = 0.0
detection_range = 0.0
"""


def test_the_wind_estimate_and_the_prediction_with_it_follow_a_steady_wind(tmp_path):
    """With exact navigation and a steady wind, the estimator converges to the wind, and the
    prediction that drifts with it (held, ``wind_time`` → ∞) is the simulator's own flight
    among straight-line intruders, which the prediction without it is not."""
    from skyshield.safety import WindEstimator

    n, horizon = 4, 15
    path = tmp_path / "head-on-wind.toml"
    path.write_text(HEAD_ON + STEADY_WIND)
    sim = DeconflictionSim.from_options(str(path), n)
    sim.reset(np.ones(n, dtype=bool), [seeding.np_random(s)[0] for s in range(n)])
    wind = WindEstimator(time=1.0e9, gain=0.2)
    planner = np.tile(params_to_action(np.asarray(FixedIFDSPlanner().params)), (n, 1))
    previous = sim.navigation()
    navs, gaps = [], []
    for _ in range(60):
        navs.append(previous)
        sim.step(planner)
        nav = sim.navigation()
        wind.update(previous, planner, nav)
        offset = sim.position[:, None, :] - sim.obstacle_centres
        gaps.append((np.linalg.norm(offset, axis=2) - nav.radii).min(axis=1))
        previous = nav
    truth = sim._wind.velocity.T
    assert np.abs(truth).max() > 0.02  # the draw is a real wind
    np.testing.assert_allclose(wind.estimate, truth, atol=1e-4)  # the gust's tiny kicks
    gaps = np.array(gaps)
    t = 40
    drift = wind.forecast(horizon, sim.constants.dt)
    for reference in (True, False):
        args = (navs[t], planner[:, None, :], horizon)
        held = predict_clearance(*args, reference=reference, drift=drift)[:, 0]
        np.testing.assert_allclose(held, gaps[t : t + horizon].min(axis=0), atol=1e-4)
        still = predict_clearance(*args, reference=reference)[:, 0]
        assert np.abs(still - gaps[t : t + horizon].min(axis=0)).max() > 1e-2
    # A jump of the fix is no wind: that UAV's estimate restarts.
    moved = navs[-1].position + np.array([[5.0, 0.0, 0.0], [0, 0, 0], [0, 0, 0], [0, 0, 0]])
    jumped = navs[-1]._replace(position=moved)
    wind.update(navs[-2], planner, jumped)
    assert (wind.estimate[0] == 0).all() and (wind.estimate[1:] != 0).any()
    with pytest.raises(ValueError):
        WindEstimator(time=0.0)
    with pytest.raises(ValueError, match="drift must cover"):  # shorter than the horizon
        predict_clearance(navs[t], planner[:, None, :], horizon, drift=drift[:3])


#: The head-on scenario with its first intruder weaving (one harmonic per axis).
WEAVING = HEAD_ON.replace(
    'path = { kind = "line", start = [10, 10, 5.5], velocity = [-0.62, -0.5, -0.03] }',
    'path = { kind = "harmonic", centre = [6, 7, 5.3], velocity = [-0.3, -0.25, 0.0], '
    "amplitude = [1.2, 1.0, 0.2], frequency = [0.9, 0.9, 0.5], phase = [0.0, 1.57, 0.0] }",
)

STALE_REPORTS = """
[sensors]
gnss_noise = 0.0
gnss_vertical_noise = 0.0
odometry_noise = 0.0
odometry_bias_walk = 0.0
integrity = false
wind_gust = 0.0
report_period = 5
report_latency = 3
report_drop = 0.0
detection_range = 0.0
"""


def test_the_predicted_picture_is_the_one_the_flow_reads_and_predicts_the_flight(tmp_path):
    """Exact navigation, an intruder on a weaving path, reports every 5 steps 3 steps old:
    the picture predicted from the reports (the schedule learnt, the reports to come from
    the track model) is the simulator's picture 3 s ahead, and the prediction that rolls
    the flow on it is the simulator's own flight — which the prediction rolling the flow on
    the intruders' motion is not."""
    from skyshield.safety import PicturePredictor

    n, horizon = 4, 30
    path = tmp_path / "weaving.toml"
    path.write_text(WEAVING + STALE_REPORTS)
    sim = DeconflictionSim.from_options(str(path), n)
    sim.reset(np.ones(n, dtype=bool), [seeding.np_random(s)[0] for s in range(n)])
    planner = np.tile(params_to_action(np.asarray(FixedIFDSPlanner().params)), (n, 1))
    tracker, pictures = ReportTracker(), PicturePredictor()
    navs, predicted, gaps = [], [], []
    for _ in range(75):
        nav = sim.navigation()
        tracker.update(nav)
        pictures.update(nav)
        forecast = tracker.forecast(horizon)
        predicted.append((forecast, *pictures.forecast(horizon, tracker), tracker.explained))
        navs.append(nav)
        sim.step(planner)
        offset = sim.position[:, None, :] - sim.obstacle_centres
        gaps.append((np.linalg.norm(offset, axis=2) - nav.radii).min(axis=1))
    assert (pictures.period, pictures.latency) == (5, 3)
    gaps = np.array(gaps)
    for t in (20, 30, 40):
        forecast, centres, velocities, explained = predicted[t]
        assert explained.all()
        seen = np.stack([navs[t + k].centres for k in range(horizon + 1)])
        np.testing.assert_allclose(centres, seen, atol=1e-4)
        assert np.abs(forecast.centres - seen).max() > 0.05  # the picture is not the truth
        flown = gaps[t : t + horizon].min(axis=0)
        pictured = forecast._replace(picture_centres=centres, picture_velocities=velocities)
        for reference in (True, False):
            args = (navs[t], planner[:, None, :], horizon)
            on_picture = predict_clearance(*args, forecast=pictured, reference=reference)
            np.testing.assert_allclose(on_picture[:, 0], flown, atol=1e-4)
        on_motion = predict_clearance(navs[t], planner[:, None, :], horizon, forecast=forecast)
        assert np.abs(on_motion[:, 0] - flown).max() > 5e-3
    with pytest.raises(ValueError, match=r"nav\.reports"):
        PicturePredictor().update(_library_sim([1]).navigation())


def _library_sim(path_sets, n_steps=0):
    """The test scenario (curved library paths) with the given path sets, one per UAV."""
    sim = DeconflictionSim.from_options("test", len(path_sets))
    rngs = [seeding.np_random(s)[0] for s in range(len(path_sets))]
    sim.reset(np.ones(len(path_sets), dtype=bool), rngs, path_set=np.array(path_sets))
    return sim


def test_the_harmonic_track_model_forecasts_the_curved_library_paths():
    from skyshield.envs.paths import PATH_LIBRARY, evaluate_paths, stack_paths

    # Every path of the library but the reversing arc, each as one "intruder".
    params = stack_paths([PATH_LIBRARY[i] for i in range(1, 8)]).T[:, :, None]
    tracker, dt, horizon = HarmonicTracker(), 0.1, 80
    worst = 0.0
    for step in range(60):
        centres, velocities = evaluate_paths(params, np.array([step * dt]))
        nav = _nav(centres.transpose(2, 1, 0), velocities.transpose(2, 1, 0))
        tracker.update(nav)
        if step < tracker.min_reports - 1:
            continue
        forecast = tracker.forecast(horizon)
        times = (step + np.arange(horizon + 1)) * dt
        ahead = evaluate_paths(np.repeat(params, horizon + 1, axis=2), times)[0]
        error = np.abs(forecast.centres[:, 0] - ahead.transpose(2, 1, 0)).max()
        worst = max(worst, error)
    assert worst < 1e-6  # 8 s ahead, circles, orbits and weaving paths alike
    assert tracker.explained.all()
    # Reports that are a coarse extrapolation of stale messages (a 2 Hz broadcast held at
    # constant velocity between messages) are not explained: the shield then falls back.
    coarse = HarmonicTracker()
    for step in range(40):
        sent = step - step % 5
        centres, velocities = evaluate_paths(params, np.array([sent * dt]))
        centres = centres + velocities * (step - sent) * dt
        coarse.update(_nav(centres.transpose(2, 1, 0), velocities.transpose(2, 1, 0)))
    coarse.forecast(horizon)
    assert not coarse.explained[0, :6].any()  # the curved ones (the head-on line is a line)
    # A straight line is fitted as one: the forecast is the extrapolation.
    line = _nav(np.array([[[1.0, 2.0, 3.0]]]), np.array([[[0.5, -0.2, 0.1]]]))
    straight = HarmonicTracker()
    for k in range(10):
        straight.update(line._replace(centres=line.centres + k * dt * line.velocities))
    straight.forecast(1)
    assert (straight.frequencies() == 0).all() and straight.explained.all()
    np.testing.assert_allclose(
        straight.forecast(30).centres,
        extrapolate(line._replace(centres=line.centres + 9 * dt * line.velocities), 30).centres,
        atol=1e-9,
    )


def test_a_reversal_restarts_the_track_and_the_fit_recovers():
    from skyshield.envs.paths import PATH_LIBRARY, evaluate_paths, stack_paths

    params = stack_paths([PATH_LIBRARY[8]]).T[:, :, None]  # reverses at t = 8 s
    tracker, dt = HarmonicTracker(), 0.1
    shield = ShieldedPolicy(WeakRepulsion())  # its own tracker, fed the same reports
    counts, errors, trusted = [], [], []
    for step in range(120):
        centres, velocities = evaluate_paths(params, np.array([step * dt]))
        nav = _nav(centres.transpose(2, 1, 0), velocities.transpose(2, 1, 0))
        tracker.update(nav)
        shield.navigate(nav)
        counts.append(int(tracker.count[0, 0]))
        trusted.append(int(shield.forecast.steps[0, 0]))
        ahead = evaluate_paths(params, np.array([(step + 20) * dt]))[0].transpose(2, 1, 0)
        errors.append(np.abs(tracker.forecast(20).centres[20] - ahead).max())
    counts, errors, trusted = np.array(counts), np.array(errors), np.array(trusted)
    assert counts[81] == 1 and counts[80] == tracker.window  # the jump at t = 8.05 s
    assert errors[70] > 1.0  # 1 s after it: the reversal is not foreseen (docs/safety.md)
    assert errors[90:].max() < 1e-6  # a few reports after it, the fit is exact again
    # The shield trusts the fit 8 s ahead, the restarted track only as far as its fallback.
    config = shield.config
    assert trusted[40] == trusted[-1] == config.horizon
    assert trusted[81] == config.fallback_horizon
    assert shield.forecast.spread[:, 0, 0].max() == 0.0


def test_the_report_tracker_fits_stale_periodic_reports_exactly():
    """Reports every 5 steps, 3 steps old, one in ten lost, of the library's paths and of
    one at a frequency on no grid point: the fit on the raw reports forecasts them 8 s ahead
    to a millimetre."""
    from skyshield.envs.paths import PATH_LIBRARY, HarmonicPath, evaluate_paths, stack_paths
    from skyshield.envs.surveillance import Messages

    odd = HarmonicPath((5, 5, 5), (0.1, -0.2, 0), (1.5, 1.0, 0.5), (0.73, 1.37, 0.0))
    paths = [PATH_LIBRARY[i] for i in range(1, 8)] + [odd]
    params = stack_paths(paths).T[:, :, None]
    tracker, dt, horizon, period, latency = ReportTracker(), 0.1, 80, 5, 3
    rng = np.random.default_rng(0)
    last = {"p": None, "v": None, "t": np.zeros(len(paths))}
    worst = 0.0
    for step in range(90):
        p, v = evaluate_paths(params, np.array([max(step - latency, 0) * dt]))
        p, v = p.transpose(2, 1, 0), v.transpose(2, 1, 0)  # (1, N, 3)
        sent = (step % period == 0) & (rng.random(len(paths)) >= 0.1)
        if last["p"] is None:
            last["p"], last["v"] = p.copy(), v.copy()
        last["p"][0, sent], last["v"][0, sent] = p[0, sent], v[0, sent]
        last["t"][sent] = max(step - latency, 0) * dt
        age = step * dt - last["t"]
        picture = evaluate_paths(params, np.array([step * dt]))[0].transpose(2, 1, 0)
        reports = Messages(last["p"].copy(), last["v"].copy(), age[None], np.ones((1, 8), bool))
        tracker.update(_nav(picture, last["v"].copy())._replace(reports=reports))
        forecast = tracker.forecast(horizon)
        if step >= 45:  # every track has had its min_reports reports by now
            assert tracker.explained.all()
            times = (step + np.arange(horizon + 1)) * dt
            ahead = evaluate_paths(np.repeat(params, horizon + 1, axis=2), times)[0]
            worst = max(worst, np.abs(forecast.centres[:, 0] - ahead.transpose(2, 1, 0)).max())
    assert worst < 1e-3  # a millimetre 8 s ahead (the golden-section search's resolution)
    # A track whose picture the plausibility check moved (here: 1 m off) is not explained.
    moved = tracker.picture.copy()
    moved[0, 2] += 1.0
    tracker.picture = moved
    tracker.forecast(horizon)
    assert not tracker.explained[0, 2] and tracker.explained[0, [0, 1, 3]].all()


def test_the_report_tracker_restarts_at_a_manoeuvre_and_recovers():
    from skyshield.envs.paths import PATH_LIBRARY, evaluate_paths, stack_paths
    from skyshield.envs.surveillance import Messages

    params = stack_paths([PATH_LIBRARY[8]]).T[:, :, None]  # reverses at t = 8 s
    tracker, dt = ReportTracker(), 0.1
    explained, errors = [], []
    for step in range(0, 160):
        t = step * dt
        p, v = evaluate_paths(params, np.array([t - t % 0.5]))
        p, v = p.transpose(2, 1, 0), v.transpose(2, 1, 0)
        reports = Messages(p, v, np.array([[t % 0.5]]), np.ones((1, 1), bool))
        tracker.update(_nav(p + v * (t % 0.5), v)._replace(reports=reports))
        ahead = evaluate_paths(params, np.array([t + 2.0]))[0].transpose(2, 1, 0)
        errors.append(np.abs(tracker.forecast(20).centres[20] - ahead).max())
        explained.append(bool(tracker.explained[0, 0]))
    errors = np.array(errors)
    assert explained[60] and errors[30:60].max() < 1e-4  # before the reversal: exact
    assert errors[70] > 1.0  # 2 s ahead of it, the reversal is not foreseen
    assert explained[84] and not explained[85]  # the first report after it (8.5 s) restarts
    assert not any(explained[85:100])
    assert all(explained[100:]) and errors[100:].max() < 1e-4  # four reports on: exact again


def test_the_prediction_with_the_track_model_is_the_rollout_on_curved_paths():
    horizon = 40
    sim = _library_sim([0, 2, 6])  # path sets without the reversing arc
    actions = np.array([[-1.0, -1.0, 0.0], [0.0, 0.3, -0.5], [0.9, -0.2, 0.4]])
    tracker = HarmonicTracker()
    navs, forecasts, gaps = [], [], []
    for _ in range(60):
        navs.append(sim.navigation())
        tracker.update(navs[-1])
        forecasts.append(tracker.forecast(horizon))
        sim.step(actions)
        offset = sim.position[:, None, :] - sim.obstacle_centres
        gaps.append((np.linalg.norm(offset, axis=2) - navs[-1].radii).min(axis=1))
    gaps = np.array(gaps)
    for t in range(tracker.min_reports, 60 - horizon, 3):
        predicted = predict_clearance(navs[t], actions[:, None, :], horizon, None, forecasts[t])
        np.testing.assert_allclose(predicted[:, 0], gaps[t : t + horizon].min(axis=0), atol=1e-6)
        # Straight-line extrapolation of the same curved tracks is wrong by metres.
    straight = predict_clearance(navs[10], actions[:, None, :], horizon)[:, 0]
    assert np.abs(straight - gaps[10 : 10 + horizon].min(axis=0)).max() > 0.1


def _nav(centres, velocities):
    """Navigation data of UAVs far from ``(B, N, 3)`` intruders (for the track model)."""
    from skyshield.testing import navigation_data

    return navigation_data(centres, velocities)


def test_the_shield_keeps_the_weakest_repulsion_out_of_conflict_head_on(head_on):
    seeds = [0, 1, 2]
    alone, _ = rollout(WeakRepulsion(), head_on, seeds)
    assert all(r.conflicts > 0 for r in alone)  # unshielded, it flies into the intruder
    shield = ShieldedPolicy(WeakRepulsion())
    shielded, _ = rollout(shield, head_on, seeds)
    assert all(r.conflicts == 0 and r.reached_goal for r in shielded)
    stats = shield.episode_stats()
    assert (stats["interventions"] > 0).all() and (stats["switches"] >= 1).all()
    # The planner needs no preventive help: its nominal forecast never breaches, and with the
    # corrective level off the shield leaves it alone.
    planner = ShieldedPolicy(FixedIFDSPlanner(), ShieldConfig(escape=False))
    results, _ = rollout(planner, head_on, seeds)
    assert planner.episode_stats()["interventions"].sum() == 0
    assert [r.total_reward for r in results] == [
        r.total_reward for r in rollout(FixedIFDSPlanner(), head_on, seeds)[0]
    ]
    # Its pass comes within what an intruder inside the default envelope could close in
    # 0.5 s, so the corrective level escapes for a few steps, and only it.
    assured = ShieldedPolicy(FixedIFDSPlanner())
    flown, _ = rollout(assured, head_on, seeds)
    stats = assured.episode_stats()
    assert (stats["switches"] == 0).all() and (stats["escapes"] > 0).all()
    assert (stats["interventions"] == stats["escapes"]).all()
    assert all(r.conflicts == 0 and r.reached_goal for r in flown)
    # Every step it flew kept the margin against the reachable sets: none is unassured.
    assert (stats["unassured"] == 0).all()


class Constant:
    """The same action every step."""

    def __init__(self, action):
        self.action = np.asarray(action, dtype=np.float64)

    def predict(self, obs, deterministic=True):
        return np.tile(self.action, (np.atleast_2d(obs).shape[0], 1))


def test_the_performance_floor_lifts_a_dawdler_to_the_planner_and_keeps_the_efficient(head_on):
    seeds = [0, 1, 2]
    planner = [r.total_reward for r in rollout(FixedIFDSPlanner(), head_on, seeds)[0]]
    # The strongest repulsion with the weakest tangential flow: conflict-free, but a detour.
    dawdler = [1.0, -1.0, 0.0]
    alone = rollout(Constant(dawdler), head_on, seeds)[0]
    assert all(r.conflicts == 0 for r in alone)
    assert max(r.total_reward for r in alone) < min(planner) - 10
    # The preventive level and the floor alone: the dawdler's pass is close enough that the
    # corrective level would escape (tested with the head-on planner above).
    no_floor = ShieldedPolicy(Constant(dawdler), ShieldConfig(floor_steps=0, escape=False))
    unfloored = rollout(no_floor, head_on, seeds)[0]
    assert no_floor.episode_stats()["interventions"].sum() == 0  # safe: nothing to do
    assert [r.total_reward for r in unfloored] == [r.total_reward for r in alone]
    shield = ShieldedPolicy(Constant(dawdler), ShieldConfig(escape=False))
    floored = rollout(shield, head_on, seeds)[0]
    stats = shield.episode_stats()
    assert (stats["floored"] > 0).all() and (stats["interventions"] >= stats["floored"]).all()
    assert all(r.conflicts == 0 and r.reached_goal for r in floored)
    assert min(r.total_reward for r in floored) >= min(planner) - 0.5
    # An efficient policy (weakest repulsion, strongest tangential flow) keeps its lead.
    efficient = rollout(ShieldedPolicy(Constant([-1.0, 1.0, 0.0])), head_on, seeds)[0]
    assert min(r.total_reward for r in efficient) > max(planner) + 10
    with pytest.raises(ConfigError, match="floor_steps"):
        ShieldConfig(horizon=20, floor_steps=30)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("floor_slack", -0.1),
        ("floor_slack", float("nan")),
        ("selection", "closest"),
        ("stale_fallback_growth", -1.0),
        ("closing_time", float("nan")),
        ("stale_closing_time", -0.1),
        ("wind_time", -1.0),
        ("wind_gain", 0.0),
    ],
)
def test_bad_shield_settings_are_refused(field, value):
    with pytest.raises(ConfigError, match=field):
        ShieldConfig(**{field: value})


def test_the_report_tracker_refuses_bad_settings_and_plain_navigation_data():
    with pytest.raises(ValueError, match="min_reports"):
        ReportTracker(window=3, min_reports=4)
    tracker = ReportTracker()
    with pytest.raises(ValueError, match="before any update"):
        tracker.forecast(10)
    with pytest.raises(ValueError, match="no report yet"):
        tracker.state_at(np.zeros((1, 1)))
    from skyshield.safety import PicturePredictor

    with pytest.raises(ValueError, match="before any update"):
        PicturePredictor().forecast(10, tracker)
    plain = _nav(np.zeros((1, 1, 3)), np.zeros((1, 1, 3)))
    with pytest.raises(ValueError, match=r"nav\.reports"):
        tracker.update(plain)


def test_a_proposal_that_is_not_finite_is_replaced_by_the_recovery():
    class Broken:
        """The planner's action, with NaN in the first row and inf in the third."""

        def predict(self, obs, deterministic=True):
            action = np.tile(FixedIFDSPlanner().action, (np.atleast_2d(obs).shape[0], 1))
            action = action.astype(np.float64)
            action[0, 0], action[2, 1] = np.nan, np.inf
            return action

    sim = _sim("test")
    shield = ShieldedPolicy(Broken())
    shield.reset(3)
    for _ in range(5):
        shield.navigate(sim.navigation())
        action = shield.predict(sim.observe())
        assert np.isfinite(action).all()
        sim.step(action)
    stats = shield.episode_stats()
    assert stats["interventions"].tolist() == [5, 0, 5]
    assert shield.recovering.tolist() == [True, False, True]
    assert np.isfinite(stats["predicted_min_separation"]).all()


def test_hysteresis_bounds_switching(head_on):
    class Chattering:
        """Alternates weakest and planner-like parameters every step."""

        def __init__(self):
            self.t = 0

        def predict(self, obs, deterministic=True):
            self.t += 1
            weak = np.array([-1.0, -1.0, 0.0])
            strong = params_to_action(np.array([3.0, 1.5, 1.5]))
            return np.tile(weak if self.t % 2 else strong, (np.atleast_2d(obs).shape[0], 1))

    switches = {}
    # The preventive level's hysteresis (the corrective escape, on by default, keeps this
    # policy so far off that it never enters recovery).
    plain = {"growth": 0.0, "escape": False}
    for label, config in (
        ("none", ShieldConfig(15, 0.2, release_margin=0.2, release_steps=1, **plain)),
        ("hysteresis", ShieldConfig(15, 0.2, release_margin=0.6, release_steps=8, **plain)),
    ):
        shield = ShieldedPolicy(Chattering(), config)
        results, _ = rollout(shield, head_on, [0, 1, 2])
        stats = shield.episode_stats()
        steps = np.array([r.steps for r in results])
        switches[label] = stats["switches"]
        if label == "hysteresis":  # after a switch it holds for at least release_steps
            assert (stats["switches"] <= steps // config.release_steps + 1).all()
    assert switches["hysteresis"].sum() < switches["none"].sum()


def test_the_shield_wraps_an_attacked_policy_and_needs_the_navigation_data(head_on):
    from skyshield.agents import make_spec, train
    from skyshield.config import PRESETS

    config = PRESETS["smoke"].replace(episodes=3, exploration_episodes=2, hidden=(16, 16))
    agent = train([make_spec("ddpg", 0)], config)[0].agent
    shield = ShieldedPolicy(AttackedPolicy(agent, PGDAttack(2.0, steps=2)))
    assert shield.name.endswith("+ shield")
    results, _ = rollout(shield, head_on, [0, 1])
    assert all(np.isfinite(r.total_reward) for r in results)
    with pytest.raises(ConfigError, match="navigation data"):
        ShieldedPolicy(agent).predict(np.zeros((2, 9)))
    for bad in (
        {"horizon": 0},
        {"margin": -1.0},
        {"release_margin": 0.1},
        {"candidates": ()},
        {"candidates": ((5.0, 1.0, 1.0),)},
        {"growth": float("nan")},
        {"track": "kalman"},
        {"window": 3},
        {"fallback_horizon": 0},
        {"fallback_growth": -0.1},
    ):
        with pytest.raises(ConfigError):
            ShieldConfig(**bad)


def test_fly_shield_from_the_cli(head_on, tmp_path, capsys):
    import csv

    from skyshield.cli import main

    out = tmp_path / "fly"
    args = ["fly", "--scenario", head_on, "--episodes", "2", "--figures", "0", "--out", str(out)]
    assert main([*args, "--planner-params", "0.1", "0.1", "1.5", "--shield"]) == 0
    text = capsys.readouterr().out
    assert "ShieldedPolicy" in text and "shield" in text.splitlines()[1]
    rows = list(csv.DictReader(open(out / "episodes.csv", encoding="utf-8")))
    assert {"interventions", "floored", "escapes", "unassured", "predicted_min_separation"} <= set(
        rows[0]
    )
    assert all(int(r["conflicts"]) == 0 and int(r["interventions"]) > 0 for r in rows)


def test_evaluate_flies_every_method_also_behind_the_shield(head_on):
    from skyshield.evaluation.harness import AttackSpec, evaluate
    from skyshield.evaluation.methods import hindsight_candidates

    methods = {"IFDS planner": FixedIFDSPlanner(), "weak": WeakRepulsion()}
    rows = evaluate(
        methods,
        [AttackSpec("none"), AttackSpec("gnss-drift")],
        [0, 1],
        scenario=head_on,
        shield=ShieldConfig(),
    )
    by = {}
    for r in rows:
        by.setdefault((r["method"], r["attack"]), []).append(r)
    assert set(m for m, _ in by) == {
        "IFDS planner",
        "IFDS planner + shield",
        "weak",
        "weak + shield",
    }
    assert all(
        r["interventions"] == 0 for m, _ in by if not m.endswith("shield") for r in by[m, "none"]
    )
    # The planner needs no preventive help (its close pass is turned away from by the
    # corrective level, at about a point of reward); the weak policy does, and is kept out of
    # conflict clean.
    plain = [r["total_reward"] for r in by["IFDS planner", "none"]]
    shielded = by["IFDS planner + shield", "none"]
    assert all(r["conflicts"] == 0 for r in shielded)
    assert min(r["total_reward"] - p for r, p in zip(shielded, plain, strict=True)) > -2.0
    assert all(r["interventions"] > 0 and r["conflicts"] == 0 for r in by["weak + shield", "none"])
    assert any(r["conflicts"] > 0 for r in by["weak", "none"])
    assert hindsight_candidates(["DDPG", "DDPG + shield", "AR-DDPG α=0.1 + shield"]) == ["DDPG"]


def test_evaluate_screens_every_flight_through_the_track_check():
    from skyshield.evaluation.harness import AttackSpec, evaluate
    from skyshield.safety.plausibility import TrackPlausibility

    class Counting(TrackPlausibility):
        calls = 0

        def cross_check(self, *args, **kwargs):
            Counting.calls += 1
            return super().cross_check(*args, **kwargs)

    methods = {"IFDS planner": FixedIFDSPlanner()}
    spec, seeds = [AttackSpec("none")], [0, 1]
    rows = evaluate(methods, spec, seeds, scenario="realistic", track_check=Counting())
    steps = max(r["steps"] for r in rows)
    assert Counting.calls >= steps  # once per step of the flight
    checked = evaluate(methods, spec, seeds, scenario="realistic", track_check=Counting())
    assert [r["total_reward"] for r in checked] == [r["total_reward"] for r in rows]
    unchecked = evaluate(methods, spec, seeds, scenario="realistic")
    assert [r["total_reward"] for r in unchecked] != [r["total_reward"] for r in rows]


def test_reproduce_shield_is_an_evaluation_setting():
    from skyshield.config import apply_overrides
    from skyshield.evaluation.config import EVAL_PRESETS

    assert EVAL_PRESETS["paper"].shield is False
    assert apply_overrides(EVAL_PRESETS["smoke"], ["shield=true"]).shield is True


def test_wrappers_pass_on_only_the_hooks_their_policy_has():
    planner = FixedIFDSPlanner()
    attacked = AttackedPolicy(planner, PGDAttack(1.0, steps=2))
    assert not hasattr(attacked, "navigate") and not hasattr(attacked, "feedback")
    shield = ShieldedPolicy(attacked)
    assert callable(shield.navigate) and not hasattr(shield, "feedback")
    from skyshield.attacks import UniformNoiseAttack

    outer = AttackedPolicy(ShieldedPolicy(planner), UniformNoiseAttack(1.0))  # black-box
    assert outer.navigate.__self__.__class__ is ShieldedPolicy  # the shield's own hook


def test_a_rollout_stopped_below_a_bound_leaves_the_other_columns_exact():
    """stop_below: a candidate whose gap falls below it stops (its gap is then below the
    bound and at least its true minimum); every other candidate's gap is bit for bit the
    unbounded one."""
    sim = _sim("test", 6)
    for _ in range(30):
        sim.step(np.zeros((6, 3)))
    nav = sim.navigation()
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (6, 8, 3))
    full = predict_clearance(nav, actions, 80)
    bound = np.median(full, axis=1, keepdims=True)  # about half the candidates fall below
    stopped = predict_clearance(nav, actions, 80, stop_below=bound)
    below = full < bound
    assert below.any() and (~below).any()
    np.testing.assert_array_equal(stopped[~below], full[~below])
    assert np.all(stopped[below] < np.broadcast_to(bound, full.shape)[below])
    assert np.all(stopped[below] >= full[below])


def test_the_bounded_recovery_picks_the_argmax_of_every_candidates_gap():
    """The recovery prunes candidates that cannot be chosen; its choice and its gap are
    those of the full search (the backup's gap first, then the largest), on encounters
    hard enough that the planner's parameters often breach."""
    from skyshield.envs.encounters import standard_model

    sim = _sim(standard_model().scenario("test"), 12)
    shield = ShieldedPolicy(WeakRepulsion())
    shield.reset(12)
    checked = 0
    for _ in range(60):
        nav = sim.navigation()
        shield.navigate(nav)
        rows = np.arange(12)
        proposed = np.tile([-1.0, -1.0, 0.0], (12, 1))
        chosen, gaps = shield._recover(nav, rows, proposed)
        options = np.broadcast_to(shield.candidates, (12, len(shield.candidates), 3))
        every = shield._clearance(nav, options, rows)
        backup_safe = every[:, 0] >= shield.config.margin
        best = np.where(backup_safe, 0, every.argmax(axis=1))
        np.testing.assert_array_equal(chosen, shield.candidates[best])
        np.testing.assert_array_equal(gaps, every[np.arange(12), best])
        checked += int((~backup_safe).sum())
        sim.step(chosen)
    assert checked > 20  # the pruned search ran, not only the backup
