"""Training runs as a user starts them: every agent, determinism, resume, learning, files."""

import csv
import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from skyshield.agents.algorithms import ALGORITHMS, make_spec
from skyshield.agents.policy import AGENT_FORMAT, TrainedAgent
from skyshield.agents.trainer import Callback, train
from skyshield.config import PRESETS
from skyshield.errors import CheckpointError
from skyshield.rollout import rollout
from skyshield.testing import tensor_file

SMOKE = PRESETS["smoke"]


def _tensors(directory):
    return load_file(str(tensor_file(directory / "agent", AGENT_FORMAT)))


def test_every_algorithm_trains_saves_loads_and_flies(tmp_path):
    specs = [
        make_spec(name, 0) if not info.uses_alpha or info.default_alpha else make_spec(name, 0, 0.2)
        for name, info in ALGORITHMS.items()
    ]
    dirs = [tmp_path / s.name for s in specs]
    results = train(specs, SMOKE, dirs)
    obs = np.random.default_rng(0).normal(size=(4, 9))
    for spec, result, d in zip(specs, results, dirs, strict=True):
        assert len(result.episodes) == SMOKE.episodes
        phases = [r["phase"] for r in result.episodes]
        assert phases.count("exploration") == SMOKE.exploration_episodes
        assert result.agent.progress["updates"] > 0
        assert len(result.evaluation) == SMOKE.eval_episodes
        for name in (
            "agent.json",
            "config.json",
            "episodes.csv",
            "evaluation.csv",
            "checkpoint/state.json",
        ):
            assert (d / name).is_file(), name
        assert len(list(d.glob("agent-*.safetensors"))) == 1  # no superseded file left
        assert len(list((d / "checkpoint").glob("state-*.safetensors"))) == 1
        loaded = TrainedAgent.load(d)
        assert loaded.spec == spec
        assert np.array_equal(loaded.predict(obs), result.agent.predict(obs))
        assert all(torch.isfinite(t).all() for t in _tensors(d).values())
        assert (loaded.adversary is None) == (spec.alpha == 0)
        episodes, _ = rollout(loaded, "train", [1, 2])
        assert all(np.isfinite(e.total_reward) for e in episodes)


def test_same_seed_same_weights_different_seed_different_weights(tmp_path):
    config = SMOKE.replace(episodes=7, exploration_episodes=5)
    runs = {}
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        train([make_spec("ar-ddpg", seed, 0.3)], config, [tmp_path / name])
        runs[name] = _tensors(tmp_path / name)
    assert all(torch.equal(runs["a"][k], runs["b"][k]) for k in runs["a"])
    assert not torch.equal(runs["a"]["actor.net.0.weight"], runs["c"]["actor.net.0.weight"])
    rows = [list(csv.reader((tmp_path / n / "episodes.csv").open())) for n in "ab"]
    drop_wall = [[r[:-1] for r in rows_] for rows_ in rows]
    assert drop_wall[0] == drop_wall[1]


def test_members_trained_together_match_members_trained_alone(tmp_path):
    config = SMOKE.replace(episodes=6, exploration_episodes=5, num_envs=1)
    # Every kind of member: the work only some need (PR-MDP's critic values, AdvDDPG's
    # perturbed observations and their random step sizes) must not touch the others.
    specs = [
        make_spec("ddpg", 1),
        make_spec("ar-ddpg", 2, 0.2),
        make_spec("pr-mdp", 3, 0.1),
        make_spec("adv-ddpg", 4),
    ]
    together = train(specs, config)
    for spec, joint in zip(specs, together, strict=True):
        (alone,) = train([spec], config)
        # Exploration: the same random streams; the sim agrees to rounding across batch sizes.
        assert [r["reward"] for r in alone.episodes[:5]] == pytest.approx(
            [r["reward"] for r in joint.episodes[:5]], rel=1e-9
        )
        a, b = alone.agent.actor.state_dict(), joint.agent.actor.state_dict()
        assert all(torch.allclose(a[k], b[k], atol=1e-4) for k in a)


class _Interrupt(Callback):
    def __init__(self, after: int):
        self.after = after

    def on_checkpoint(self, completed, members):
        if completed.min() >= self.after:
            raise KeyboardInterrupt


def test_resume_after_interruption_reproduces_the_uninterrupted_run(tmp_path):
    config = SMOKE.replace(
        episodes=8, exploration_episodes=3, num_envs=1, checkpoint_every=1, eval_episodes=1
    )
    spec = make_spec("ar-ddpg", 5, 0.2)
    train([spec], config, [tmp_path / "full"])
    with pytest.raises(KeyboardInterrupt):
        train([spec], config, [tmp_path / "cut"], callbacks=[_Interrupt(after=5)])
    state = json.loads((tmp_path / "cut" / "checkpoint" / "state.json").read_text())
    assert state["counters"]["completed"] == 5 and not (tmp_path / "cut" / "agent.json").exists()
    (resumed,) = train([spec], config, [tmp_path / "cut"], resume=True)
    assert [r["episode"] for r in resumed.episodes] == list(range(8))
    full, cut = _tensors(tmp_path / "full"), _tensors(tmp_path / "cut")
    assert all(torch.equal(full[k], cut[k]) for k in full)  # bit for bit
    with pytest.raises(Exception, match="already holds a training run"):
        train([spec], config, [tmp_path / "cut"])


def test_a_checkpoint_from_before_update_dtype_resumes_and_a_bfloat16_run_refuses_it(tmp_path):
    config = SMOKE.replace(episodes=6)
    spec = make_spec("ddpg", 0)
    with pytest.raises(KeyboardInterrupt):
        train([spec], config, [tmp_path / "run"], callbacks=[_Interrupt(after=2)])
    state = tmp_path / "run" / "checkpoint" / "state.json"
    meta = json.loads(state.read_text())
    del meta["config"]["update_dtype"]  # as a checkpoint written before the field existed
    state.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r"different config.*update_dtype"):
        train([spec], config.replace(update_dtype="bfloat16"), [tmp_path / "run"], resume=True)
    (result,) = train([spec], config, [tmp_path / "run"], resume=True)
    assert len(result.episodes) == 6


def test_resume_refuses_a_different_config(tmp_path):
    config = SMOKE.replace(episodes=6)
    spec = make_spec("ddpg", 0)
    with pytest.raises(KeyboardInterrupt):
        train([spec], config, [tmp_path / "run"], callbacks=[_Interrupt(after=2)])
    with pytest.raises(Exception, match=r"different config.*gamma"):
        train([spec], config.replace(gamma=0.9), [tmp_path / "run"], resume=True)
    with pytest.raises(Exception, match="no checkpoint"):
        train([spec], config, [tmp_path / "elsewhere"], resume=True)


class _RandomActions:
    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)

    def predict(self, obs, deterministic=True):
        return self.rng.uniform(-1, 1, size=(np.atleast_2d(obs).shape[0], 3))


def test_short_demo_ddpg_beats_random_actions_on_the_training_scenario():
    config = PRESETS["demo"].replace(episodes=20, exploration_episodes=5, eval_episodes=0)
    (result,) = train([make_spec("ddpg", 0)], config)
    seeds = list(range(5000, 5030))
    learned, _ = rollout(result.agent, "train", seeds)
    random, _ = rollout(_RandomActions(0), "train", seeds)
    learned_mean = np.mean([e.total_reward for e in learned])
    random_mean = np.mean([e.total_reward for e in random])
    assert learned_mean > random_mean + 3.0, (learned_mean, random_mean)


def test_tensorboard_events_and_progress_bar(tmp_path, capsys):
    config = SMOKE.replace(episodes=6, tensorboard=True)
    train([make_spec("ddpg", 0)], config, [tmp_path / "run"], progress=True)
    assert list((tmp_path / "run" / "tb").glob("events.out.tfevents.*"))
    assert "reward=" in capsys.readouterr().err


def test_a_population_member_without_a_checkpoint_starts_afresh_on_resume(tmp_path):
    config = SMOKE.replace(episodes=6, exploration_episodes=3, num_envs=1, eval_episodes=1)
    specs = [make_spec("ddpg", 2), make_spec("ar-ddpg", 2, 0.2)]
    train(specs, config, [tmp_path / "full" / s.name for s in specs])
    cut = [tmp_path / "cut" / s.name for s in specs]
    with pytest.raises(KeyboardInterrupt):
        train(specs, config, cut, callbacks=[_Interrupt(after=3)])
    shutil.rmtree(cut[1] / "checkpoint")  # as if killed before its first checkpoint
    train(specs, config, cut, resume=True)
    for spec in specs:  # members resumed from different moments (one from scratch): bit for bit
        full, got = _tensors(tmp_path / "full" / spec.name), _tensors(tmp_path / "cut" / spec.name)
        assert all(torch.equal(full[k], got[k]) for k in full), spec.name
    for d in cut:
        shutil.rmtree(d / "checkpoint")
    with pytest.raises(Exception, match="no checkpoint"):
        train(specs, config, cut, resume=True)
