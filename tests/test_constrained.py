"""Constrained training: Lagrange multipliers, cost critics, checkpoints, bad limits."""

import json

import numpy as np
import pytest
import torch

from skyshield.agents.algorithms import ALGORITHMS, make_spec
from skyshield.agents.checkpoint import read_checkpoint
from skyshield.agents.lagrange import LagrangeMultiplier
from skyshield.agents.population import Population
from skyshield.agents.trainer import STATE_FORMAT, Callback, train
from skyshield.cli import main
from skyshield.config import PRESETS, TrainConfig, resolve_config
from skyshield.errors import ConfigError

RULES = ("lagrangian", "pid-lagrangian")


def _multiplier(rule: str, limit: float = 0.3) -> LagrangeMultiplier:
    return LagrangeMultiplier(1, rule, limit, lr=0.05, gains=(0.05, 0.02, 0.0))


@pytest.mark.parametrize("rule", RULES)
def test_multiplier_rises_over_the_limit_and_falls_under_it(rule):
    lam = _multiplier(rule)
    values = [lam.observe(0, 1.0) for _ in range(20)]  # cost 1.0 > 0.3
    assert np.all(np.diff(values) > 0)
    falling = [lam.observe(0, 0.0) for _ in range(400)]
    assert falling[0] < values[-1] and np.all(np.diff(falling) <= 0)
    assert falling[-1] == 0.0  # never negative: a slack constraint costs nothing


@pytest.mark.parametrize("rule", RULES)
def test_primal_dual_finds_the_known_solution_of_a_toy_constrained_problem(rule):
    """max −(x − 1)² s.t. x ≤ 0.3 (cost x): KKT gives x* = 0.3 and λ* = 2(1 − x*) = 1.4,
    the saddle point of ``(r − λ c)/(1 + λ)`` that gradient ascent on x and the multiplier's
    rule reach together."""
    lam, x = _multiplier(rule), 0.0
    for _ in range(2000):
        m = lam.value[0]
        x = float(np.clip(x + 0.05 * (2.0 * (1.0 - x) - m) / (1.0 + m), 0.0, 1.0))
        lam.observe(0, x)
    assert x == pytest.approx(0.3, abs=1e-6) and lam.value[0] == pytest.approx(1.4, abs=1e-6)


def _bandit(constraint: str, plays: int = 32, rounds: int = 700) -> tuple[float, float]:
    """A one-step toy env: reward a₀, and a₀ > 0.5 is a forbidden region (cost 1), at most
    20% of the exploring plays (noise N(0, 0.2)) may enter. Returns the trained agent's mean
    a₀ and the share of its (noise-free) plays in the forbidden region."""
    config = TrainConfig(
        hidden=(32, 32),
        batch_size=64,
        buffer_size=8192,
        noise_mean=0.0,
        noise_std=0.2,
        constraint=constraint,
        cost_limit=0.2,
        lagrange_lr=0.1,
    )
    pop = Population([make_spec("ddpg", 3)], config)
    rng = np.random.default_rng(0)
    explore = np.zeros((1, plays), dtype=bool)
    for _ in range(rounds):
        obs = rng.normal(size=(1, plays, 9))
        pop.normalizer.update(obs)
        actions = pop.act(obs, explore)
        cost = (actions[..., 0] > 0.5).astype(float)
        pop.buffer.add(
            obs,
            actions,
            actions[..., 0],
            obs,
            np.ones((1, plays)),
            costs=cost if pop.constrained else None,
        )
        if pop.buffer.size[0] >= config.batch_size:
            pop.update(np.ones(1, dtype=bool))
        if pop.multiplier is not None:
            pop.multiplier.observe(0, float(cost.mean()))  # one episode: this round's plays
    obs = rng.normal(size=(1, 256, 9))
    a0 = pop.act(obs, np.zeros((1, 256), dtype=bool), explore=False)[0, :, 0]
    return float(a0.mean()), float((a0 > 0.5).mean())


def test_a_constrained_agent_avoids_a_forbidden_region_the_unconstrained_one_enters():
    free_a0, free_share = _bandit("none")
    safe_a0, safe_share = _bandit("lagrangian")
    assert free_a0 > 0.8 and free_share > 0.9  # the reward alone drives a₀ up to 1
    # The constrained optimum: P(a₀ + N(0, 0.2) > 0.5) = 0.2 at a₀ = 0.5 − 0.84 · 0.2 ≈ 0.33.
    assert safe_share == 0.0 and safe_a0 == pytest.approx(0.33, abs=0.08)


class _Interrupt(Callback):
    def __init__(self, after: int):
        self.after = after

    def on_checkpoint(self, completed, members):
        if completed.min() >= self.after:
            raise KeyboardInterrupt


def _tensors(run) -> dict[str, torch.Tensor]:
    _, tensors = read_checkpoint(run / "checkpoint" / "state", STATE_FORMAT)
    return tensors


@pytest.mark.parametrize("rule", RULES)
def test_checkpoints_carry_the_multiplier_and_resume_exactly(tmp_path, rule):
    config = PRESETS["smoke"].replace(
        episodes=9,
        exploration_episodes=3,
        num_envs=1,
        eval_episodes=0,
        constraint=rule,
        cost_margin=2.0,
        cost_limit=2.0,
    )
    specs = [make_spec("ddpg", 4), make_spec("pr-mdp", 4, 0.2)]
    full = train(specs, config, [tmp_path / "full" / s.name for s in specs])
    with pytest.raises(KeyboardInterrupt):
        train(specs, config, [tmp_path / "cut" / s.name for s in specs], callbacks=[_Interrupt(6)])
    state = json.loads((tmp_path / "cut" / "ddpg" / "checkpoint" / "state.json").read_text())
    assert state["multiplier"]["rule"] == rule and state["multiplier"]["episodes"] >= 3
    resumed = train(specs, config, [tmp_path / "cut" / s.name for s in specs], resume=True)
    for a, b, spec in zip(full, resumed, specs, strict=True):
        assert [r["multiplier"] for r in a.episodes] == [r["multiplier"] for r in b.episodes]
        assert a.episodes[-1]["multiplier"] > 0  # the costs did move it
        one, two = _tensors(tmp_path / "full" / spec.name), _tensors(tmp_path / "cut" / spec.name)
        assert {k for k in one if k.startswith("cost_critic")} >= {"cost_critic.0"}
        assert all(torch.equal(one[k], two[k]) for k in one)  # bit for bit


def test_every_member_kind_trains_constrained_in_one_population():
    config = PRESETS["smoke"].replace(
        episodes=8, eval_episodes=0, constraint="lagrangian", cost_margin=2.0, cost_limit=0.0
    )
    specs = [make_spec(a, 1, 0.2 if ALGORITHMS[a].uses_alpha else None) for a in ALGORITHMS]
    results = train(specs, config)
    for r in results:
        costs = [row["cost"] for row in r.episodes if row["phase"] == "exploitation"]
        assert sum(costs) > 0 and r.episodes[-1]["multiplier"] == pytest.approx(
            0.05 * sum(costs)  # limit 0: dual ascent adds η·cost per policy episode
        )


@pytest.mark.parametrize(
    "override, problem",
    [
        ("cost_limit=-1", "cost_limit must be a finite number ≥ 0"),
        ("cost_limit=nan", "cost_limit must be finite"),
        ("constraint='lagrange'", "constraint must be one of none, lagrangian, pid-lagrangian"),
        ("lagrange_lr=0", "lagrange_lr must be > 0"),
        ("pid_gains=[0.1, 0.01]", "pid_gains must be three gains"),
    ],
)
def test_a_bad_constraint_setting_gets_one_clear_error(override, problem):
    with pytest.raises(ConfigError, match=problem):
        resolve_config("smoke", overrides=[override])


def test_the_cli_refuses_a_bad_cost_limit_with_one_line(tmp_path, capsys):
    argv = ["train", "--algo", "ddpg", "--preset", "smoke", "--set", "cost_limit=-3"]
    assert main([*argv, "--out", str(tmp_path / "run"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cost_limit must be a finite number ≥ 0" in err
    assert not (tmp_path / "run").exists()  # nothing was started


def _constrained_population(seed: int = 0, cost_hidden=()) -> Population:
    config = PRESETS["smoke"].replace(
        hidden=(32, 32),
        batch_size=16,
        constraint="lagrangian",
        cost_margin=2.0,
        cost_hidden=cost_hidden,
    )
    specs = [make_spec("ddpg", 0), make_spec("ar-ddpg", 1, 0.3), make_spec("pr-mdp", 2, 0.2)]
    pop = Population(specs, config)
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(3, 200, 9))
    pop.normalizer.update(obs)
    pop.buffer.add(
        obs,
        rng.uniform(-1, 1, (3, 200, 3)),
        rng.normal(size=(3, 200)),
        obs[:, ::-1],
        (rng.random((3, 200)) < 0.1).astype(float),
        costs=(rng.random((3, 200)) < 0.3).astype(float),
    )
    assert pop.multiplier is not None
    pop.multiplier.value[:] = [0.0, 0.7, 2.5]
    return pop


@pytest.mark.parametrize("cost_hidden", [(), (8, 8, 8)])
def test_the_compiled_constrained_update_matches_the_torch_passes(cost_hidden):
    from skyshield import mlp_kernels

    compiled = _constrained_population(cost_hidden=cost_hidden)
    reference = _constrained_population(cost_hidden=cost_hidden)
    assert compiled.cost_critic is not None
    assert compiled.cost_critic.params[0].shape[-1] == (cost_hidden or (32,))[0]
    assert compiled.compiled()
    compiled.update(np.ones(3, dtype=bool))
    with mlp_kernels.disabled():
        reference.update(np.ones(3, dtype=bool))
    for name, net in compiled.networks().items():
        other = reference.networks()[name]
        assert torch.allclose(net.flat, other.flat, atol=1e-5), name
    for key in ("critic", "cost_critic", "actor"):
        assert compiled.last_losses[key] == pytest.approx(reference.last_losses[key], rel=1e-4)


def test_the_entropy_rule_and_the_meta_policy_work_over_constrained_members(tmp_path):
    from skyshield.agents.ensemble import build_ensemble, load_kept_members
    from skyshield.meta import build_meta_policy
    from skyshield.rollout import rollout

    config = PRESETS["smoke"].replace(
        constraint="pid-lagrangian", cost_margin=1.0, cost_limit=1.0, alphas=(0.1, 0.3)
    )
    manifest = build_ensemble(config, [0], tmp_path / "ens")
    assert [m["alpha"] for m in manifest["members"]] == [0.0, 0.1, 0.3]
    assert all(m["delta_h"] is not None for m in manifest["members"][1:])  # ΔH as before
    reference, members, _ = load_kept_members(tmp_path / "ens")
    assert reference.config.constraint == "pid-lagrangian"
    (episode,), _ = rollout(build_meta_policy(reference, members, seed=1), "test", [5])
    assert episode.steps > 0 and np.isfinite(episode.total_reward)


def test_a_cost_keeping_buffer_needs_costs_and_keeps_them_through_its_state():
    from skyshield.agents.buffer import ReplayBuffer

    buffer = ReplayBuffer(capacity=4, obs_dim=2, act_dim=1, members=1, costs=True)
    obs, zeros = np.ones((1, 3, 2)), np.zeros((1, 3))
    with pytest.raises(ValueError, match="keeps costs: pass them"):
        buffer.add(obs, np.zeros((1, 3, 1)), zeros, obs, zeros)
    buffer.add(obs, np.zeros((1, 3, 1)), zeros, obs, zeros, costs=[[1.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="keeps no costs"):
        ReplayBuffer(4, 2, 1).add(obs, np.zeros((1, 3, 1)), zeros, obs, zeros, costs=zeros)
    batch = buffer.sample(16, [np.random.default_rng(0)])
    assert batch.costs is not None and set(batch.costs.unique().tolist()) == {0.0, 1.0}
    copy = ReplayBuffer(capacity=4, obs_dim=2, act_dim=1, members=1, costs=True)
    copy.load_member_state(0, buffer.member_state(0))
    assert np.array_equal(copy.costs, buffer.costs)
    state = buffer.member_state(0)
    del state["costs"]
    with pytest.raises(ValueError, match="no 'costs' field"):
        copy.load_member_state(0, state)
