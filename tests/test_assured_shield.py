"""The assured shield: reachable sets, the escape, the protection level and its guarantee.

The guarantee under test (docs/safety.md, "The guarantee"): with exact sensing of the
ownship, every step the shield flies *assured* (the flown choice keeps the margin against
every intruder's reachable set over its first look-ahead step) is followed by a step
without a loss of separation, for any intruder that stays inside its declared envelope.
"""

import numpy as np
import pytest
from gymnasium.utils import seeding
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skyshield.attacks import GNSSSpoofing
from skyshield.envs.encounters import get_encounter_model
from skyshield.envs.ifds import IFDSConstants
from skyshield.envs.intruders import Envelope, TabulatedTraffic
from skyshield.envs.simulator import DeconflictionSim
from skyshield.errors import ConfigError
from skyshield.policies import FixedIFDSPlanner
from skyshield.safety import ShieldConfig, ShieldedPolicy
from skyshield.safety.escape import escape_commands, fly_commands
from skyshield.safety.reach import DEFAULT_ENVELOPE, reach_gap, reachable_sets
from skyshield.testing import navigation_data

DT = 0.1
STEPS = 160
#: The envelope every scripted intruder declares and stays inside (the reachable sets do not
#: use a turn rate: it is left unbounded).
ENVELOPE = Envelope(max_speed=4.0, max_acceleration=2.0, max_turn_rate=1e6)
MODEL = get_encounter_model("standard")
START = np.array(MODEL.scenario().start)
HEADING = np.subtract(MODEL.scenario().goal, START) / np.linalg.norm(
    np.subtract(MODEL.scenario().goal, START)
)
SIDE = np.cross([0.0, 0.0, 1.0], HEADING) / np.linalg.norm(np.cross([0.0, 0.0, 1.0], HEADING))


class ScriptedTraffic(TabulatedTraffic):
    """Env ``i`` flies ``(K, N, T + 1, 3)`` intruder trajectories ``i``, each intruder
    declaring :data:`ENVELOPE`."""

    def __init__(self, positions: np.ndarray, velocities: np.ndarray) -> None:
        self.table = positions, velocities
        super().__init__(positions.shape[1], positions.shape[2] - 1)

    def bind(self, num_envs: int, dt: float) -> None:
        super().bind(num_envs, dt)
        declared = (ENVELOPE.max_speed, ENVELOPE.max_acceleration)
        self.declared_envelope = np.tile(declared, (num_envs, self.num_intruders, 1))

    def fill(self, idx, rngs):
        positions, velocities = (a[np.asarray(idx)] for a in self.table)
        return positions, velocities, np.full(len(idx), self.max_steps)


def integrate(start: np.ndarray, velocity: np.ndarray, accelerations: np.ndarray):
    """``(T + 1, 3)`` positions and velocities from ``start`` and ``velocity`` under
    ``(T, 3)`` accelerations, held inside :data:`ENVELOPE` (the speed clamped, the
    acceleration scaled to 95% of its limit at most)."""
    a = np.asarray(accelerations, dtype=np.float64)
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    a = a * np.minimum(1.0, 0.95 * ENVELOPE.max_acceleration / np.maximum(norm, 1e-12))
    v = [np.asarray(velocity, dtype=np.float64)]
    for step in a:
        nxt = v[-1] + step * DT
        speed = np.linalg.norm(nxt)
        v.append(nxt * min(1.0, 0.95 * ENVELOPE.max_speed / max(speed, 1e-12)))
    v = np.array(v)
    p = np.asarray(start, dtype=np.float64) + np.concatenate(
        [np.zeros((1, 3)), np.cumsum(0.5 * (v[1:] + v[:-1]) * DT, axis=0)]
    )
    return p, v


def straight_through(meet_at: float, velocity, offset=(0.0, 0.0, 0.0)):
    """An intruder at constant ``velocity`` that reaches the ownship's nominal position at
    ``meet_at`` seconds (plus ``offset``)."""
    velocity = np.asarray(velocity, dtype=np.float64)
    meet = START + HEADING * meet_at + np.asarray(offset)
    return integrate(meet - velocity * meet_at, velocity, np.zeros((STEPS, 3)))


def last_moment_turn():
    """Flying the other way 3 m to the side, it turns onto the ownship at 4 s, at the
    envelope's acceleration, 1.5 s before they would have passed."""
    velocity = -2.0 * HEADING
    pass_at = 5.5
    p0 = START + HEADING * pass_at + 3.0 * SIDE - velocity * pass_at
    a = np.zeros((STEPS, 3))
    a[40:70] = -2.0 * SIDE
    return integrate(p0, velocity, a)


WORST_CASES = {
    "head-on": [straight_through(6.0, -2.0 * HEADING)],
    "overtaking": [straight_through(6.0, 3.0 * HEADING)],
    "converging from above": [straight_through(6.0, 0.5 * HEADING + [0.0, 0.0, -2.0])],
    "two pinching": [
        straight_through(6.0, 2.0 * SIDE, offset=0.3 * SIDE),
        straight_through(6.0, -2.0 * SIDE, offset=-0.3 * SIDE),
    ],
    "turn at the last moment": [last_moment_turn()],
}


class WeakRepulsion:
    """Always the weakest repulsion and tangential flow: it flies into what is ahead."""

    def predict(self, obs, deterministic=True):
        return np.tile(np.array([-1.0, -1.0, 0.0]), (np.atleast_2d(obs).shape[0], 1))


def fly(policy, encounters):
    """Fly ``policy`` behind the default shield, one env per encounter (a list of
    intruders, each a pair of position and velocity tables; every encounter with as many);
    per step and env: whether the step was flown assured, and the true gap after it."""
    positions = np.stack([[p for p, _ in e] for e in encounters])
    velocities = np.stack([[v for _, v in e] for e in encounters])
    ENVELOPE.check(velocities, DT)  # the intruders are inside what they declare
    b = len(encounters)
    seeds = range(b)
    scenario = MODEL.scenario("test", slots=positions.shape[1])
    sim = DeconflictionSim.from_options(scenario, b, traffic=ScriptedTraffic(positions, velocities))
    sim.reset(np.ones(b, dtype=bool), [seeding.np_random(s)[0] for s in seeds])
    shield = ShieldedPolicy(policy)
    shield.reset(b)
    assured, gaps, escaping, done = [], [], [], np.zeros(b, dtype=bool)
    while not done.all() and len(gaps) < scenario.max_steps:
        shield.set_live(~done)
        shield.navigate(sim.navigation())
        before = shield.unassured.copy()
        actions = shield.predict(sim.observe())
        command = shield.command()
        escaping.append(np.zeros(b, bool) if command is None else np.isfinite(command[:, 0]))
        _, terminated, truncated = sim.step(actions, command)
        distance = np.linalg.norm(sim.position[:, None] - sim.obstacle_centres, axis=2)
        gaps.append(np.where(done, np.inf, (distance - scenario.protection_radii).min(axis=1)))
        assured.append((shield.unassured == before) | done)
        done |= terminated | truncated
    shield.escaping_steps = np.array(escaping)
    return np.array(assured), np.array(gaps), shield, sim


@pytest.mark.parametrize("case", sorted(WORST_CASES))
@pytest.mark.parametrize("policy", [WeakRepulsion(), FixedIFDSPlanner()], ids=["weak", "planner"])
def test_constructed_worst_cases_inside_the_envelope_never_breach(case, policy):
    assured, gaps, shield, sim = fly(policy, [WORST_CASES[case]])
    assert assured.all(), f"{case}: {int((~assured).sum())} unassured steps"
    assert gaps.min() > 0.0, f"{case}: lost separation by {-gaps.min():.3f} m"
    assert sim.metrics()["reached_goal"].all()
    # The escape hands back with hysteresis: it does not chatter with the flow.
    escaping = shield.escaping_steps[:, 0]
    entries = int((escaping[1:] & ~escaping[:-1]).sum() + escaping[0])
    assert entries <= escaping.size // shield.config.release_steps + 1


def test_unshielded_the_worst_cases_do_breach():
    """The cases are not easy: the weak policy alone loses separation in each."""
    from skyshield.rollout import rollout

    for case, intruders in WORST_CASES.items():
        traffic = ScriptedTraffic(
            np.stack([p for p, _ in intruders])[None], np.stack([v for _, v in intruders])[None]
        )
        scenario = MODEL.scenario("test", slots=len(intruders))
        results, _ = rollout(WeakRepulsion(), scenario, [0], traffic=traffic)
        assert results[0].conflicts > 0, case


@st.composite
def envelope_encounters(draw, encounters=8):
    """``encounters`` encounters of one to three intruders (as many in each), each meeting
    the ownship's nominal path, with piecewise constant accelerations (a new one every
    0.5–2 s) inside :data:`ENVELOPE`."""
    count = draw(st.integers(1, 3))
    return [_intruders(draw, count) for _ in range(encounters)]


def _intruders(draw, count):
    intruders = []
    for _ in range(count):
        meet_at = draw(st.floats(3.0, 10.0))
        speed = draw(st.floats(0.3, 3.0))
        azimuth = draw(st.floats(-np.pi, np.pi))
        climb = draw(st.floats(-0.4, 0.4))
        v = speed * np.array(
            [np.cos(azimuth) * np.cos(climb), np.sin(azimuth) * np.cos(climb), np.sin(climb)]
        )
        miss = draw(st.floats(0.0, 1.5))
        p, v_table = straight_through(meet_at, v, offset=miss * SIDE)
        # The acceleration profile from a drawn seed (its pieces are too many to draw one
        # by one).
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        a = np.zeros((STEPS, 3))
        t = 0
        while t < STEPS:
            hold = int(rng.integers(5, 21))
            a[t : t + hold] = rng.uniform(-2.0, 2.0, 3)
            t += hold
        p_a, v_a = integrate(p[0], v_table[0], a)
        intruders.append((p_a, v_a))
    return intruders


@settings(
    max_examples=6,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.large_base_example],
)
@given(envelope_encounters())
def test_an_assured_step_is_never_followed_by_a_loss_of_separation(encounters):
    assured, gaps, _, _ = fly(WeakRepulsion(), encounters)
    assert (gaps[assured] > 0.0).all()


# ----------------------------------------------------------------- the parts
def _nav(centres, velocities, level=None):
    return navigation_data(centres, velocities, level)


def test_the_reachable_sets_hold_every_envelope_trajectory():
    rng = np.random.default_rng(0)
    steps = 10
    p0 = rng.uniform(-5, 5, (1, 4, 3))
    v0 = rng.uniform(-2, 2, (1, 4, 3))
    sets = reachable_sets(_nav(p0, v0), steps, ENVELOPE.max_speed, ENVELOPE.max_acceleration)
    for _ in range(50):
        for n in range(4):
            p, _ = integrate(p0[0, n], v0[0, n], rng.uniform(-3, 3, (steps, 3)))
            inside = (
                np.linalg.norm(p - sets.centres[:, :, 0, n], axis=-1)
                <= sets.radius[:, :, 0, n] + 1e-9
            )
            assert inside.all()
    # The gap to them is a lower bound on the gap to the intruder itself.
    point = np.zeros((steps + 1, 1, 1, 3))
    bound = reach_gap(point, sets, np.ones(4))
    true = np.linalg.norm(p0[0] + v0[0] * 0.0, axis=1).min() - 1.0
    assert bound[0, 0, 0] <= true + 1e-12
    with pytest.raises(ValueError, match="steps"):
        reachable_sets(_nav(p0, v0), 0)


def test_the_protection_level_grows_every_set():
    p0, v0 = np.zeros((2, 1, 3)), np.zeros((2, 1, 3))
    plain = reachable_sets(_nav(p0, v0), 3)
    grown = reachable_sets(_nav(p0, v0), 3, inflate=np.array([0.0, 1.3]))
    np.testing.assert_allclose(grown.radius[..., 0, :], plain.radius[..., 0, :])
    np.testing.assert_allclose(grown.radius[..., 1, :], plain.radius[..., 1, :] + 1.3)
    assert DEFAULT_ENVELOPE.max_speed >= 2 * 2.5 and DEFAULT_ENVELOPE.max_acceleration >= 8.1


def test_the_escape_never_exceeds_the_kinematic_limits():
    c = IFDSConstants()
    commands = escape_commands()
    assert np.linalg.norm(commands, axis=1).max() <= c.max_speed + 1e-12
    path = fly_commands(np.zeros((2, 3)), np.array([[1.0, 0, 0], [0, 1.0, 0]]), commands, 12, c)
    step = np.diff(path, axis=0) / c.dt  # (T, R, K, 3) the velocities flown
    speed = np.linalg.norm(step, axis=-1)
    assert speed.max() <= c.max_speed + 1e-9
    unit = step / np.maximum(speed[..., None], 1e-12)
    previous = np.concatenate(
        [
            np.broadcast_to([[1.0, 0, 0], [0, 1.0, 0]], (1, 2, 3))[:, :, None].repeat(
                commands.shape[0], axis=2
            ),
            unit[:-1],
        ]
    )
    heading = np.degrees(np.arctan2(unit[..., 1], unit[..., 0]))
    before = np.degrees(np.arctan2(previous[..., 1], previous[..., 0]))
    turn = np.abs((heading - before + 180.0) % 360.0 - 180.0)
    level = np.hypot(unit[..., 0], unit[..., 1]) > 0.2  # heading defined
    assert turn[level].max() <= c.max_turn_deg + 1e-6
    climb = np.degrees(np.arcsin(np.clip(unit[..., 2], -1, 1)))
    assert climb.min() >= c.min_climb_deg - 1e-6


def test_the_simulator_flies_a_commanded_velocity_through_the_limits():
    sim = DeconflictionSim.from_options("test", 2)
    sim.reset(np.ones(2, dtype=bool), [seeding.np_random(s)[0] for s in range(2)])
    before = sim.position
    command = np.array([[50.0, 0.0, 0.0], [np.nan, np.nan, np.nan]])
    sim.step(np.zeros((2, 3)), command)
    moved = np.linalg.norm(sim.position - before, axis=1) / sim.constants.dt
    assert moved[0] == pytest.approx(sim.constants.max_speed)  # clamped to 5 m/s
    assert moved[1] < sim.constants.max_speed  # the flow's own step
    with pytest.raises(ValueError, match="finite or all NaN"):
        sim.step(np.zeros((2, 3)), np.array([[1.0, np.nan, 0.0], [np.nan] * 3]))
    with pytest.raises(ValueError, match="shape"):
        sim.step(np.zeros((2, 3)), np.zeros((3, 3)))


def test_bad_reports_and_settings_get_defined_behaviour():
    # A NaN report bounds nothing: the shield flies a finite action, that intruder is left
    # out of the reachable sets and the step is counted unassured.
    centres = np.array([[[3.0, 0.0, 0.0], [0.0, 6.0, 0.0]]])
    velocities = np.array([[[np.nan, 0.0, 0.0], [0.0, -1.0, 0.0]]])
    shield = ShieldedPolicy(WeakRepulsion())
    shield.reset(1)
    shield.navigate(_nav(centres, velocities))
    action = shield.predict(np.zeros((1, 9), dtype=np.float32))
    assert np.isfinite(action).all()
    command = shield.command()
    assert command is None or np.isfinite(command).all()
    assert shield.blind.all() and shield.unassured[0] == 1
    assert np.isfinite(shield.reach.radius).all() and np.isfinite(shield.reach.centres).all()
    # A report faster than its intruder's declaration voids the declaration: the default
    # envelope, and beyond it twice the reported speed.
    declared = np.array([[[1.0, 0.5], [1.0, 0.5]]])
    fast = np.array([[[3.0, 0.0, 0.0], [0.0, 0.5, 0.0]]])
    nav = _nav(np.array([[[5.0, 0.0, 0.0], [0.0, 6.0, 0.0]]]), fast)._replace(envelope=declared)
    shield.navigate(nav)
    grown = shield.reach.radius[1, -1, 0]  # the speed-bounded balls at the last step
    t = shield.config.reach_steps * nav.constants.dt
    np.testing.assert_allclose(grown, [DEFAULT_ENVELOPE.max_speed * t, 1.0 * t])
    faster = _nav(nav.centres, fast * 3.0)._replace(envelope=declared)  # 9 m/s
    shield.navigate(faster)
    np.testing.assert_allclose(shield.reach.radius[1, -1, 0, 0], 2 * 9.0 * t)
    for field, value in [
        ("reach_steps", -1),
        ("envelope", (5.0, -1.0)),
        ("report_accuracy", (np.nan, 0.0)),
        ("escape_speeds", ()),
        ("escape_fractions", (0.0,)),
        ("escape_directions", 1),
        ("escape_horizon", 0),
    ]:
        with pytest.raises(ConfigError, match=field):
            ShieldConfig(**{field: value})


@pytest.mark.parametrize(
    "spoofer",
    [None, GNSSSpoofing("drift", onset=40, low=0.002, high=0.004, seed=1)],
    ids=["clean", "stealthy drift"],
)
def test_the_protection_level_bounds_the_believed_positions_error(spoofer):
    """Under the integrity monitor's allowance the spoofer moves the believed position
    (tenths of a metre over a flight), and the published protection level still covers it."""
    b = 40
    sim = DeconflictionSim.from_options("realistic", b, sensor=spoofer)
    sim.reset(np.ones(b, dtype=bool), [seeding.np_random(s)[0] for s in range(b)])
    planner, largest = FixedIFDSPlanner(), 0.0
    for _ in range(150):
        nav = sim.navigation()
        error = np.linalg.norm(nav.position - sim.position, axis=1)
        assert (error <= nav.protection_level).all()
        largest = max(largest, error.max())
        sim.step(planner.predict(sim.observe()))
    assert largest > (0.2 if spoofer is not None else 0.0)


def test_the_compiled_escape_scoring_is_the_numpy_reference():
    from skyshield.safety.escape import held_gaps
    from skyshield.safety.monitor import extrapolate

    rng = np.random.default_rng(3)
    b, n, horizon = 3, 2, 12
    centres = rng.uniform(-3, 3, (b, n, 3)) + np.array([4.0, 0.0, 0.0])
    velocities = rng.uniform(-1, 1, (b, n, 3))
    nav = _nav(centres, velocities)
    forecast = extrapolate(nav, horizon)
    forecast = forecast._replace(
        spread=rng.uniform(0, 0.3, forecast.centres.shape[:3]),
        steps=rng.integers(3, horizon + 1, (b, n)),
    )
    sets = reachable_sets(nav, 4, 4.0, 2.0, 0.1, 0.05, inflate=0.2)
    commands = rng.uniform(-5, 5, (2, 20, 3))
    rows = np.array([2, 0])
    drift = rng.normal(0, 0.1, (horizon, b, 3))
    args = (nav.position[rows], nav.direction[rows], commands, nav.goal, forecast, rows)
    common = dict(radii=nav.radii, horizon=horizon, constants=nav.constants, reach=sets)
    fast = held_gaps(*args, **common, growth=0.1, drift=drift, compiled=True)
    slow = held_gaps(*args, **common, growth=0.1, drift=drift, compiled=False)
    for a, b_ in zip(fast, slow, strict=True):
        np.testing.assert_allclose(a, b_, rtol=1e-9, atol=1e-9)
    assert np.isfinite(fast[0]).all()


def test_the_monitors_reachable_set_gap_is_compiled_as_the_reference_computes_it():
    from skyshield.safety.monitor import extrapolate, predict_assured_clearance, predict_clearance

    rng = np.random.default_rng(5)
    b, n = 3, 2
    nav = _nav(rng.uniform(-3, 3, (b, n, 3)) + np.array([3.0, 0, 0]), rng.uniform(-1, 1, (b, n, 3)))
    forecast = extrapolate(nav, 15)
    sets = reachable_sets(nav, 5, 4.0, 2.0, 0.1, 0.1, inflate=0.3)
    actions = rng.uniform(-1, 1, (b, 4, 3))
    fast = predict_assured_clearance(nav, actions, 15, forecast=forecast, reach=sets)
    slow = predict_assured_clearance(
        nav, actions, 15, forecast=forecast, reach=sets, reference=True
    )
    for a, b_ in zip(fast, slow, strict=True):
        np.testing.assert_allclose(a, b_, rtol=1e-6, atol=1e-6)
    assert np.isfinite(fast[1]).all()
    # Without the sets the assured gap is +inf and the nominal one is as before.
    plain = predict_assured_clearance(nav, actions, 15, forecast=forecast)
    assert np.isinf(plain[1]).all()
    np.testing.assert_allclose(plain[0], fast[0])
    # predict_clearance with the sets is the smaller of the two.
    both = predict_clearance(nav, actions, 15, forecast=forecast, reach=sets)
    np.testing.assert_array_equal(both, np.minimum(*fast))
    assert (both < plain[0]).any()  # the sets do bind somewhere


def test_bad_escape_and_track_check_settings_are_refused():
    from skyshield.safety.escape import escape_directions
    from skyshield.safety.plausibility import TrackPlausibility

    assert np.allclose(np.linalg.norm(escape_directions(5), axis=1), 1.0)
    with pytest.raises(ValueError, match="≥ 2 directions"):
        escape_directions(1)
    for kwargs in ({"window": 0}, {"velocity_window": 0}):
        with pytest.raises(ConfigError, match="velocity_window and window must be ≥ 1"):
            TrackPlausibility(**kwargs)
