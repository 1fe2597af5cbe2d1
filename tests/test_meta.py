"""Value shift, samplers (hand-computed states), calibration and the switching meta-policy."""

import json
import math

import numpy as np
import pytest
from scipy.stats import wasserstein_distance

from skyshield.attacks import AttackedPolicy, GNSSSpoofing, PGDAttack
from skyshield.cli import main
from skyshield.errors import CheckpointError, ConfigError
from skyshield.meta import (
    SAMPLERS,
    MetaPolicy,
    build_meta_policy,
    calibrate,
    collect_states,
    make_sampler,
    run_bandit,
    sampler_from_state,
    true_probabilities,
    wasserstein_1,
)
from skyshield.rollout import rollout


def test_w1_matches_scipy():
    rng = np.random.default_rng(0)
    for n in (1, 7, 500):
        u, v = rng.normal(size=n), rng.normal(1.0, 3.0, size=n)
        assert wasserstein_1(u, v) == pytest.approx(wasserstein_distance(u, v), rel=1e-12)
    assert wasserstein_1([1, 2, 3], [1, 2, 3]) == 0.0


def test_true_probabilities_eq_20_and_zero_shifts():
    assert np.allclose(true_probabilities([2.0, 1.0, 4.0], 0.9), [0.45, 0.9, 0.225])
    assert np.allclose(true_probabilities([3.0, 3.0], 0.9), [0.9, 0.9])  # equal shifts
    assert np.allclose(true_probabilities([0.0, 2.0], 0.9), [0.9, 0.0])  # d = 0 guarded
    assert np.allclose(true_probabilities([0.0, 0.0], 0.5), [0.5, 0.5])
    with pytest.raises(ValueError):
        true_probabilities([-1.0, 1.0])


def test_dts_posterior_after_a_fixed_sequence_is_hand_computed():
    dts = make_sampler("dts", 3, seed=0, discount=0.8)
    for arm, reward in [(0, 1), (1, 0), (0, 1)]:
        dts.update(arm, reward)
    # S0 = (1·0.8)·0.8 + 1 = 1.64, F0 = 0; S1 = 0, F1 = 1·0.8 = 0.8; every arm discounted
    assert np.allclose(dts.successes, [1.64, 0.0, 0.0])
    assert np.allclose(dts.failures, [0.0, 0.8, 0.0])
    a, b = dts.posterior()
    assert np.allclose(a, [2.64, 1.0, 1.0]) and np.allclose(b, [1.0, 1.8, 1.0])  # prior kept
    ts = make_sampler("ts", 2)
    for arm, reward in [(0, 1), (0, 0), (1, 1)]:
        ts.update(arm, reward)
    assert np.allclose(ts.successes, [1, 1]) and np.allclose(ts.failures, [1, 0])


def test_ucb_family_indices_are_hand_computed():
    ucb = make_sampler("ucb", 2)
    assert {ucb.select() for _ in range(20)} <= {0, 1}  # untried first
    for arm, reward in [(0, 1), (1, 0), (0, 0)]:
        ucb.update(arm, reward)
    # means 0.5, 0; bonus √(2 ln 3 / 2) = 1.048 and √(2 ln 3) = 1.482 -> arm 1 (1.48 > 1.55?)
    index = np.array([0.5 + math.sqrt(2 * math.log(3) / 2), 0 + math.sqrt(2 * math.log(3))])
    assert ucb.select() == int(np.argmax(index))
    ducb = make_sampler("discounted-ucb", 2, discount=0.5)
    for arm, reward in [(0, 1), (1, 1), (0, 0)]:
        ducb.update(arm, reward)
    assert np.allclose(ducb.counts, [1.25, 0.5]) and np.allclose(ducb.sums, [0.25, 0.5])
    sw = make_sampler("sliding-window-ucb", 2, window=2)
    for arm, reward in [(0, 1), (1, 1), (1, 0)]:
        sw.update(arm, reward)
    assert np.allclose(sw.counts, [0, 2]) and np.allclose(sw.sums, [0, 1])  # (0, 1) left
    greedy = make_sampler("epsilon-greedy", 3, epsilon=0.0)
    greedy.update(2, 1.0)
    greedy.update(1, 0.0)
    assert greedy.select() == 2


def test_every_sampler_is_seeded_and_round_trips():
    for name in SAMPLERS:
        runs = []
        for _ in range(2):
            s = make_sampler(name, 4, seed=5)
            played = []
            for t in range(50):
                arm = s.select()
                s.update(arm, float(t % 3 == 0))
                played.append(arm)
            runs.append(played)
        assert runs[0] == runs[1], name
        again = sampler_from_state(json.loads(json.dumps(s.state())))
        assert again.stats() == s.stats()
    with pytest.raises(ConfigError, match="unknown sampler"):
        make_sampler("oracle", 2)
    state = make_sampler("dts", 2).state()
    for stats, problem in (
        ({"succeses": [1.0, 1.0]}, "unknown sampler statistic"),  # misspelt
        (None, "must be a table"),
        ({"successes": [-2.0, 1.0]}, "wrong shape or values"),  # a Beta posterior with a ≤ 0
        ({"counts": [1.0, 1.0]}, "unknown sampler statistic"),  # UCB's, not DTS's
    ):
        with pytest.raises(ValueError, match=problem):
            sampler_from_state({**state, "stats": stats})
    with pytest.raises(ValueError, match="rewards"):
        make_sampler("ts", 2).update(0, 2.0)


def test_dts_beats_stationary_ts_on_a_piecewise_stationary_bandit():
    # The best arm swaps every 800 steps (a non-stationary bandit with large changes).
    schedule = np.array([[0.9, 0.1, 0.5], [0.1, 0.9, 0.5], [0.9, 0.1, 0.5], [0.1, 0.5, 0.9]])
    regret = {}
    for name in ("dts", "ts"):
        params = {"discount": 0.8} if name == "dts" else {}
        curve, _ = run_bandit(make_sampler(name, 3, seed=1, **params), schedule, 800, seed=2)
        regret[name] = curve[-1]
    assert regret["dts"] < regret["ts"], regret  # (seeded: 604 vs 734 here)


def test_calibration_end_to_end(ensemble):
    reference, members = ensemble
    states = collect_states(reference, "train", 128, seed=0)
    result = calibrate(
        reference,
        members,
        states,
        schedule=(0.5, 2.5),
        steps_per_segment=50,
        samplers=("dts", "random"),
    )
    assert result.shifts.shape == (2, 3) and (result.shifts >= 0).all()
    assert (result.p_true <= 0.9 + 1e-12).all() and np.isclose(result.p_true.max(axis=1), 0.9).all()
    assert len(result.regret["dts"]) == 100 and np.all(np.diff(result.regret["dts"]) >= 0)
    assert len(result.least_shifted()) == 2
    assert result.to_dict()["posteriors"]["dts"]["name"] == "dts"


@pytest.mark.parametrize("mode", ["calibrated", "online"])
def test_meta_policy_flies_with_and_without_attack(ensemble, mode):
    reference, members = ensemble
    meta = build_meta_policy(reference, members, mode=mode, switch_every=5, window=8, fw_steps=3)
    for policy, sensor in (
        (meta, None),
        (AttackedPolicy(meta, PGDAttack(2.0, steps=3), target=reference), None),
        (meta, GNSSSpoofing()),
    ):
        results, _ = rollout(policy, "test", [0, 1, 2], sensor=sensor)
        assert all(np.isfinite(r.total_reward) and r.steps > 0 for r in results)
    assert set(np.unique(meta.current)) <= set(range(3))
    if mode == "online":
        assert meta.attack_calls > 0 and any(s.t > 0 for s in meta.samplers)


def test_meta_policy_non_finite_observations_hold_the_last_safe_action(ensemble):
    reference, members = ensemble
    meta = build_meta_policy(
        reference, members, mode="online", switch_every=2, window=4, fw_steps=2
    )
    meta.reset(2)
    first = meta.predict(np.random.default_rng(0).normal(size=(2, 9)))
    bad = np.array([np.full(9, np.nan), np.full(9, np.inf)])
    held = meta.predict(bad)
    assert np.array_equal(held, first) and meta.nonfinite_steps == 2
    fresh = build_meta_policy(reference, members)
    fallback = fresh.predict(np.full(9, 1e308 * 10))  # inf before any finite observation
    planner = np.array(fresh._fallback)
    assert np.array_equal(fallback, planner) and np.isfinite(fallback).all()
    huge = fresh.predict(np.full(9, 1e30))  # finite but huge: networks see clipped inputs
    assert np.isfinite(huge).all()


def test_meta_policy_saves_loads_and_flies_from_the_cli(ensemble, tmp_path, capsys):
    reference, members = ensemble
    meta = build_meta_policy(reference, members, sampler_name="ucb", mode="calibrated")
    meta.save(tmp_path / "meta")
    loaded = MetaPolicy.load(tmp_path / "meta")
    assert loaded.arm_names == meta.arm_names and loaded.sampler.name == "ucb"
    obs = np.random.default_rng(1).normal(size=(3, 9))
    meta.reset(3)
    loaded.reset(3)
    assert np.array_equal(meta.predict(obs), loaded.predict(obs))
    assert (
        main(
            [
                "fly",
                "--policy",
                str(tmp_path / "meta"),
                "--episodes",
                "2",
                "--figures",
                "0",
                "--out",
                str(tmp_path / "fly"),
            ]
        )
        == 0
    )
    assert "MetaPolicy(ucb" in capsys.readouterr().out
    (tmp_path / "meta" / "meta.json").write_text("{}")
    with pytest.raises(CheckpointError, match="not a skyshield-meta-policy"):
        MetaPolicy.load(tmp_path / "meta")


def test_bad_sampler_and_meta_policy_parameters(ensemble):
    reference, members = ensemble
    for name, params in (
        ("dts", {"discount": 0.0}),
        ("epsilon-greedy", {"epsilon": 2.0}),
        ("discounted-ucb", {"xi": 0.0}),
        ("sliding-window-ucb", {"window": 0}),
        ("ucb", {"temperature": 1.0}),
    ):
        with pytest.raises(ConfigError):
            make_sampler(name, 3, **params)
    with pytest.raises(ConfigError, match="mode"):
        build_meta_policy(reference, members, mode="psychic")
    with pytest.raises(ConfigError, match="arms"):
        MetaPolicy(reference, members, make_sampler("dts", 7))
    with pytest.raises(ConfigError, match="switch_every"):
        build_meta_policy(reference, members, switch_every=0)


def test_stacked_values_equal_the_agent_by_agent_values(ensemble):
    from skyshield.meta.shift import StackedValues, attacked_values

    reference, members = ensemble
    rng = np.random.default_rng(3)
    obs, adv = rng.normal(size=(40, 9)), rng.normal(size=(40, 9))
    slots = [reference, reference, *members]
    stacked = StackedValues.build(slots, [False, False, *([True] * len(members))])
    assert stacked is not None
    clean, attacked = attacked_values(reference, members, obs, adv)
    clean_s, attacked_s = attacked_values(reference, members, obs, adv, stacked)
    assert np.allclose(clean, clean_s, rtol=1e-5, atol=1e-6)
    assert np.allclose(attacked, attacked_s, rtol=1e-5, atol=1e-6)
    assert attacked.shape == (1 + len(members), 40)
    # Something that is not a SkyShield MLP agent is computed agent by agent instead.
    assert StackedValues.build([reference, object()], [False, False]) is None


def test_online_decisions_are_the_same_with_and_without_the_stacked_values(ensemble):
    from skyshield.meta.shift import SelfInducedValues

    reference, members = ensemble
    picks = []
    for stacked in (True, False):
        meta = build_meta_policy(
            reference, members, mode="online", switch_every=2, window=8, fw_steps=3, seed=4
        )
        if not stacked:  # the agent-by-agent path
            meta._shift_values = SelfInducedValues(reference, members, stack=False)
        attacked = AttackedPolicy(meta, PGDAttack(0.5, steps=3, seed=1), target=reference)
        results, _ = rollout(attacked, "test", [11, 12, 13])
        posteriors = [s.successes.tolist() + s.failures.tolist() for s in meta.samplers]
        picks.append(([r.total_reward for r in results], posteriors))
    assert picks[0] == picks[1]
