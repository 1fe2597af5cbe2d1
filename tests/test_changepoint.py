"""Change-point samplers on synthetic piecewise-stationary Bernoulli bandits (known changes).

The published behaviour checked here (Besson et al. 2022; Cao et al. 2019; Liu et al. 2018):
on abruptly changing rewards each detector rings soon after a change of the arm it plays,
rarely on stationary rewards, and the dynamic regret stays well below that of samplers that
assume stationarity. (At this horizon stationary UCB1 is *not* beaten: 136–154 against
GLR-klUCB's 252–350, which pays for its forced exploration; the detectors' advantage is a
long-horizon one. Measured with these seeds; docs/meta-policy.md.)
"""

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from skyshield.errors import ConfigError
from skyshield.meta import make_sampler, run_bandit, sampler_from_state
from skyshield.meta.changepoint import bernoulli_glr, bernoulli_kl, kl_ucb

CHANGE_POINT = ("glr-klucb", "m-ucb", "cusum-ucb")
# Three arms; the best arm changes at steps 1000 and 2000, by 0.85 (M-UCB's default window
# and threshold see changes of the mean larger than 2b/w ≈ 0.84 only).
SCHEDULE = np.array([[0.9, 0.5, 0.05], [0.05, 0.5, 0.95], [0.9, 0.5, 0.05]])
STEPS = 1000
HORIZON = STEPS * len(SCHEDULE)


def test_glr_statistic_and_kl_ucb_against_brute_force():
    rng = np.random.default_rng(0)
    x = (rng.random(40) < np.r_[np.full(20, 0.2), np.full(20, 0.8)]).astype(float)
    brute = max(
        s * bernoulli_kl(x[:s].mean(), x.mean()) + (40 - s) * bernoulli_kl(x[s:].mean(), x.mean())
        for s in range(1, 40)
    )
    assert bernoulli_glr(x) == pytest.approx(float(brute))
    assert bernoulli_glr(np.ones(30)) == pytest.approx(0.0, abs=1e-9)
    means, counts, levels = np.array([0.3, 0.7]), np.array([10.0, 40.0]), np.array([2.0, 3.0])
    index = kl_ucb(means, counts, levels)
    for m, n, level, q in zip(means, counts, levels, index, strict=True):
        exact = brentq(
            lambda u, m=m, n=n, level=level: n * bernoulli_kl(m, u) - level, m, 1 - 1e-12
        )
        assert q == pytest.approx(exact, abs=1e-9)


def _delays(sampler, changes: list[int]) -> list[float]:
    """Steps from each change to the first alarm after it (inf if none before the next)."""
    times = [t for t, _ in sampler.alarms]
    bounds = [*changes[1:], math.inf]
    out = []
    for change, nxt in zip(changes, bounds, strict=True):
        after = [t - change for t in times if change <= t < nxt]
        out.append(min(after) if after else math.inf)
    return out


def _final_regret(name: str, seed: int, **params) -> float:
    sampler = make_sampler(name, 3, seed=seed, **params)
    return float(run_bandit(sampler, SCHEDULE, STEPS, seed=100 + seed)[0][-1])


@pytest.mark.parametrize("name", CHANGE_POINT)
def test_detects_each_change_and_keeps_regret_low(name):
    regrets, delays = [], []
    for seed in range(2):
        sampler = make_sampler(name, 3, seed=seed, horizon=HORIZON)
        curve, _ = run_bandit(sampler, SCHEDULE, STEPS, seed=100 + seed)
        regrets.append(curve[-1])
        delays.append(_delays(sampler, [STEPS, 2 * STEPS]))
    # Each change hits the arm being played (its mean falls by 0.85): seen within tens of
    # steps (measured 5–30 here).
    assert np.max(delays) < 100, delays
    random = np.mean([_final_regret("random", s) for s in range(2)])
    greedy = np.mean([_final_regret("epsilon-greedy", s) for s in range(2)])
    assert np.mean(regrets) < 0.5 * random, (regrets, random)
    assert np.mean(regrets) < greedy, (regrets, greedy)  # stationary: ≈ 900 here


@pytest.mark.parametrize("name", CHANGE_POINT)
def test_few_false_alarms_on_stationary_rewards(name):
    alarms = []
    for seed in range(5):
        sampler = make_sampler(name, 3, seed=seed, horizon=HORIZON)
        run_bandit(sampler, SCHEDULE[:1], HORIZON, seed=200 + seed)
        alarms.append(len(sampler.alarms))
    # δ = 1/√T (GLR), b from ln(2KT²) (M-UCB), h = ln(T/Υ) (CUSUM): rare false alarms.
    assert np.mean(alarms) <= 1.0, alarms


@pytest.mark.parametrize("name", CHANGE_POINT)
def test_saved_state_resumes_the_same_decisions(name):
    rng = np.random.default_rng(3)
    sampler = make_sampler(name, 4, seed=9, horizon=500)
    for _ in range(120):
        arm = sampler.select()
        sampler.update(arm, float(rng.random() < 0.3 + 0.15 * arm))
    again = sampler_from_state(json.loads(json.dumps(sampler.state())))
    again.rng = np.random.default_rng(0)
    sampler.rng = np.random.default_rng(0)
    assert again.stats() == sampler.stats() and again.params() == sampler.params()
    for _ in range(60):
        a, b = sampler.select(), again.select()
        assert a == b
        reward = float(rng.random() < 0.5)
        sampler.update(a, reward)
        again.update(b, reward)
    assert again.alarms == sampler.alarms


def test_bad_parameters_and_saved_statistics():
    with pytest.raises(ConfigError, match="horizon"):
        make_sampler("glr-klucb", 3, horizon=1)
    with pytest.raises(ConfigError, match="even window"):
        make_sampler("m-ucb", 3, window=7)
    with pytest.raises(ConfigError, match="CUSUM-UCB"):
        make_sampler("cusum-ucb", 3, changes=0)
    with pytest.raises(ConfigError, match="restart"):
        make_sampler("glr-klucb", 3, restart="sometimes")
    state = make_sampler("glr-klucb", 3).state()
    state["stats"] = {"kept_arms": [5.0], "kept_rewards": [0.5]}
    with pytest.raises(ValueError, match="bad saved"):
        sampler_from_state(state)
