"""The ensemble builder: entropy estimates, the ΔH keep rule, the manifest and loading."""

import math

import numpy as np
import pytest

from skyshield.agents.ensemble import (
    build_ensemble,
    entropy_gap,
    keep_rule,
    load_ensemble,
    load_kept_members,
    load_manifest,
    reward_entropy,
)
from skyshield.config import PRESETS
from skyshield.errors import CheckpointError


def test_reward_entropy_matches_the_gaussian_closed_form():
    rewards = np.random.default_rng(0).normal(-80.0, 2.0, size=20_000)
    assert reward_entropy(rewards) == pytest.approx(
        0.5 * math.log(2 * math.pi * math.e * 4), abs=0.02
    )
    assert math.isnan(reward_entropy([1.0, 2.0, 3.0]))  # fewer than 5 episodes
    assert math.isnan(reward_entropy([5.0] * 10))  # no spread


def test_entropy_gap_uses_the_last_exploitation_window():
    rng = np.random.default_rng(1)
    exploration = rng.uniform(-100, -60, size=30)  # entropy ≈ ln 40 = 3.69
    calm = rng.normal(-50, 0.5, size=60)
    transient = rng.uniform(-120, -20, size=30)  # ln 100 = 4.6: still learning
    assert entropy_gap(exploration, calm, window=30) > 2.0
    # The learning transient before convergence does not count ...
    assert entropy_gap(exploration, np.concatenate([transient, calm]), window=30) > 2.0
    # ... but a policy that is still spread at the end does.
    assert entropy_gap(exploration, np.concatenate([calm, transient]), window=30) < 0.0
    h_rand = reward_entropy(exploration)
    assert entropy_gap(exploration, calm, window=30) == pytest.approx(
        h_rand - reward_entropy(calm[-30:])
    )
    assert math.isnan(entropy_gap(exploration, calm[:20], window=30))  # no full window


def test_keep_rule_stops_at_the_first_failing_alpha():
    gaps = {0.1: 1.0, 0.2: 0.5, 0.3: -0.1, 0.4: 0.8}
    assert keep_rule(gaps, [0.1, 0.2, 0.3, 0.4], 0.0) == {
        0.1: True,
        0.2: True,
        0.3: False,
        0.4: False,
    }
    assert keep_rule(gaps, [0.1, 0.2, 0.3, 0.4], -1.0) == dict.fromkeys(gaps, True)
    assert keep_rule({0.1: None, 0.2: 0.3}, [0.1, 0.2, 0.3], 0.0) == {
        0.1: True,
        0.2: True,
        0.3: False,
    }  # undefined ΔH keeps; untrained α ends it


def test_build_sequential_and_load(tmp_path):
    config = PRESETS["smoke"].replace(entropy_threshold=-100.0)  # keep everything
    manifest = build_ensemble(config, [0], tmp_path / "ens", together=False)
    assert [m["kept"] for m in manifest["members"]] == [True, True, True]
    reference, members = load_ensemble(tmp_path / "ens")
    assert reference.spec.algorithm == "ddpg" and [m.alpha for m in members] == [0.1, 0.2]
    assert load_manifest(tmp_path / "ens")["entropy_threshold"] == -100.0
    with pytest.raises(CheckpointError, match="not an ensemble directory"):
        load_ensemble(tmp_path)


def test_an_ensemble_with_no_kept_member_says_so(tmp_path):
    config = PRESETS["smoke"].replace(entropy_threshold=100.0, alphas=(0.1,))
    manifest = build_ensemble(config, [0], tmp_path / "ens")
    assert [m["kept"] for m in manifest["members"]] == [True, False]
    with pytest.raises(CheckpointError, match="no AR-DDPG member that passed"):
        load_ensemble(tmp_path / "ens")
    _, members = load_ensemble(tmp_path / "ens", kept_only=False)
    assert [m.alpha for m in members] == [0.1]
    _, members, warning = load_kept_members(tmp_path / "ens")
    assert [m.alpha for m in members] == [0.1]
    assert "no AR-DDPG member" in warning and "using all 1 trained members" in warning
