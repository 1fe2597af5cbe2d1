"""Attacks: budgets, effect on a trained toy critic, closed forms, spoofing, the wrapper."""

import numpy as np
import pytest
import torch

from skyshield.agents import TrainedAgent, make_spec, train
from skyshield.attacks import (
    AttackedPolicy,
    FGSMAttack,
    FrankWolfeAttack,
    GNSSSpoofing,
    PGDAttack,
    UniformNoiseAttack,
    actor_loss_gradient,
    make_attack,
)
from skyshield.config import PRESETS
from skyshield.envs.simulator import DeconflictionSim
from skyshield.errors import ConfigError
from skyshield.policies import FixedIFDSPlanner
from skyshield.rollout import rollout


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    config = PRESETS["smoke"].replace(episodes=8, exploration_episodes=5, hidden=(32, 32))
    (result,) = train([make_spec("ddpg", 0)], config)
    return result.agent


@pytest.fixture(scope="module")
def states():
    return np.random.default_rng(0).normal(size=(64, 9)) * np.array(
        [5, 5, 1, 3, 3, 1, 0.3, 0.3, 0.1]
    )


def _q(agent, obs):
    with torch.no_grad():
        z = agent.normalize(torch.from_numpy(obs).float())
        return agent.critic(z, agent.actor(z)).numpy()


def _q_true_state(agent, obs, obs_adv):
    with torch.no_grad():
        z = agent.normalize(torch.from_numpy(obs).float())
        z_adv = agent.normalize(torch.from_numpy(obs_adv).float())
        return agent.critic(z, agent.actor(z_adv)).numpy()


@pytest.mark.parametrize(
    "attack",
    [
        FrankWolfeAttack(1.0),
        FrankWolfeAttack(1.0, momentum=0.9),
        PGDAttack(1.0, steps=20),
        FGSMAttack(1.0),
        UniformNoiseAttack(1.0),
    ],
)
def test_every_attack_stays_within_budget(agent, states, attack):
    adv = attack.perturb(states, agent)
    delta = (adv - states) / agent.obs_std.numpy()
    assert np.abs(delta).max() <= attack.eps * (1 + 1e-5)
    assert adv.shape == states.shape and np.isfinite(adv).all()


@pytest.mark.parametrize(
    "attack", [FrankWolfeAttack(1.0), PGDAttack(1.0, steps=20), FGSMAttack(1.0)]
)
def test_gradient_attacks_lower_q(agent, states, attack):
    clean = _q(agent, states)
    attacked = _q_true_state(agent, states, attack.perturb(states, agent))
    assert attacked.mean() < clean.mean()


def test_frank_wolfe_with_one_step_is_its_closed_form(agent, states):
    attack = FrankWolfeAttack(0.7, steps=1, seed=3)
    z = agent.normalize(torch.from_numpy(states).float())
    start = 2 * 0.7 * (torch.rand(z.shape, generator=torch.Generator().manual_seed(3)) - 0.5)
    expected = 0.7 * torch.sign(actor_loss_gradient(agent, z, start))  # F_0 = c/c = 1
    assert torch.allclose(attack.delta(agent, z), expected)


@pytest.mark.parametrize("eps,c", [(0.7, 2.0), (1.3, 1.7)])
def test_frank_wolfe_is_algorithm_2_bit_for_bit(agent, states, eps, c):
    """The in-place update is the out-of-place δ ← F·ε·sign(g) + (1 − F)·δ of Algorithm 2
    exactly, over several iterations and budgets that are not powers of two."""
    attack = FrankWolfeAttack(eps, steps=6, c=c, seed=5)
    z = agent.normalize(torch.from_numpy(states).float())
    delta = 2 * eps * (torch.rand(z.shape, generator=torch.Generator().manual_seed(5)) - 0.5)
    for k in range(6):
        f = c / (k + c)
        delta = f * (eps * torch.sign(actor_loss_gradient(agent, z, delta))) + (1 - f) * delta
    assert torch.equal(attack.delta(agent, z), delta)


def test_attacks_are_deterministic_per_seed(agent, states):
    a = PGDAttack(1.0, steps=5, seed=1).perturb(states, agent)
    b = PGDAttack(1.0, steps=5, seed=1).perturb(states, agent)
    assert np.array_equal(a, b)


def test_spoofing_changes_only_the_perceived_position():
    for mode in ("constant", "drift"):
        spoofed = DeconflictionSim.from_options("test", 4, sensor=GNSSSpoofing(mode, seed=1))
        clean = DeconflictionSim.from_options("test", 4)
        rngs = lambda: [np.random.default_rng(k) for k in range(4)]  # noqa: E731
        spoofed.reset(np.ones(4, bool), rngs())
        clean.reset(np.ones(4, bool), rngs())
        bias = spoofed.believed_position - spoofed.position
        assert np.allclose(spoofed.position, clean.position)  # same true start
        assert np.allclose(spoofed.obstacle_centres, clean.obstacle_centres)
        if mode == "constant":  # U(0.04, 0.06) per axis
            assert ((bias >= 0.04 - 1e-12) & (bias <= 0.06 + 1e-12)).all()
        else:  # a first drift step of at most 0.06 per axis along the hijack direction
            assert (np.linalg.norm(bias, axis=1) > 0).all()
            assert (np.linalg.norm(bias, axis=1) <= 0.06 * np.sqrt(3) + 1e-12).all()
    sensor = GNSSSpoofing("drift", seed=0)
    sensor.reset(np.ones(1, bool))
    first = sensor.measure(np.zeros((1, 3))) - 0
    later = [sensor.measure(np.zeros((1, 3))) for _ in range(9)][-1]
    assert np.linalg.norm(later) > 5 * np.linalg.norm(first)  # the drift accumulates


def test_attacked_policy_works_in_rollouts_and_needs_a_target_for_white_box(agent):
    attacked = AttackedPolicy(agent, PGDAttack(2.0, steps=5))
    results, _ = rollout(attacked, "test", [0, 1])
    assert all(np.isfinite(r.total_reward) for r in results)

    class Gradientless:  # reads its observation but has no networks
        def predict(self, obs, deterministic=True):
            return np.tanh(np.asarray(obs)[..., :3])

    with pytest.raises(ConfigError, match="surrogate"):
        AttackedPolicy(Gradientless(), PGDAttack(1.0))
    # The planner ignores its observation: attacking it needs no target and changes nothing.
    untouched = AttackedPolicy(FixedIFDSPlanner(), PGDAttack(1.0))
    assert rollout(untouched, "test", [0, 1])[0] == rollout(FixedIFDSPlanner(), "test", [0, 1])[0]
    surrogate = AttackedPolicy(FixedIFDSPlanner(), PGDAttack(1.0, steps=2), target=agent)
    assert surrogate.predict(np.zeros(9)).shape == (3,)
    nan_rows = np.vstack([np.zeros(9), np.full(9, np.nan)])
    out = AttackedPolicy(FixedIFDSPlanner(), UniformNoiseAttack(1.0)).predict(nan_rows)
    assert np.isfinite(out).all()  # the planner's documented NaN behaviour, attack skipped


def test_attack_registry_and_bad_budgets():
    assert isinstance(make_attack("pgd", 1.0), PGDAttack)
    with pytest.raises(ConfigError, match="unknown attack"):
        make_attack("laser", 1.0)
    with pytest.raises(ConfigError, match="eps"):
        FGSMAttack(float("nan"))
    with pytest.raises(ConfigError, match="mode"):
        GNSSSpoofing("jam")


def test_trained_agent_round_trip_keeps_attacks_identical(agent, states, tmp_path):
    agent.save(tmp_path / "a")
    loaded = TrainedAgent.load(tmp_path / "a")
    assert np.array_equal(
        FGSMAttack(1.0).perturb(states, agent), FGSMAttack(1.0).perturb(states, loaded)
    )


def test_hand_written_gradient_equals_autograd(agent, states):
    from skyshield.attacks.gradient import _autograd_gradient

    z = agent.normalize(torch.from_numpy(states).float())
    delta = 0.3 * torch.randn(z.shape, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(
        actor_loss_gradient(agent, z, delta),
        _autograd_gradient(agent, z, delta),
        atol=1e-5,
        rtol=1e-4,
    )


def test_hand_written_gradient_follows_weights_updated_in_place(agent, states):
    """The layers cached for the hand-written gradient are rebuilt when a weight changes in
    place (an optimiser step): the gradient is that of the new weights."""
    import copy

    from skyshield.attacks.gradient import _autograd_gradient

    other = copy.deepcopy(agent)
    z = other.normalize(torch.from_numpy(states).float())
    delta = 0.3 * torch.randn(z.shape, generator=torch.Generator().manual_seed(1))
    before = actor_loss_gradient(other, z, delta)
    with torch.no_grad():
        for p in (*other.actor.parameters(), *other.critic.parameters()):
            p.mul_(1.5)
    after = actor_loss_gradient(other, z, delta)
    assert not torch.allclose(before, after)
    assert torch.allclose(after, _autograd_gradient(other, z, delta), atol=1e-5, rtol=1e-4)


def test_custom_attack_example_runs(capsys, monkeypatch):
    import runpy
    from pathlib import Path

    monkeypatch.setattr("sys.argv", ["custom_attack.py"])
    runpy.run_path(
        str(Path(__file__).parents[1] / "examples" / "custom_attack.py"), run_name="__main__"
    )
    assert "eps=9.0" in capsys.readouterr().out


def test_bad_spoofing_and_attack_cells():
    from skyshield.evaluation.harness import AttackSpec

    with pytest.raises(ConfigError, match="low ≤ high"):
        GNSSSpoofing(low=0.1, high=0.05)
    with pytest.raises(ConfigError, match="hijack_point"):
        GNSSSpoofing("drift", hijack_point=(1.0, 2.0))
    with pytest.raises(ConfigError, match="unknown attack"):
        AttackSpec("laser").validate()
    with pytest.raises(ConfigError, match="eps"):
        AttackSpec("pgd", float("nan")).validate()
    with pytest.raises(ConfigError, match="steps"):
        PGDAttack(1.0, steps=0)
    with pytest.raises(ConfigError, match="frank-wolfe"):
        FrankWolfeAttack(1.0, momentum=1.0)


def test_cached_layers_follow_in_place_weight_updates(agent, states):
    from skyshield.networks import mlp_layers

    z = agent.normalize(torch.from_numpy(states).float())
    delta = torch.zeros_like(z)
    before = actor_loss_gradient(agent, z, delta)
    assert mlp_layers(agent.actor) is mlp_layers(agent.actor)  # cached
    weight = agent.actor.net[0].weight
    with torch.no_grad():
        weight.mul_(2.0)
    try:
        assert torch.equal(mlp_layers(agent.actor)[0][0], weight)
        assert not torch.allclose(actor_loss_gradient(agent, z, delta), before)
    finally:
        with torch.no_grad():
            weight.div_(2.0)


def test_an_attacked_policy_spends_no_attack_on_finished_episodes(agent, states):
    seen = []

    class Recorder:
        def predict(self, obs, deterministic=True):
            seen.append(np.array(obs))
            return agent.predict(obs)

    attacked = AttackedPolicy(Recorder(), PGDAttack(1.0, steps=3, seed=0), target=agent)
    live = np.arange(len(states)) % 2 == 0
    attacked.set_live(live)
    attacked.predict(states)
    assert np.array_equal(seen[-1][~live], states[~live])  # finished: as observed
    assert not np.allclose(seen[-1][live], states[live])  # running: perturbed
    attacked.reset(len(states))  # a new rollout forgets the mask
    attacked.predict(states)
    assert not np.allclose(seen[-1][~live], states[~live])
