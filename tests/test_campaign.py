"""The adaptive meta-policy's onboard feedback and the attack campaigns."""

import json
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils import seeding

from skyshield.attacks import AttackedPolicy, GNSSSpoofing, PGDAttack
from skyshield.cli import main
from skyshield.envs.simulator import DeconflictionSim
from skyshield.errors import CheckpointError, ConfigError
from skyshield.evaluation.campaign import (
    BUILTIN_CAMPAIGNS,
    campaign_summary,
    load_campaign,
    parse_campaign,
    run_campaign,
    segment_best_fraction,
)
from skyshield.meta import MetaPolicy, build_meta_policy, make_sampler
from skyshield.meta.conditions import ConditionTable, calibrate_conditions, consistency_statistic
from skyshield.meta.policy import interval_reward
from skyshield.policies import FixedIFDSPlanner
from skyshield.rollout import rollout


def _sim(sensor=None, n=3):
    sim = DeconflictionSim.from_options("test", n, sensor=sensor)
    sim.reset(np.ones(n, dtype=bool), [seeding.np_random(s)[0] for s in range(n)])
    return sim


def test_onboard_feedback_is_computed_from_the_believed_position():
    sim = _sim()
    planner = FixedIFDSPlanner()
    goal = np.asarray(sim.scenario.goal)
    before = np.linalg.norm(sim.believed_position - goal, axis=1)
    sim.step(planner.predict(sim.observe()))
    after = np.linalg.norm(sim.believed_position - goal, axis=1)
    feedback = sim.onboard_feedback()
    c = sim.constants
    np.testing.assert_allclose(feedback.progress, (before - after) / (c.attraction * c.dt))
    assert ((feedback.clearance >= 0) & (feedback.clearance <= 1)).all()
    # A spoofed fix: the feedback follows the believed position, not the true one.
    spoofed = _sim(GNSSSpoofing(mode="drift"))
    for _ in range(30):
        spoofed.step(planner.predict(spoofed.observe()))
    true_before = np.linalg.norm(spoofed.position - goal, axis=1)
    believed_before = np.linalg.norm(spoofed.believed_position - goal, axis=1)
    spoofed.step(planner.predict(spoofed.observe()))
    true_progress = (true_before - np.linalg.norm(spoofed.position - goal, axis=1)) / 0.1
    believed = (believed_before - np.linalg.norm(spoofed.believed_position - goal, axis=1)) / 0.1
    np.testing.assert_allclose(spoofed.onboard_feedback().progress, believed)
    assert not np.allclose(believed, true_progress)


def test_interval_reward_is_bounded_and_orders_the_terms():
    assert interval_reward(1.0, 1.0) == pytest.approx(0.75)
    assert interval_reward(5.0, 2.0) == 1.0 and interval_reward(-3.0, -1.0) == 0.0
    assert interval_reward(1.1, 0.9) > interval_reward(1.0, 0.9) > interval_reward(1.0, 0.8)


class _Recorder:
    """A sampler stand-in: plays arm 1, records what it is rewarded."""

    name, num_arms, seed = "recorder", 3, 0

    def __init__(self):
        self.updates = []

    def select(self):
        return 1

    def update(self, arm, reward):
        self.updates.append((arm, reward))


def test_adaptive_mode_rewards_the_acting_arm_with_its_interval(ensemble):
    reference, members = ensemble
    meta = MetaPolicy(
        reference,
        members,
        make_sampler("ts", 3),
        mode="adaptive",
        switch_every=2,
        reward_scale="raw",
    )
    meta.reset(2)
    recorder = _Recorder()
    meta.samplers = [recorder, _Recorder()]
    obs = _sim(n=2).observe()
    meta.predict(obs)  # decision at clock 0: nothing to reward yet
    assert recorder.updates == []
    progress = [np.array([1.2, 0.0]), np.array([0.8, 0.0])]
    clearance = [np.array([1.0, 1.0]), np.array([0.5, 1.0])]
    for p, c in zip(progress, clearance, strict=True):
        meta.feedback(type("F", (), {"progress": p, "clearance": c})(), np.array([True, False]))
        meta.predict(obs)
    # At clock 2 the interval of env 0 is rewarded: mean progress 1.0, mean clearance 0.75.
    assert recorder.updates == [(1, pytest.approx(interval_reward(1.0, 0.75)))]
    assert meta.samplers[1].updates == []  # env 1 was not live: no feedback, no reward


def test_standardised_rewards_follow_the_running_mean_and_sd(ensemble):
    reference, members = ensemble
    meta = MetaPolicy(reference, members, make_sampler("ts", 3), mode="adaptive")
    meta.reset(1)
    rewards = [0.70, 0.74, 0.72, 0.76, 0.71, 0.80, 0.60]
    scaled = [meta._scaled(0, u) for u in rewards]
    assert scaled[:4] == [0.5] * 4  # until STANDARDISE_AFTER rewards: no scale yet
    for k in range(4, len(rewards)):
        seen = np.array(rewards[: k + 1])
        expected = 0.5 + (rewards[k] - seen.mean()) / (4 * seen.std(ddof=1))
        assert scaled[k] == pytest.approx(min(max(expected, 0.0), 1.0))
    with pytest.raises(ConfigError, match="reward_scale"):
        MetaPolicy(reference, members, make_sampler("ts", 3), reward_scale="log")


def test_an_observation_attack_passes_the_feedback_on_untouched(ensemble):
    reference, members = ensemble
    meta = build_meta_policy(reference, members, "glr-klucb", mode="adaptive", switch_every=5)
    attacked = AttackedPolicy(meta, PGDAttack(2.0, steps=2))  # white-box, acting member
    clean_meta = build_meta_policy(reference, members, "glr-klucb", mode="adaptive", switch_every=5)
    rollout(attacked, "test", [0, 1])
    rollout(clean_meta, "test", [0, 1])
    assert all(s.t > 0 for s in meta.samplers)  # the adaptive sampler learned under attack


def test_campaign_files_are_validated():
    for name in BUILTIN_CAMPAIGNS:
        assert load_campaign(name).total_flights >= 2
    good = {"segment": [{"attack": "none", "flights": 1}, {"attack": "gnss-drift", "flights": 1}]}
    assert parse_campaign(good).kind == "mission"
    bad = [
        ({"segment": []}, "at least one"),
        ({"segment": [{"attack": "none", "flights": 1}]}, "two segments"),
        ({"segment": [{"attack": "laser", "flights": 1}] * 2}, "laser"),
        ({"segment": [{"attack": "none", "steps": 4}] * 2}, "flights ≥ 1"),
        ({"kind": "flight", "segment": [{"attack": "none"}] * 2}, "only the last"),
        (
            {"kind": "flight", "segment": [{"attack": "gnss-drift", "steps": 3}, {}]},
            "whole flights",
        ),
        ({"segment": [{"attack": "pgd", "flights": 1}] * 2}, "eps > 0"),
        ({"segment": [{"attack": "none", "flights": 1, "colour": "red"}] * 2}, "colour"),
        ({"replicas": "many", "segment": [{"flights": 1}] * 2}, "replicas"),
        ({"flights": 3, "segment": [{"flights": 1}] * 2}, "length"),
    ]
    for data, message in bad:
        with pytest.raises(ConfigError, match=message):
            parse_campaign(data)


MISSION = {
    "name": "tiny",
    "replicas": 3,
    "segment": [
        {"attack": "none", "flights": 2},
        {"attack": "pgd", "eps": 2.0, "pgd_steps": 2, "flights": 1},
    ],
}


def test_a_mission_flies_every_method_on_the_same_episodes_and_carries_the_sampler(ensemble):
    reference, members = ensemble
    posterior = make_sampler("dts", 3, seed=4).state()
    campaign = parse_campaign(MISSION)
    run = run_campaign(campaign, reference, members, posterior, seed=1)
    assert run.methods == [reference.name, *(m.name for m in members), "adaptive", "calibrated"]
    # A member alone on a clean flight is the plain rollout of those episodes.
    seeds = [campaign.seed + 1 * 3 + r for r in range(3)]
    alone, _ = rollout(members[0], "test", seeds)
    np.testing.assert_allclose(
        run.flight_rewards[members[0].name][1], [e.total_reward for e in alone]
    )
    # The adaptive sampler kept learning across the three flights: its decisions span them,
    # several decisions per UAV and flight.
    flights = {f for f, *_ in run.decisions["adaptive"]}
    assert flights == {0, 1, 2}
    decisions = sum(len(envs) for _, envs, _, _ in run.decisions["adaptive"])
    assert decisions > 3 * 3
    summary = campaign_summary([run], [0])
    for key in ("adaptive_reward", "calibrated_reward", "best_fixed_reward", "segment_best_reward"):
        assert np.isfinite(summary[key])
    assert summary["segment_best_reward"] >= summary["best_fixed_reward"] - 1e-9
    assert 0.0 <= summary["segment_best_fraction"] <= 1.0
    assert len(summary["per_seed"][0]["regret"]["adaptive"]) == 3
    # Deterministic: the same campaign again gives the same figures.
    again = campaign_summary([run_campaign(campaign, reference, members, posterior, seed=1)], [0])
    assert json.dumps(again, default=str) == json.dumps(summary, default=str)


def test_methods_flown_side_by_side_fly_as_each_alone(ensemble):
    # A deterministic attack (FGSM), white-box and grey-box: one batched attack over every
    # method's block of UAVs gives each method the flights it flies alone.
    reference, members = ensemble
    posterior = make_sampler("dts", 3, seed=4).state()
    campaign = parse_campaign(
        {
            "name": "fgsm",
            "replicas": 3,
            "segment": [
                {"attack": "fgsm", "eps": 2.0, "flights": 1},
                {"attack": "fgsm", "eps": 2.0, "threat_model": "grey-box", "flights": 1},
                {"attack": "none", "flights": 1},
            ],
        }
    )
    run = run_campaign(campaign, reference, members, posterior, seed=2)
    assert len(run.methods) == 5
    for name in run.methods:
        alone = run_campaign(campaign, reference, members, posterior, seed=2, only=[name])
        np.testing.assert_allclose(
            run.flight_rewards[name], alone.flight_rewards[name], rtol=1e-6, err_msg=name
        )
        if name in ("adaptive", "calibrated"):
            assert [a.tolist() for *_, a in run.decisions[name]] == [
                a.tolist() for *_, a in alone.decisions[name]
            ]


def test_segment_best_fraction_counts_decisions_after_each_change(ensemble):
    reference, members = ensemble
    run = run_campaign(parse_campaign(MISSION), reference, members, None, seed=1)
    best = run.segment_rewards  # replace the adaptive decisions by a known log
    names = run.arm_names
    table = np.stack([best[a].mean(axis=1) for a in names])
    best_arm = table.argmax(axis=0)
    envs, clocks = np.array([0, 1]), np.array([0, 0])
    run.decisions["adaptive"] = [
        (0, envs, clocks, np.array([best_arm[0], 9])),  # first of segment 0: left out
        (1, envs, clocks + 10, np.array([best_arm[0], best_arm[0]])),
        (2, envs, clocks, np.array([9, 9])),  # first of segment 1: left out
        (2, envs, clocks + 10, np.array([best_arm[1], 9])),
    ]
    assert segment_best_fraction(run) == pytest.approx((1.0 + 0.5) / 2)


def test_a_within_flight_campaign_and_the_cli(ensemble, tmp_path, capsys):
    reference, members = ensemble
    data = {
        "name": "phases",
        "kind": "flight",
        "flights": 2,
        "replicas": 2,
        "segment": [
            {"attack": "none", "steps": 10},
            {"attack": "pgd", "eps": 2.0, "pgd_steps": 2, "steps": 10},
            {"attack": "none"},
        ],
    }
    run = run_campaign(parse_campaign(data), reference, members, None)
    # The phases' rewards add up to each flight's total reward.
    for method in run.methods:
        total = run.flight_rewards[method].mean(axis=0)
        np.testing.assert_allclose(run.segment_rewards[method].sum(axis=0), total, rtol=1e-9)
    models = Path(__file__).resolve().parents[1] / "models" / "paper-3seeds" / "seed0"
    ens, cal = models / "ensemble", models / "calibration"
    schedule = tmp_path / "c.toml"
    schedule.write_text(
        'name = "c"\nreplicas = 2\n[[segment]]\nattack = "none"\nflights = 1\n'
        '[[segment]]\nattack = "gnss-drift"\nflights = 1\n'
    )
    out = tmp_path / "out"
    args = ["campaign", "--ensemble", str(ens), "--calibration", str(cal), "--out", str(out)]
    assert main([*args, "--schedule", str(schedule)]) == 0
    summary = json.loads((out / "campaign.json").read_text())
    assert summary["campaign"] == "c" and (out / "regret.png").is_file()
    assert (out / "recovery.png").is_file() and (out / "flights.csv").is_file()
    capsys.readouterr()
    assert main([*args, "--schedule", str(tmp_path / "missing.toml")]) == 2
    assert "no campaign" in capsys.readouterr().err
    schedule.write_text("name = [")
    assert main([*args, "--schedule", str(schedule)]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_consistency_statistic_reads_a_fresh_perturbation_per_step():
    std = np.ones(9)
    t = np.arange(32)[:, None]
    smooth = np.hstack([0.1 * t, np.sin(0.05 * t).repeat(8, axis=1)])
    assert consistency_statistic(smooth, std) < 0.01
    signs = np.where(np.random.default_rng(0).random((32, 9)) < 0.5, -1.0, 1.0)
    attacked = consistency_statistic(smooth + 0.5 * signs, std)
    # ±ε signs: each dimension's second difference is 0, ±2ε or ±4ε; one of nine almost
    # always reaches 4ε = 2 (plus the smooth part's own, below 0.01).
    assert attacked == pytest.approx(2.0, abs=0.01)
    assert consistency_statistic(smooth[:2], std) == 0.0


def test_condition_table_reads_the_detector_and_round_trips(tmp_path):
    table = ConditionTable(
        ["a", "b", "c"],
        [0.0, 1.0, 2.0],
        np.array([[0, -1, -2], [-3, 0, -1], [-5, -4, 0.0]]),
        threshold=0.2,
        slope=2.0,
    )
    assert [table.condition(s) for s in (0.1, 0.2, 1.9, 2.2, 3.9, 9.0)] == [0, 0, 1, 1, 2, 2]
    # Far beyond the largest budget, or overflowed, it is still the largest budget.
    assert [table.condition(s) for s in (4e16, 1e308, np.inf, np.nan)] == [2, 2, 2, 2]
    assert [table.best_arm(c) for c in range(3)] == [0, 1, 2]
    table.save(tmp_path)
    again = ConditionTable.load(tmp_path)
    assert again.to_dict() == table.to_dict()
    bad = table.to_dict() | {"rewards": [[0, 1]]}
    with pytest.raises(CheckpointError, match="condition table"):
        ConditionTable.from_dict(bad)
    with pytest.raises(CheckpointError, match="no condition table"):
        ConditionTable.load(tmp_path / "nowhere")


def test_adaptive_mode_with_a_condition_table_switches_when_attacked(ensemble, tmp_path):
    reference, members = ensemble
    table = calibrate_conditions(reference, members, "test", (2.0,), episodes=2, pgd_steps=2)
    assert table.rewards.shape == (2, 3) and table.eps == [0.0, 2.0]
    assert 0 <= table.threshold < 2.0 * table.slope  # clean windows below attacked ones
    # A table whose best arm differs per condition: arm 0 clean, arm 2 under attack.
    table.rewards = np.array([[0.0, -1.0, -2.0], [-2.0, -1.0, 0.0]])
    meta = build_meta_policy(
        reference, members, "ts", mode="adaptive", switch_every=5, conditions=table
    )
    rollout(meta, "test", [0, 1, 2])
    clean = np.concatenate([c for _, _, c in meta.detected])
    rollout(AttackedPolicy(meta, PGDAttack(2.0, steps=2)), "test", [0, 1, 2])
    attacked = np.concatenate([c for _, _, c in meta.detected])
    assert (clean == 0).mean() > 0.9 and (attacked[9:] == 1).mean() > 0.9
    arms = np.concatenate([a for _, _, a in meta.decisions])
    assert set(arms[9:].tolist()) <= {2, 0}
    meta.save(tmp_path / "meta")
    loaded = MetaPolicy.load(tmp_path / "meta")
    assert loaded.conditions is not None and loaded.conditions.to_dict() == table.to_dict()
    with pytest.raises(ConfigError, match="condition table"):
        MetaPolicy(reference, members[:1], make_sampler("ts", 2), conditions=table)
    with pytest.raises(ConfigError, match="reads 10 observations"):
        MetaPolicy(reference, members, make_sampler("ts", 3), window=8, conditions=table)


def test_new_bad_inputs_give_one_clear_error(ensemble, tmp_path, capsys):
    from skyshield.config import apply_overrides
    from skyshield.evaluation.config import EVAL_PRESETS

    models = Path(__file__).resolve().parents[1] / "models" / "paper-3seeds" / "seed0"
    ens, cal = str(models / "ensemble"), str(models / "calibration")
    out = str(tmp_path / "out")
    # campaign: unmatched --ensemble / --calibration, a calibration without calibration.json
    base = ["campaign", "--schedule", "threat-switch", "--out", out]
    assert main([*base, "--ensemble", ens, "--ensemble", ens, "--calibration", cal]) == 2
    assert "one --calibration per --ensemble" in capsys.readouterr().err
    assert main([*base, "--ensemble", ens, "--calibration", str(tmp_path)]) == 2
    assert "no calibration.json" in capsys.readouterr().err
    # calibrate: a budget ≤ 0 for the condition table
    args = ["calibrate", "--ensemble", ens, "--out", out, "--condition-eps", "1", "0"]
    assert main(args) == 2
    assert "--condition-eps" in capsys.readouterr().err
    # the condition table: too short a detector window; a file that is not JSON
    reference, members = ensemble
    with pytest.raises(ConfigError, match="window ≥ 3"):
        calibrate_conditions(reference, members, "test", (1.0,), episodes=1, window=2)
    (tmp_path / "conditions.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not JSON"):
        ConditionTable.load(tmp_path)
    # the evaluation's campaign and shield settings
    for override, message in (
        ("campaign_replicas=-1", "campaign_replicas"),
        ("campaign_sampler='oracle'", "campaign_sampler"),
        ("condition_episodes=-2", "condition_episodes"),
        ("campaigns=['nowhere']", "unknown campaign"),
    ):
        with pytest.raises(ConfigError, match=message):
            apply_overrides(EVAL_PRESETS["smoke"], [override])
