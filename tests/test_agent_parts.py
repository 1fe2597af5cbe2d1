"""Building blocks of the off-policy core: replay buffer, normaliser, networks."""

import numpy as np
import pytest
import torch

from skyshield.agents import Actor, Critic, ReplayBuffer, RunningNormalizer


def test_replay_buffer_wraps_and_samples_deterministically():
    buffer = ReplayBuffer(capacity=5, obs_dim=2, act_dim=1)
    for k in range(3):  # 3 batches of 2 transitions: the first one is overwritten
        obs = np.array([[k, 0], [k, 1]], dtype=np.float32)
        buffer.add(obs, [[k], [k]], [k, k + 0.5], obs + 10, [0, 1])
    assert len(buffer) == 5 and buffer.position == 1
    state = buffer.state_dict()
    assert state["rewards"].tolist() == [0.5, 1.0, 1.5, 2.0, 2.5]  # oldest first
    a = buffer.sample(8, np.random.default_rng(0))
    b = buffer.sample(8, np.random.default_rng(0))
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))
    assert a.obs.shape == (8, 2) and a.terminated.dtype == torch.float32
    assert torch.equal(a.next_obs, a.obs + 10)
    copy = ReplayBuffer(capacity=5, obs_dim=2, act_dim=1)
    copy.load_state_dict(state)
    assert np.array_equal(copy.state_dict()["obs"], state["obs"])
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(3, 2, 1).sample(1, np.random.default_rng(0))


def test_normalizer_matches_batch_statistics_and_round_trips():
    rng = np.random.default_rng(1)
    data = rng.normal(3.0, 2.0, size=(1000, 4))
    norm = RunningNormalizer(4)
    for chunk in np.array_split(data, 7):
        norm.update(chunk)
    assert np.allclose(norm.mean, data.mean(axis=0)) and np.allclose(norm.var, data.var(axis=0))
    z = norm.normalize(data)
    assert np.allclose(z.mean(axis=0), 0, atol=1e-5) and np.allclose(z.std(axis=0), 1, atol=1e-4)
    assert np.abs(norm.normalize(np.full(4, 1e9))).max() == norm.clip
    other = RunningNormalizer(4)
    other.load_state_dict(norm.state_dict())
    assert np.array_equal(other.normalize(data), z)
    with pytest.raises(ValueError, match="non-finite"):
        norm.update(np.array([[np.nan, 0, 0, 0]]))
    with pytest.raises(ValueError, match="dimension"):
        RunningNormalizer(3).load_state_dict(norm.state_dict())


def test_networks_have_the_paper_shape_and_bounded_actions():
    actor, critic = Actor(9, 3), Critic(9, 3)
    hidden = [m.out_features for m in actor.net if isinstance(m, torch.nn.Linear)]
    assert hidden == [128, 128, 128, 3]
    obs = torch.randn(16, 9) * 100
    action = actor(obs)
    assert action.shape == (16, 3) and action.abs().max() <= 1.0
    assert critic(obs, action).shape == (16,)
