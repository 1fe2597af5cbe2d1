"""Threat models, paired attacks, the hierarchical bootstrap, claim rules and cell flags."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from skyshield.agents import make_spec, train
from skyshield.agents.ensemble import build_ensemble
from skyshield.attacks import (
    AttackedPolicy,
    FGSMAttack,
    GNSSSpoofing,
    ObservationAttack,
)
from skyshield.cli import main
from skyshield.config import PRESETS
from skyshield.errors import ConfigError
from skyshield.evaluation import claims as C
from skyshield.evaluation.harness import AttackSpec, evaluate
from skyshield.evaluation.stats import (
    clopper_pearson,
    holm,
    mean_interval,
    p_above,
    seed_effect,
    summarize,
    values_interval,
)
from skyshield.meta import build_meta_policy, make_sampler, sampler_from_state
from skyshield.policies import FixedIFDSPlanner
from skyshield.rollout import rollout


@pytest.fixture(scope="module")
def agents():
    config = PRESETS["smoke"].replace(episodes=7, exploration_episodes=5, hidden=(32, 32))
    specs = [make_spec("ddpg", 0), make_spec("ar-ddpg", 1, 0.1), make_spec("ar-ddpg", 2, 0.3)]
    return [r.agent for r in train(specs, config)]


class Spy(ObservationAttack):
    """Records the target of every call and its first random draw; perturbs nothing."""

    name = "spy"

    def __init__(self, eps=1.0, seed=0):
        super().__init__(eps, seed)
        self.targets, self.draws = [], []

    def perturb(self, obs, target=None):
        self.targets.append((target, len(obs)))
        self.draws.append(float(self.rng.random()))
        return obs


# ---------------------------------------------------------------- threat models
def test_white_box_on_a_meta_policy_goes_through_the_acting_member(agents):
    from skyshield.attacks.base import PerRowTargets

    reference, *members = agents
    meta = build_meta_policy(reference, members, "random", seed=3, switch_every=2)
    spy = Spy()
    rollout(AttackedPolicy(meta, spy), "test", range(6))
    assert all(isinstance(t, PerRowTargets) and t.targets == meta.arms for t, _ in spy.targets)
    assert len({k for t, _ in spy.targets for k in t.index.tolist()}) >= 2  # arms differ
    # Each row's target is the arm that then acts on it.
    meta.reset(6)
    obs = np.random.default_rng(0).normal(size=(6, 9))
    arms = meta.next_arms(obs)
    assert np.array_equal(arms, meta.next_arms(obs))  # no second decision in a step
    spy = Spy()
    AttackedPolicy(meta, spy).predict(obs)
    assert spy.targets[0][0].index.tolist() == arms.tolist() == meta.current.tolist()
    # And the perturbation goes through each row's member: FGSM (no random start) on the
    # meta-policy equals FGSM on each member alone, row by row.
    meta.reset(6)
    meta.next_arms(obs)
    got = AttackedPolicy(meta, FGSMAttack(1.5)).predict(obs)
    for k in set(arms.tolist()):
        rows = arms == k
        adv = FGSMAttack(1.5).perturb(obs[rows], meta.arms[k])
        assert np.allclose(got[rows], meta.arms[k].predict(adv), atol=1e-5), k


def test_grey_and_white_box_cells_on_hand_made_policies(agents):
    reference, ar1, _ = agents
    methods = {"ddpg": reference, "ar": ar1, "planner": FixedIFDSPlanner()}
    rows = evaluate(
        methods,
        [AttackSpec("none"), AttackSpec("pgd", 2.0, {"steps": 3})],
        range(4),
        surrogate=reference,
    )
    cells = {(r["method"], r["threat_model"]) for r in rows if r["attack"] == "pgd"}
    assert cells == {(m, tm) for m in methods for tm in ("grey-box", "white-box")}

    def rewards(method, tm):
        return [
            r["total_reward"] for r in rows if r["method"] == method and r["threat_model"] == tm
        ]

    # DDPG is the surrogate: both threat models are one attacker; the planner ignores it.
    assert rewards("ddpg", "grey-box") == rewards("ddpg", "white-box")
    assert rewards("planner", "grey-box") == rewards("planner", "none")
    # The AR member is attacked through DDPG in one cell and through itself in the other.
    assert rewards("ar", "grey-box") != rewards("ar", "white-box")


def test_identical_methods_meet_the_same_episodes_and_attack(agents):
    reference = agents[0]
    twin = type(reference).load  # a second, identical copy of DDPG under another label
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        reference.save(tmp)
        copy = twin(tmp)
    spy = Spy(seed=5)
    rows = evaluate(
        {"a": reference, "b": copy},
        [AttackSpec("fgsm", 2.0), AttackSpec(spy, 1.0)],
        range(3),
        surrogate=reference,
        threat_models=("white-box",),
    )
    for attack in ("fgsm", "spy"):
        a = [r["total_reward"] for r in rows if r["method"] == "a" and r["attack"] == attack]
        b = [r["total_reward"] for r in rows if r["method"] == "b" and r["attack"] == attack]
        assert a == pytest.approx(b, rel=1e-9), attack  # paired: same episodes, same attack
    assert spy.draws == []  # the user's instance is copied, never consumed


# ------------------------------------------------------------------- statistics
def test_the_crossed_interval_covers_a_known_mean_of_seeds_and_shared_episodes():
    rng = np.random.default_rng(0)
    seeds, episodes, tau, beta, sigma = 10, 50, 1.0, 2.0, 1.0
    true_sd = math.sqrt(tau**2 / seeds + beta**2 / episodes + sigma**2 / (seeds * episodes))
    covered, widths = 0, []
    for _ in range(200):
        table = (
            rng.normal(0.0, tau, size=(seeds, 1))  # each seed's own level
            + rng.normal(0.0, beta, size=(1, episodes))  # the shared episodes' difficulty
            + rng.normal(0, sigma, (seeds, episodes))
        )
        _, low, high = mean_interval(table)
        covered += low <= 0.0 <= high
        widths.append(high - low)
    assert np.median(widths) == pytest.approx(2 * 2.1 * true_sd, rel=0.2)
    assert 0.90 * 200 <= covered <= 0.995 * 200
    # Pooling the episodes (one "seed") would ignore the seed variance: a far narrower interval
    # when the seeds differ and the episodes do not.
    table = rng.normal(0.0, 1.0, size=(seeds, 1)) + rng.normal(0, 1.0, (seeds, episodes))
    seeds_only = mean_interval(table)
    pooled = mean_interval(table.reshape(1, -1))
    assert pooled[2] - pooled[1] < 0.4 * (seeds_only[2] - seeds_only[1])
    # About the t-interval of the seeds' means when only the seeds differ.
    means = table.mean(axis=1)
    want = stats.t.interval(0.95, seeds - 1, loc=means.mean(), scale=stats.sem(means))
    assert seeds_only[1:] == pytest.approx(want, rel=0.1)


def test_a_method_the_same_in_every_seed_gets_the_interval_of_its_episodes():
    """The fixed planner flies the same in every training seed: its interval is the episodes',
    not a point."""
    episodes = np.random.default_rng(1).normal(-71.0, 4.0, size=100)
    planner = np.tile(episodes, (3, 1))
    want = stats.t.interval(0.95, 99, loc=episodes.mean(), scale=stats.sem(episodes))
    assert mean_interval(planner) == pytest.approx((episodes.mean(), *want))


def test_every_interval_agrees_with_scipy():
    rng = np.random.default_rng(3)
    x = rng.normal(2.0, 3.0, size=12)
    expected = stats.t.interval(0.95, 11, loc=x.mean(), scale=stats.sem(x))
    assert mean_interval(x[:, None]) == pytest.approx((x.mean(), *expected))
    assert values_interval(x) == pytest.approx((x.mean(), *expected))
    for claimed in (0.0, 2.0, 5.0):
        want = stats.ttest_1samp(x, claimed, alternative="greater").pvalue
        assert p_above(x, claimed) == pytest.approx(want)
    # The lower end of the 95% interval reaches a claim exactly when p(≤ claim) < 2.5%.
    assert (p_above(x, expected[0] - 1e-9) < 0.025) and not (p_above(x, expected[0] + 1e-6) < 0.025)
    ci = stats.binomtest(7, 40).proportion_ci(0.95, method="exact")
    assert clopper_pearson(7, 40) == pytest.approx((ci.low, ci.high))
    # One seed's yes/no cell: the exact interval over its episodes.
    cell = (np.arange(40) >= 7).astype(float)
    ci = stats.binomtest(33, 40).proportion_ci(0.95, method="exact")
    assert mean_interval(cell, binary=True) == pytest.approx((33 / 40, ci.low, ci.high))


def test_a_cell_without_events_reports_its_exact_bound_not_a_point():
    mean, low, high = mean_interval(np.ones((3, 100)), binary=True)
    assert (mean, high) == (1.0, 1.0)
    assert low == pytest.approx(0.025 ** (1 / 100))  # (α/2)^(1/n) = 96.4%, not 100%
    assert mean_interval(np.zeros((1, 100)), binary=True)[2] == pytest.approx(1 - 0.025**0.01)
    summary = summarize(
        [
            {
                "method": "m",
                "attack": "none",
                "eps": 0.0,
                "training_seed": s,
                "episode": e,
                "conflict_free": 1.0,
                "total_reward": float(e + s),
            }
            for s in range(3)
            for e in range(100)
        ],
        metrics=("conflict_free", "total_reward"),
    )
    assert summary[0]["conflict_free_low"] == pytest.approx(0.9638, abs=1e-4)


def test_holm_on_a_worked_example():
    # sorted 0.005, 0.01, 0.03, 0.04 → ×4, ×3, ×2, ×1 → 0.02, 0.03, 0.06, 0.04 → running max
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    adjusted = holm([0.2, math.nan, 0.6])
    assert adjusted[0] == pytest.approx(0.4) and math.isnan(adjusted[1])
    assert adjusted[2] == pytest.approx(0.6)
    p = np.random.default_rng(0).random(8)
    assert np.all(np.asarray(holm(p)) >= p) and np.all(np.asarray(holm(p)) <= np.minimum(1, 8 * p))


def test_an_effect_is_taken_within_each_seed_and_keeps_the_pairing():
    rng = np.random.default_rng(2)
    base = rng.normal(0, 5.0, size=(3, 100))  # large shared episode variance
    better = base + np.array([[0.2], [0.3], [0.4]])  # each seed better by its own amount
    est, low, high, values = seed_effect({"a": better, "b": base}, lambda m: m["a"] - m["b"])
    assert values == pytest.approx([0.2, 0.3, 0.4]) and est == pytest.approx(0.3)
    assert (low, high) == pytest.approx(stats.t.interval(0.95, 2, loc=0.3, scale=0.1 / 3**0.5))
    with pytest.raises(ValueError, match="one number of seeds"):
        seed_effect({"a": np.zeros((2, 3)), "b": np.zeros((3, 3))}, lambda m: m["a"])


# ---------------------------------------------------------------------- claims
def test_three_way_verdicts():
    assert C.verdict(0.6, 0.9, 0.5) == "confirmed"  # the lower end reaches the claim
    assert C.verdict(0.3, 0.7, 0.5) == "smaller than claimed"  # consistent, not shown
    assert C.verdict(0.05, 0.3, 0.5) == "smaller than claimed"  # significant, short of it
    assert C.verdict(-0.1, 0.7, 0.5) == "not confirmed"  # includes zero
    assert C.verdict(-0.7, -0.2, 0.5) == "not confirmed"  # wrong sign
    assert C.verdict(0.0, 0.0, 0.0) == "not confirmed"  # a tie is not "safest"
    assert C.verdict(0.01, 0.2, 0.0) == "confirmed"  # an ordinal claim shown above 0
    assert C.verdict(math.nan, 1.0, 0.5) == "not measurable"


def test_holm_within_a_family_turns_a_lone_confirmation_into_smaller_than_claimed():
    rng = np.random.default_rng(5)
    # Ten seeds of an effect whose lower end just reaches the claim when tested alone ...
    values = rng.normal(0.0, 1.0, size=10)
    values = (values - values.mean()) / values.std(ddof=1)  # mean 0, sd 1 exactly
    half = stats.t.ppf(0.975, 9) / 10**0.5
    alone = C._tested("x", "n/a", values + 0.5 + 1.05 * half, 0.5, "", "", "fam")
    assert C.judge_families([alone])[0].verdict == "confirmed"
    # ... is not confirmed among five other rows that test nothing; it is still above zero.
    others = [C._tested(f"y{k}", "n/a", values, 0.5, "", "", "fam") for k in range(5)]
    judged = C.judge_families([alone, *others])
    assert judged[0].verdict == "smaller than claimed"
    assert judged[0].p_claim == pytest.approx(6 * alone.p_claim)
    assert {c.verdict for c in judged[1:]} == {"not confirmed"}
    # Another family does not count.
    other_family = [C._tested(f"y{k}", "n/a", values, 0.5, "", "", "other") for k in range(5)]
    assert C.judge_families([alone, *other_family])[0].verdict == "confirmed"


def _manifest(gaps, kept):
    return {
        "delta_h": [
            {"alpha": 0.0, "delta_h": None, "kept": True},
            *(
                {"alpha": a, "delta_h": g, "kept": k}
                for a, g, k in zip((0.1, 0.2, 0.3, 0.4, 0.5), gaps, kept, strict=True)
            ),
        ]
    }


def test_claim_1_rules_including_every_alpha_dropped():
    falling = np.array([1.0, 0.8, 0.5, 0.2, -0.3])
    tilt = np.linspace(-0.1, 0.1, 10)  # ten seeds, slopes that differ
    pattern = [True] * 4 + [False]
    ok = [_manifest(falling + d * np.arange(5), pattern) for d in tilt]
    assert C.claim_delta_h(ok)[0].verdict == "confirmed"
    # The pattern in 7 of 10 seeds: the exact interval of its share reaches below 50%.
    some = [*ok[:7], *(_manifest(falling, [True] * 5) for _ in range(3))]
    assert C.claim_delta_h(some)[0].verdict == "smaller than claimed"
    assert C.claim_delta_h(ok[:3])[0].verdict == "smaller than claimed"  # 3/3 is no majority
    none_kept = [_manifest(falling + d * np.arange(5), [False] * 5) for d in tilt]
    assert C.claim_delta_h(none_kept)[0].verdict == "smaller than claimed"
    rising = [_manifest(falling[::-1] + d * np.arange(5), pattern) for d in tilt]
    assert C.claim_delta_h(rising)[0].verdict == "not confirmed"
    assert C.claim_delta_h(ok[:1])[0].verdict == "not measurable"  # one seed


def _campaign(arms_per_seed, rewards):
    """A flight campaign's summary and rows: per seed its members ``m<k>`` and the two
    meta-policies, each at a constant reward (plus 0.01 per replica)."""
    rows, per_seed = [], []
    for s, arms in enumerate(arms_per_seed):
        names = [f"m{k}-seed{s}" for k in range(arms)]
        for flight in range(2):
            for replica in range(4):
                for name in [*names, "adaptive", "calibrated"]:
                    reward = rewards[s][name.split("-")[0]] + 0.01 * replica
                    rows.append(
                        {
                            "training_seed": s,
                            "method": name,
                            "flight": flight,
                            "segment": -1,
                            "replica": replica,
                            "total_reward": reward,
                        }
                    )
        per_seed.append({"member_rewards": {n: rewards[s][n.split("-")[0]] for n in names}})
    summary = {
        "campaign": "toy",
        "kind": "flight",
        "training_seeds": list(range(len(arms_per_seed))),
        "per_seed": per_seed,
        "segment_best_fraction": 0.5,
        "calibrated_segment_best_fraction": 0.5,
        "flights": 2,
        "replicas": 4,
    }
    return summary, rows


def test_the_campaign_claim_takes_each_seeds_own_best_member_when_seeds_keep_different_members():
    fewer = {"m0": -60.0, "m1": -61.0, "adaptive": -58.0, "calibrated": -59.0}
    more = {**fewer, "m2": -50.0}  # this seed's third member beats the adaptive meta-policy
    for order in ([2, 3], [3, 2]):
        rewards = [fewer, more] if order == [2, 3] else [more, fewer]
        lead = C.claim_campaign(*_campaign(order, rewards))[0]
        assert lead.estimate == pytest.approx(np.mean([-58 - (-60), -58 - (-50)]))
        assert lead.verdict == "not confirmed"


def _rows(method, attack, eps, tm, values, metric="total_reward", seeds=10, spread=0.0, seed=0):
    """Episode rows of one method-cell: ``values`` per episode (the same in every seed, or
    ``(seeds, episodes)``) plus a per-seed offset of standard deviation ``spread``."""
    values = np.broadcast_to(np.asarray(values, dtype=float), (seeds, np.shape(values)[-1]))
    offsets = np.random.default_rng(seed).normal(0.0, spread, size=(seeds, 1))
    values = values + offsets
    goal = {"reached_goal": 1.0}
    return [
        {
            "method": method,
            "attack": attack,
            "eps": eps,
            "threat_model": tm,
            "training_seed": s,
            "episode": e,
            "total_reward": 0.0,
            "conflict_free": 1.0,
            **goal,
            metric: values[s, e],
        }
        for s in range(seeds)
        for e in range(values.shape[1])
    ]


def test_claim_4_per_baseline_at_strong_budgets():
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 1.0, size=60)
    rows = []
    for k, eps in enumerate((0.5, 1.5, 2.0)):
        spread = {"spread": 1.0, "seed": k}
        rows += _rows(C.DTS, "pgd", eps, "white-box", -40 + noise, **spread)  # +60% over −100
        rows += _rows("DDPG", "pgd", eps, "white-box", -100 + noise)
        rows += _rows("PR-MDP", "pgd", eps, "white-box", -60 + noise)  # DTS +33%
        rows += _rows("NR-MDP", "pgd", eps, "white-box", -38 + noise)  # DTS −5%
    for m in (C.DTS, "DDPG", "PR-MDP", "NR-MDP"):
        rows += _rows(m, "none", 0.0, "none", -20 + noise)
    summary = summarize(rows, metrics=("total_reward", "conflict_free", "reached_goal"))
    claims = {
        c.claim.rsplit(" ", 1)[-1]: c
        for c in C.claim_pgd_gain(C.Episodes(rows), C.cell_status(summary))
    }
    assert claims["DDPG"].verdict == "confirmed" and claims["DDPG"].estimate == pytest.approx(
        0.6, abs=0.02
    )
    assert claims["DDPG"].family == "claim 4" and claims["DDPG"].seeds == 10
    assert claims["PR-MDP"].verdict == "smaller than claimed"
    assert claims["NR-MDP"].verdict == "not confirmed"
    assert claims["AdvDDPG"].verdict == "not measurable"  # not evaluated
    assert "ε 1.5, 2" in claims["DDPG"].note  # ε = 0.5 is not a stronger budget


def test_claims_5_6_per_eps_and_cells_without_effect_decide_nothing():
    rng = np.random.default_rng(1)
    rows = []
    base = (rng.random(100) < 0.5).astype(float)
    for eps, dts in ((1.0, (rng.random((10, 100)) < 0.9).astype(float)), (2.0, base)):
        rows += _rows(C.DTS, "pgd", eps, "grey-box", dts, "conflict_free")
        rows += _rows("meta TS (calibrated)", "pgd", eps, "grey-box", base, "conflict_free")
        rows += _rows("AdvDDPG", "pgd", eps, "grey-box", base, "conflict_free")
    for m in (C.DTS, "meta TS (calibrated)", "AdvDDPG"):
        rows += _rows(m, "none", 0.0, "none", base, "conflict_free")
    summary = summarize(rows, metrics=("total_reward", "conflict_free", "reached_goal"))
    status = C.cell_status(summary)
    assert status[("pgd", 1.0, "grey-box")][0] == C.MEASURABLE
    assert status[("pgd", 2.0, "grey-box")][0] == C.NO_EFFECT  # nobody moves from clean
    episodes = C.Episodes(rows)
    five = C.claim_pgd_conflict_free(episodes, status)
    assert [c.verdict for c in five if "ε 1" in c.claim] == ["confirmed"]
    assert any("excluded" in c.note and "ε 2" in c.note for c in five)
    six = C.claim_safest_sampler(episodes, status)
    assert six == []  # its only ε ≥ 2 cell has no measurable effect


def test_unwinnable_cells_are_excluded_from_the_gnss_claim():
    rows = []
    for k, (m, reward) in enumerate(((C.DTS, -60.0), ("DDPG", -80.0), ("AdvDDPG", -70.0))):
        rows += _rows(m, "none", 0.0, "none", np.full(20, -50.0) + np.arange(20) * 0.1)
        zone = _rows(
            m,
            "gnss-zone",
            0.0,
            "sensor",
            np.full(20, reward) + np.arange(20) * 0.1,
            spread=0.5,
            seed=k,
        )
        drift = _rows(m, "gnss-drift", 0.0, "sensor", np.full(20, -335.0))
        for r in drift:
            r["reached_goal"] = 0.0
        rows += zone + drift
    summary = summarize(rows, metrics=("total_reward", "conflict_free", "reached_goal"))
    claims = {c.claim: c for c in C.claim_gnss(C.Episodes(rows), C.cell_status(summary))}
    zone = claims["DTS is the best method under GNSS spoofing (gnss-zone)"]
    assert zone.verdict == "confirmed" and zone.estimate == pytest.approx(10.0, abs=0.6)
    drift = claims["DTS is the best method under GNSS spoofing (gnss-drift)"]
    assert drift.verdict == "excluded" and C.UNWINNABLE in drift.note


# ------------------------------------------------------ ΔH fallback, SW-UCB, GNSS
def test_calibrate_on_an_ensemble_with_no_kept_member(tmp_path, capsys):
    config = PRESETS["smoke"].replace(entropy_threshold=100.0, alphas=(0.1,))
    build_ensemble(config, [0], tmp_path / "ens")
    assert (
        main(
            [
                "calibrate",
                "--ensemble",
                str(tmp_path / "ens"),
                "--states",
                "16",
                "--out",
                str(tmp_path / "cal"),
            ]
        )
        == 0
    )
    captured = capsys.readouterr()
    assert "no AR-DDPG member" in captured.err and "using all 1 trained members" in captured.err
    assert (tmp_path / "cal" / "meta-policy" / "meta.json").is_file()


def test_sliding_window_ucb_keeps_its_window():
    sw = make_sampler("sliding-window-ucb", 3, seed=0, window=5)
    for arm, reward in [(0, 1), (1, 0), (2, 0), (0, 1), (1, 1), (2, 0), (0, 1)]:
        sw.update(arm, reward)
    loaded = sampler_from_state(sw.state())
    assert np.array_equal(loaded.counts, sw.counts) and np.array_equal(loaded.sums, sw.sums)
    assert list(loaded.history) == list(sw.history)
    assert [loaded.select() for _ in range(20)] == [sw.select() for _ in range(20)]
    assert len({sw.select() for _ in range(20)}) == 1  # its window decides: not uniform
    with pytest.raises(ValueError, match="window"):
        loaded.load_stats({"window_arms": [7], "window_rewards": [1.0]})


def test_zone_spoofing_is_capped_and_released_outside_the_zone():
    sensor = GNSSSpoofing("zone", seed=0, cap=0.5)
    assert sensor.observes_traffic
    sensor.reset(np.ones(2, bool))
    inside, outside = np.array([5.0, 6.0, 5.25]), np.array([10.0, 10.0, 5.5])
    true = np.stack([inside, outside])
    obstacles = np.array([[[5.0, 8.0, 5.25], [0.0, 0.0, 0.0]]] * 2)  # nearest: 2 m in +y
    sizes = []
    for _ in range(40):
        bias = sensor.measure(true, obstacles) - true
        sizes.append(np.linalg.norm(bias[0]))
    assert sizes[0] < 0.1 and np.all(np.diff(sizes) >= 0)  # ramps up ...
    assert sizes[-1] == pytest.approx(0.5)  # ... to the cap
    assert np.allclose(bias[0] / sizes[-1], [0.0, -1.0, 0.0])  # away from the intruder
    assert np.array_equal(bias[1], np.zeros(3))  # the goal area is out of the spoofer's range
    with pytest.raises(ConfigError, match="obstacle centres"):
        sensor.measure(true)
    results, _ = rollout(FixedIFDSPlanner(), "test", range(10), sensor=GNSSSpoofing("zone"))
    assert all(r.reached_goal for r in results)  # winnable: the goal stays reachable


def test_methods_flown_side_by_side_fly_as_each_alone(agents):
    # evaluate() flies every method of an observation-attack cell side by side under one
    # batched attack; with a deterministic attack (FGSM) each method's episodes are those it
    # flies alone, in both threat models, meta-policies and the planner included.
    reference, *members = agents
    methods = {
        "ddpg": reference,
        "member": members[0],
        "meta": build_meta_policy(reference, members, "random", seed=3, switch_every=2),
        "planner": FixedIFDSPlanner(),
    }
    cell = [AttackSpec("fgsm", 2.0)]
    seeds = range(40, 46)
    together = evaluate(methods, cell, seeds, surrogate=reference, attack_seed=5)
    for name, policy in methods.items():
        alone = evaluate({name: policy}, cell, seeds, surrogate=reference, attack_seed=5)
        mine = [r for r in together if r["method"] == name]
        assert [(r["threat_model"], r["episode"]) for r in mine] == [
            (r["threat_model"], r["episode"]) for r in alone
        ]
        np.testing.assert_allclose(
            [r["total_reward"] for r in mine], [r["total_reward"] for r in alone], rtol=1e-6
        )


@pytest.mark.parametrize("rows, busiest", [(11, 2), (150, 120)])
def test_per_row_targets_match_each_target_alone(agents, rows, busiest):
    from skyshield.attacks import actor_loss_gradient
    from skyshield.attacks.base import PerRowTargets
    from skyshield.attacks.gradient import slot_width

    rng = np.random.default_rng(4)
    obs = rng.normal(size=(rows, 9)) * 3
    index = rng.integers(len(agents), size=rows)
    index[:busiest] = 2  # every target present, unevenly
    counts = torch.bincount(torch.from_numpy(index))
    if rows > 100:  # the busiest target's rows span several slots of the padded layout
        assert slot_width(counts) < int(counts.max())
    target = PerRowTargets(agents).select(index)
    z = target.normalize(torch.from_numpy(obs).float())
    delta = 0.3 * torch.from_numpy(rng.normal(size=(rows, 9))).float()
    got = actor_loss_gradient(target, z, delta)
    for k, agent in enumerate(agents):
        rows = index == k
        zk = agent.normalize(torch.from_numpy(obs[rows]).float())
        assert torch.allclose(z[rows], zk)
        want = actor_loss_gradient(agent, zk, delta[rows])
        assert torch.allclose(got[rows], want, atol=1e-6), k
        assert torch.equal(target.obs_std[rows], agent.obs_std.expand(int(rows.sum()), 9))
    # The autograd path of the same per-row target agrees too.
    from skyshield.attacks.gradient import _autograd_gradient

    assert torch.allclose(_autograd_gradient(target, z, delta), got, atol=1e-5)


def test_slot_width_keeps_the_padding_small():
    from skyshield.attacks.gradient import MIN_SLOT_WIDTH, slot_width

    counts = torch.tensor([300, 5, 5, 5, 5])  # one member acts on most rows
    width = slot_width(counts)
    padded = int(((counts + width - 1) // width).sum()) * width
    assert MIN_SLOT_WIDTH <= width < 300
    assert padded <= 2 * int(counts.sum()) < len(counts) * 300  # one slot each: 1500 rows
    assert slot_width(torch.tensor([7, 3])) == 7  # a small batch: one slot per target
    assert slot_width(torch.tensor([64, 64])) == 64


def test_claims_2_and_3_rules():
    schedule = [0.5, 1.0, 1.5, 2.0, 2.5]

    def calibration(shifts, least):
        return {"schedule": schedule, "shifts": [[d, 1.0] for d in shifts], "least_shifted": least}

    changes = ["a", "b", "b", "a", "a"]
    linear = [
        calibration(np.multiply(schedule, 1 + k) + 0.02 * k * np.square(schedule), changes)
        for k in np.linspace(-0.2, 0.2, 10)
    ]
    assert C.claim_linear_shift(linear)[0].verdict == "confirmed"
    weak = [calibration([1.0, 1.4, 1.1, 1.6, 1.2 + k], ["a"] * 5) for k in np.linspace(0, 0.2, 6)]
    linear_share = C.claim_linear_shift(weak)[0]
    assert linear_share.verdict == "smaller than claimed"  # r ≈ 0.5: rising, not linear
    flat = [calibration([2.0, 1.0, 2.0, 1.0, 2.0 - k], ["a"] * 5) for k in (0.0, 0.5, 1.0)]
    assert C.claim_linear_shift(flat)[0].verdict == "not confirmed"
    assert C.claim_least_shifted(linear)[0].verdict == "confirmed"  # 10/10: [69%, 100%]
    assert C.claim_least_shifted(linear[:3])[0].verdict == "smaller than claimed"  # 3/3: [29%, …]
    assert C.claim_least_shifted(linear[:1] + weak[:2])[0].verdict == "smaller than claimed"
    assert C.claim_least_shifted(weak)[0].verdict == "not confirmed"


def test_the_new_error_paths(agents):
    from skyshield.attacks import PGDAttack, make_sensor
    from skyshield.evaluation.config import EvalConfig
    from skyshield.evaluation.harness import attacked_policy
    from skyshield.evaluation.stats import seed_matrix

    reference = agents[0]
    with pytest.raises(ConfigError, match="unknown sensor attack 'gnss-jam'"):
        make_sensor("gnss-jam")
    with pytest.raises(ConfigError, match="unknown threat model 'black-box'"):
        attacked_policy(reference, PGDAttack(1.0), "black-box", reference)
    with pytest.raises(ConfigError, match="unknown threat model 'black-box'"):
        evaluate({"ddpg": reference}, [AttackSpec("none")], [0], threat_models=("black-box",))
    with pytest.raises(ConfigError, match="needs a surrogate"):
        attacked_policy(reference, PGDAttack(1.0), "grey-box", None)
    for bad in (["grey-box", "grey-box"], [], ["black-box"]):
        with pytest.raises(ConfigError, match="threat_models"):
            EvalConfig(threat_models=tuple(bad))
    with pytest.raises(ConfigError, match="zone_radius > 0 and cap > 0"):
        GNSSSpoofing("zone", cap=0.0)
    with pytest.raises(ConfigError, match="zone_centre"):
        GNSSSpoofing("zone", zone_centre=(1.0, 2.0))
    ragged = [
        {"training_seed": 0, "episode": 0, "x": 1.0},
        {"training_seed": 1, "episode": 1, "x": 1.0},
    ]
    with pytest.raises(ValueError, match="different episodes"):
        seed_matrix(ragged, "x")


def test_evaluate_rejects_an_unknown_threat_model_on_the_command_line(tmp_path, capsys):
    assert (
        main(
            [
                "evaluate",
                "--ensemble",
                str(tmp_path),
                "--threat-model",
                "black-box",
                "--out",
                str(tmp_path / "e"),
            ]
        )
        == 2
    )
    assert "invalid choice: 'black-box'" in capsys.readouterr().err


def test_every_method_label_reads_back_as_its_key():
    from skyshield.evaluation.methods import MethodKey, method_key

    keys = [
        MethodKey("agent", "ddpg"),
        MethodKey("agent", "ar-ddpg", 0.3),
        MethodKey("agent", "pr-mdp"),
        MethodKey("agent", "adv-ddpg", shielded=True),
        MethodKey("planner", shielded=True),
        MethodKey("meta", sampler="dts", mode="calibrated"),
        MethodKey("meta", sampler="sliding-window-ucb", mode="online", shielded=True),
        MethodKey("hindsight"),
    ]
    for key in keys:
        assert method_key(key.label) == key, key.label
    assert [k.label for k in keys[:2]] == ["DDPG", "AR-DDPG α=0.3"]
    assert method_key("meta DTS (calibrated)").sampler == "dts" and keys[3].label.endswith(
        " + shield"
    )
    assert method_key("my policy") == MethodKey("other", text="my policy")
    assert [k.member for k in keys[:3]] == [True, True, False]
