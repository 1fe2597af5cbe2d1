"""Realistic sensors, the surveillance channel, the plausibility check and GNSS integrity."""

import dataclasses

import numpy as np
import pytest
from gymnasium.utils import seeding

from skyshield.attacks import GhostIntruder, GNSSSpoofing, OffsetIntruder
from skyshield.envs.scenarios import get_scenario, scenario_from_dict
from skyshield.envs.sensors import CusumTest, EnvStreams, NavigationFilter, SensorModel, Wind
from skyshield.envs.simulator import DeconflictionSim
from skyshield.envs.surveillance import PARKED, Messages, Tracks
from skyshield.errors import ConfigError
from skyshield.policies import FixedIFDSPlanner
from skyshield.rollout import rollout
from skyshield.safety.plausibility import TrackPlausibility

MODEL = SensorModel()


def _sim(scenario, n, **kwargs):
    sim = DeconflictionSim.from_options(scenario, n, **kwargs)
    sim.reset(np.ones(n, dtype=bool), [seeding.np_random(s)[0] for s in range(n)])
    return sim


class Relocate:
    """Reports every intruder at a fixed offset (a test double for the surveillance hook)."""

    name, ghosts = "relocate", 0

    def __init__(self, offset):
        self.offset = np.asarray(offset, dtype=np.float64)

    def reset(self, mask):
        pass

    def broadcast(self, messages, own_position, centres, velocities):
        return messages._replace(position=messages.position + self.offset)


# ------------------------------------------------------------------ sensor statistics
def test_the_navigation_filter_tracks_the_truth_and_its_odometry_bias_drifts_as_a_random_walk():
    b, steps, dt = 2000, 400, 0.1
    rng, streams = np.random.default_rng(0), EnvStreams(b)
    nav = NavigationFilter(dataclasses.replace(MODEL, integrity=False), b, dt)
    true = np.zeros((3, b))
    nav.reset(np.ones(b, dtype=bool), true, true.copy())
    errors = []
    for _ in range(steps):
        true = true + np.array([[0.1], [0.05], [0.0]])  # 1 m/s along x, 0.5 along y
        fix = true + MODEL.gnss_sigma * rng.standard_normal(true.shape)
        errors.append(nav.update(true, fix, streams) - true)
    # The bias is a random walk: variance grows as σ_b² t per axis.
    expected = MODEL.odometry_bias_walk * np.sqrt(steps * dt)
    assert nav.bias.std() == pytest.approx(expected, rel=0.05)
    # The fused estimate's error stays near the fix noise (it neither drifts nor lags).
    late = np.stack(errors[200:])
    assert np.abs(late.mean()) < 0.005
    assert late[:, 0].std() < 1.5 * MODEL.gnss_noise


def test_wind_is_a_stationary_gust_with_the_stated_sigma_and_correlation_time():
    b, dt = 2000, 0.1
    streams = EnvStreams(b, 1)
    wind = Wind(MODEL, b, dt)
    wind.reset(np.ones(b, dtype=bool), streams)
    samples = np.stack([wind.step(streams).copy() for _ in range(300)])  # (T, 3, B)
    assert samples[:, 0].std() == pytest.approx(MODEL.wind_gust, rel=0.05)
    assert samples[:, 2].std() == pytest.approx(0.5 * MODEL.wind_gust, rel=0.05)
    lag = int(MODEL.wind_time / dt)
    a, c = samples[:-lag, 0].ravel(), samples[lag:, 0].ravel()
    assert np.corrcoef(a, c)[0, 1] == pytest.approx(np.exp(-1.0), abs=0.03)


def test_reports_arrive_at_the_stated_period_latency_and_loss_rate():
    n = 300
    sim = _sim("realistic", n)
    fresh, ages = [], []
    surveillance = sim._surveillance
    for _ in range(200):
        before = surveillance.track_time.copy()
        sim.step(np.zeros((n, 3)))
        fresh.append(surveillance.track_time != before)
        ages.append(sim.clock[:, None] - surveillance.track_time)
    rate = np.mean(fresh[20:])
    assert rate == pytest.approx((1 - MODEL.report_drop) / MODEL.report_period, rel=0.05)
    newest = np.stack(ages[20:])[np.stack(fresh[20:])]
    np.testing.assert_allclose(newest, MODEL.report_latency * 0.1, atol=1e-9)


def test_each_env_reports_with_its_own_latency_after_a_partial_reset():
    quiet = dataclasses.replace(
        get_scenario("realistic"),
        sensors=SensorModel(
            gnss_noise=0.0,
            gnss_vertical_noise=0.0,
            odometry_noise=0.0,
            odometry_bias_walk=0.0,
            integrity=False,
            wind_gust=0.0,
            report_drop=0.0,
            detection_noise=0.0,
            report_period=1,
            report_latency=3,
        ),
    )
    sim = _sim(quiet, 2)
    action = np.broadcast_to(FixedIFDSPlanner().action, (2, 3)).astype(np.float64)
    truth = []
    for step in range(20):
        if step == 10:  # env 1 starts again: the two clocks are out of phase from here on
            sim.reset(np.array([False, True]), [seeding.np_random(s)[0] for s in (0, 5)])
        sim.step(action)
        truth.append(sim.obstacle_centres.copy())
        if step >= 3:  # every report is the true traffic of three steps before
            np.testing.assert_allclose(sim._surveillance.track_position[0, :4], truth[-4][0])
        if step >= 14:
            np.testing.assert_allclose(sim._surveillance.track_position[1, :4], truth[-4][1])


def test_each_env_reads_exactly_its_own_generators_stream():
    streams = EnvStreams(3, 7)
    alone = [np.random.default_rng(np.random.SeedSequence([7, i])) for i in range(3)]
    read: dict[int, list] = {i: [] for i in range(3)}
    pattern = np.random.default_rng(0)
    for call in range(300):
        k = 700 if call == 150 else int(pattern.integers(1, 40))  # a block grows mid-stream
        rows = None
        if pattern.random() < 0.3:  # some calls draw for a few envs only (a reset)
            rows = np.sort(pattern.choice(3, size=int(pattern.integers(1, 3)), replace=False))
        out = streams.standard_normal((k,), rows)
        for j, i in enumerate(range(3) if rows is None else rows):
            read[i].append(out[j])
    for i in range(3):
        values = np.concatenate(read[i])
        np.testing.assert_array_equal(values, alone[i].standard_normal(values.size))


@pytest.mark.parametrize("track_check", [False, True])
def test_an_env_of_a_batch_flies_what_it_flies_alone_with_the_realistic_sensors(track_check):
    kwargs = {"track_check": TrackPlausibility()} if track_check else {}
    seeds = [3, 11, 4]
    batch, _ = rollout(FixedIFDSPlanner(), "realistic", seeds, **kwargs)
    for seed, result in zip(seeds, batch, strict=True):
        alone, _ = rollout(FixedIFDSPlanner(), "realistic", [seed], **kwargs)
        assert alone == [result]


def test_a_reset_of_one_env_leaves_the_others_noise_and_picture_as_they_were():
    from skyshield.envs.vector import DeconflictionVectorEnv

    action = np.broadcast_to(FixedIFDSPlanner().action, (2, 3)).astype(np.float64)

    def env0(reset_the_other):
        env = DeconflictionVectorEnv(
            2, scenario="realistic", autoreset_mode="Disabled", track_check=TrackPlausibility()
        )
        env.reset(seed=3)
        flown = []
        for step in range(60):
            if reset_the_other and step >= 10 and step % 3 == 0:
                env.reset(options={"reset_mask": np.array([False, True])})
            env.step(action)
            sim = env.sim
            now = (sim.position[0], sim.believed_position[0], sim.reported_centres[0])
            flown.append(tuple(np.array(x, copy=True) for x in now))
        return flown

    for a, b in zip(env0(False), env0(True), strict=True):
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)


def test_the_paper_scenarios_have_perfect_sensors_and_realistic_is_the_test_world_with_them():
    assert get_scenario("test").sensors is None and get_scenario("train").sensors is None
    realistic = get_scenario("realistic")
    assert realistic.sensors == SensorModel()
    assert realistic.path_sets == get_scenario("test").path_sets
    sim = _sim("test", 5)
    np.testing.assert_array_equal(sim.reported_centres, sim.obstacle_centres)
    assert sim.realistic is False and _sim("realistic", 2).realistic is True


def test_a_scenario_file_takes_a_sensors_table_and_rejects_unknown_keys():
    base = {"obstacles": [{"shape": "sphere", "radius": 1.0, "path": 1}]}
    assert scenario_from_dict({**base, "sensors": True}).sensors == SensorModel()
    model = scenario_from_dict({**base, "sensors": {"report_drop": 0.3}}).sensors
    assert model is not None and model.report_drop == 0.3
    with pytest.raises(ConfigError, match=r"sensors\.bogus"):
        scenario_from_dict({**base, "sensors": {"bogus": 1}})
    with pytest.raises(ConfigError, match="report_drop"):
        SensorModel(report_drop=1.0)
    # The integrity test normalises by the fix's noise: none, and it must be off.
    with pytest.raises(ConfigError, match=r"sensors\.integrity"):
        scenario_from_dict({**base, "sensors": {"gnss_noise": 0.0}})
    assert SensorModel(gnss_noise=0.0, integrity=False).integrity is False


def test_the_same_seeds_fly_the_same_noise():
    a, _ = rollout(FixedIFDSPlanner(), "realistic", range(6))
    b, _ = rollout(FixedIFDSPlanner(), "realistic", range(6))
    assert a == b
    clean, _ = rollout(FixedIFDSPlanner(), "test", range(6))
    assert [r.total_reward for r in a] != [r.total_reward for r in clean]


# ------------------------------------------------------------------ the surveillance hook
def test_reports_reach_the_flow_the_observation_and_the_navigation_data_alike():
    offset = np.array([0.0, 0.0, 40.0])  # every intruder reported far above: no repulsion
    attacked = _sim("test", 4, surveillance_attack=Relocate(offset))
    honest = _sim("test", 4)
    np.testing.assert_allclose(attacked.reported_centres, honest.obstacle_centres + offset)
    np.testing.assert_allclose(attacked.navigation().centres, honest.obstacle_centres + offset)
    obs_attacked, obs_honest = attacked.observe(), honest.observe()
    np.testing.assert_allclose(obs_attacked[:, 0:3], obs_honest[:, 0:3])  # own goal vector
    assert (obs_attacked[:, 5] - obs_honest[:, 5] > 30).all()  # the nearest one, 40 m up
    # The flow field reads the reports: with nothing near, it is the attraction alone,
    # the same flow as in a world whose obstacles really are far away.
    far = _sim("test", 4)
    far._centres = far._centres + offset[:, None, None]
    far._sense()
    true_gap = np.linalg.norm(attacked.position[:, None] - attacked.obstacle_centres, axis=2) - 1
    lowest = true_gap.min(axis=1)
    for _ in range(50):
        attacked.step(np.zeros((4, 3)))
        far.step(np.zeros((4, 3)))
        far._centres = far._centres + offset[:, None, None]
        far._sense()
        gap = np.linalg.norm(attacked.position[:, None] - attacked.obstacle_centres, axis=2) - 1
        lowest = np.minimum(lowest, gap.min(axis=1))
    np.testing.assert_allclose(attacked.position, far.position, atol=1e-9)
    # ... while conflicts are scored on the true obstacles (the reports are 40 m away).
    np.testing.assert_allclose(attacked.metrics()["min_separation"], lowest)
    assert lowest.min() < 5.0


def test_the_offset_attack_costs_separation_and_the_ghost_adds_a_report_slot():
    seeds = range(40)
    clean, _ = rollout(FixedIFDSPlanner(), "test", seeds)
    offset, _ = rollout(FixedIFDSPlanner(), "test", seeds, surveillance_attack=OffsetIntruder())
    assert np.mean([r.min_separation for r in offset]) < np.mean([r.min_separation for r in clean])
    sim = _sim("test", 3, surveillance_attack=GhostIntruder())
    assert sim.navigation().centres.shape == (3, 5, 3)
    np.testing.assert_allclose(sim.reported_centres[:, 4], PARKED)  # not engaged yet


@pytest.mark.parametrize("scenario", ["test", "train"])
def test_the_ghost_keeps_its_standoff_from_its_own_protection_sphere(scenario):
    # The ghost takes the first obstacle's shape, radius 1.0 on "test" and 1.5 on "train".
    attack = GhostIntruder(standoff=0.3)
    sim = _sim(scenario, 1, surveillance_attack=attack)
    gaps = []
    for _ in range(150):
        sim.step(FixedIFDSPlanner().action[None].astype(np.float64))
        ghost = sim.reported_centres[0, -1]
        if ghost[0] < PARKED:  # engaged
            radius = sim.navigation().radii[-1]
            gaps.append(np.linalg.norm(ghost - sim.position[0]) - radius)
    assert gaps, "the ghost never engaged"
    np.testing.assert_allclose(gaps, 0.3, atol=1e-9)


def test_the_cross_check_suppresses_a_ghost_and_returns_an_offset_track_to_the_detection():
    check = TrackPlausibility()
    check.reset(np.ones(1, dtype=bool))
    own = np.zeros((1, 3))
    real = np.array([[[1.5, 0.0, 0.0], [0.0, 2.0, 0.0]]])
    shifted = real + np.array([[[0.0, 0.0, 0.0], [0.0, 0.8, 0.0]]])
    tracks = np.concatenate([shifted, np.array([[[-1.2, 0.0, 0.0]]])], axis=1)
    picture = Tracks(tracks, np.zeros_like(tracks), np.ones((1, 3), dtype=bool))
    checked = check.cross_check(picture, real, np.ones((1, 2), dtype=bool), own, 3.0)
    np.testing.assert_allclose(checked.position[0, :2], real[0])  # confirmed / moved back
    np.testing.assert_allclose(checked.position[0, 2], PARKED)  # the ghost: nothing there


def _screened(check, positions, velocities, period=5):
    """Feed one slot's reports (one every ``period`` steps of 0.1 s, age 0) through
    ``check.screen`` as the surveillance channel does; the verdict on each report."""
    dt = 0.1
    last_p, last_v, last_t, known = np.zeros(3), np.zeros(3), 0.0, False
    verdicts = []
    for k, (p, v) in enumerate(zip(positions, velocities, strict=True)):
        for step in range(period):
            sent = step == period - 1
            clock = (k * period + step + 1) * dt
            message = Messages(
                np.asarray(p, dtype=float)[None, None],
                np.asarray(v, dtype=float)[None, None],
                np.zeros((1, 1)),
                np.array([[sent]]),
            )
            last = Messages(
                last_p[None, None], last_v[None, None], np.zeros((1, 1)), np.array([[known]])
            )
            accepted = bool(check.screen(last, message, np.array([[clock - last_t]]))[0, 0])
            if sent:
                verdicts.append(accepted)
                if accepted:
                    last_p, last_v, last_t, known = (
                        np.asarray(p, float),
                        np.asarray(v, float),
                        clock,
                        True,
                    )
    return verdicts


def test_the_kinematic_screen_rejects_a_jump_and_reacquires_only_a_reachable_track():
    velocity = np.array([1.0, 0.0, 0.0])
    times = 0.5 * np.arange(1, 25)
    straight = [velocity * t for t in times]
    jumped = [p + (np.array([0.0, 2.0, 0.0]) if k >= 6 else 0.0) for k, p in enumerate(straight)]
    check = TrackPlausibility(reacquire=2)
    check.reset(np.ones(1, dtype=bool))
    assert all(_screened(check, straight, [velocity] * len(straight)))
    check = TrackPlausibility(reacquire=2)
    check.reset(np.ones(1, dtype=bool))
    verdicts = _screened(check, jumped, [velocity] * len(jumped))
    assert verdicts[:6] == [True] * 6 and not verdicts[6]
    # Accepted again once the jump is within what the intruder could have flown since the
    # last accepted report (the tolerance grows with the time since): soon, not never.
    assert any(verdicts[7:]) and all(verdicts[6 + check.window + 3 :])
    # A track that teleports beyond what the intruder could reach is not reacquired.
    far = [p + (np.array([0.0, 40.0, 0.0]) if k >= 6 else 0.0) for k, p in enumerate(straight)]
    check = TrackPlausibility(reacquire=2)
    check.reset(np.ones(1, dtype=bool))
    verdicts = _screened(check, far[:10], [velocity] * 10)
    assert not any(verdicts[6:])
    fast = TrackPlausibility()
    fast.reset(np.ones(1, dtype=bool))
    assert _screened(fast, [np.zeros(3), 2.5 * velocity], [velocity, 5.0 * velocity]) == [
        True,
        False,
    ]


def test_a_velocity_spoof_is_rejected_from_its_third_report_and_true_velocities_never():
    speed = 1.5
    times = 0.5 * np.arange(1, 21)
    heading = np.array([np.cos(0.4), np.sin(0.4), 0.0])
    positions = [speed * heading * t for t in times]
    turned = speed * np.array([-heading[1], heading[0], 0.0])  # rotated 90° about z
    spoofed = TrackPlausibility()
    spoofed.reset(np.ones(1, dtype=bool))
    verdicts = _screened(spoofed, positions, [turned] * len(positions))
    assert verdicts[:2] == [True, True] and not any(verdicts[2:])
    honest = TrackPlausibility()
    honest.reset(np.ones(1, dtype=bool))
    assert all(_screened(honest, positions, [speed * heading] * len(positions)))
    # An intruder turning at the check's acceleration bound is never refuted.
    omega = 0.9 * 5.0 / speed  # rad/s: centripetal acceleration 0.9 · max_acceleration
    circle = [
        speed / omega * np.array([np.sin(omega * t), 1 - np.cos(omega * t), 0.0]) for t in times
    ]
    tangent = [speed * np.array([np.cos(omega * t), np.sin(omega * t), 0.0]) for t in times]
    turning = TrackPlausibility()
    turning.reset(np.ones(1, dtype=bool))
    assert all(_screened(turning, circle, tangent))


def test_the_velocity_spoof_is_flown_as_registered_and_screened_in_flight():
    from skyshield.attacks import VelocitySpoof, make_surveillance_attack

    assert isinstance(make_surveillance_attack("velocity-spoof"), VelocitySpoof)
    rejected = {}
    for label, attack in (("clean", None), ("spoofed", VelocitySpoof())):
        sim = _sim("realistic", 20, surveillance_attack=attack, track_check=TrackPlausibility())
        for _ in range(120):
            sim.step(FixedIFDSPlanner().predict(sim.observe()))
        rejected[label] = int(sim._surveillance.rejected.sum())
    # Clean realistic traffic (lost and stale reports) is never refuted; the spoof is.
    assert rejected["clean"] == 0 and rejected["spoofed"] > 20


def test_the_plausibility_check_restores_the_planner_against_a_ghost_in_the_realistic_scenario():
    seeds = range(60)
    clean, _ = rollout(FixedIFDSPlanner(), "realistic", seeds)
    ghost, _ = rollout(FixedIFDSPlanner(), "realistic", seeds, surveillance_attack=GhostIntruder())
    checked, _ = rollout(
        FixedIFDSPlanner(),
        "realistic",
        seeds,
        surveillance_attack=GhostIntruder(),
        track_check=TrackPlausibility(),
    )

    def free(results):
        return np.mean([r.conflict_free for r in results])

    assert free(ghost) < free(clean) - 0.1
    assert free(checked) > free(ghost) + 0.1


# ------------------------------------------------------------------ GNSS integrity
def test_the_cusum_false_alarm_rate_and_detection_delay_on_constructed_residuals():
    model = SensorModel()
    b, steps = 20000, 500
    rng = np.random.default_rng(3)
    test = CusumTest(b, model.integrity_drift, model.integrity_threshold)
    for _ in range(steps):  # clean: χ²(3) / 3 − 1 has mean 0
        test.update(rng.chisquare(3, b) / 3.0 - 1.0)
    assert test.alarm.mean() <= 0.01
    # A residual that grows by 0.01 m per step against a 0.02 m noise: detected within 30.
    test = CusumTest(b, model.integrity_drift, model.integrity_threshold)
    delay = np.full(b, -1)
    for t in range(100):
        bias = 0.01 * t / 0.02
        z = ((rng.standard_normal((3, b)) + bias) ** 2).sum(axis=0) / 3.0 - 1.0
        delay[test.update(z)] = t
    assert (delay >= 0).all() and np.percentile(delay, 99) <= 30


def test_the_integrity_monitor_flags_a_drift_spoof_soon_after_its_onset_and_not_clean_flights():
    seeds = range(100)
    clean, _ = rollout(FixedIFDSPlanner(), "realistic", seeds)
    assert sum(r.integrity_alarm >= 0 for r in clean) <= 1
    spoofed, _ = rollout(
        FixedIFDSPlanner(), "realistic", seeds, sensor=GNSSSpoofing("drift", onset=40, seed=2)
    )
    alarms = np.array([r.integrity_alarm for r in spoofed])
    assert (alarms > 40).all() and (alarms <= 70).all()
    # Navigating on dead reckoning after the alarm, the UAV still reaches the true goal.
    assert np.mean([r.reached_goal for r in spoofed]) >= 0.9
    off = get_scenario("realistic")
    off = dataclasses.replace(off, sensors=dataclasses.replace(off.sensors, integrity=False))
    hijacked, _ = rollout(
        FixedIFDSPlanner(), off, seeds, sensor=GNSSSpoofing("drift", onset=40, seed=2)
    )
    assert np.mean([r.reached_goal for r in hijacked]) <= 0.1


def test_the_spoof_onset_keeps_the_fix_clean_until_then():
    true = np.ones((2, 3))
    for onset in (0, 1, 3):  # the fixes of steps 0 … onset − 1 are clean, step onset's is not
        spoof = GNSSSpoofing("drift", onset=onset, seed=0)
        spoof.reset(np.ones(2, dtype=bool))
        fixes = [spoof.measure(true) for _ in range(6)]  # the reset's own measure, then steps
        for fix in fixes[:onset]:
            np.testing.assert_array_equal(fix, true)
        assert not np.allclose(fixes[onset], true)
    with pytest.raises(ConfigError, match="onset"):
        GNSSSpoofing("drift", onset=-1)
