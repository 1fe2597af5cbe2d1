"""Building blocks of the off-policy core: replay buffer, normaliser, networks."""

import numpy as np
import pytest
import torch

from skyshield.agents import Actor, Critic, ReplayBuffer, RunningNormalizer
from skyshield.networks import actor_actions


def _same(a, b) -> bool:
    """Two sampled batches hold the same tensors (and the same missing fields)."""
    return all((x is None and y is None) or torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_replay_buffer_wraps_and_samples_deterministically():
    buffer = ReplayBuffer(capacity=5, obs_dim=2, act_dim=1, members=2)
    for k in range(3):  # 3 batches of 2 transitions per member: the first one is overwritten
        obs = np.array([[[k, 0], [k, 1]], [[-k, 0], [-k, 1]]], dtype=np.float32)
        buffer.add(obs, np.full((2, 2, 1), k), [[k, k + 0.5], [k, k]], obs + 10, [[0, 1], [0, 0]])
    assert buffer.size.tolist() == [5, 5] and buffer.position.tolist() == [1, 1]
    state = buffer.member_state(0)
    assert state["rewards"].tolist() == [2.5, 0.5, 1.0, 1.5, 2.0]  # storage order
    assert state["position"].tolist() == [1]
    a = buffer.sample(8, [np.random.default_rng(0), np.random.default_rng(1)])
    b = buffer.sample(8, [np.random.default_rng(0), np.random.default_rng(1)])
    assert _same(a, b) and a.costs is None  # a buffer without costs samples none
    assert a.obs.shape == (2, 8, 2) and a.terminated.dtype == torch.float32
    assert torch.equal(a.next_obs, a.obs + 10)
    assert (a.obs[1, :, 0] <= 0).all() and (a.obs[0, :, 0] >= 0).all()  # own slices only
    copy = ReplayBuffer(capacity=5, obs_dim=2, act_dim=1, members=2)
    copy.load_member_state(0, buffer.member_state(0))
    copy.load_member_state(1, buffer.member_state(1))
    assert copy.size.tolist() == [5, 5] and copy.position.tolist() == [1, 1]
    c = copy.sample(8, [np.random.default_rng(0), np.random.default_rng(1)])
    assert _same(a, c)  # restored = same draws
    copy.add(obs, np.zeros((2, 2, 1)), np.zeros((2, 2)), obs, np.zeros((2, 2)))
    buffer.add(obs, np.zeros((2, 2, 1)), np.zeros((2, 2)), obs, np.zeros((2, 2)))
    assert np.array_equal(copy.rewards, buffer.rewards)  # and the same slots overwritten
    partial = ReplayBuffer(capacity=5, obs_dim=2, act_dim=1)
    with pytest.raises(ValueError, match="does not fit"):
        partial.load_member_state(
            0, {**buffer.member_state(0), "rewards": np.zeros(6, dtype=np.float32)}
        )
    with pytest.raises(ValueError, match="position 3"):
        half = {f: v[:2] for f, v in buffer.member_state(0).items() if f != "position"}
        partial.load_member_state(0, {**half, "position": np.array([3])})


def test_replay_buffer_mask_leaves_other_members_alone():
    buffer = ReplayBuffer(capacity=4, obs_dim=1, act_dim=1, members=3)
    ones = np.ones((3, 2, 1))
    buffer.add(
        ones, ones, np.ones((3, 2)), ones, np.zeros((3, 2)), mask=np.array([True, False, True])
    )
    assert buffer.size.tolist() == [2, 0, 2]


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
    with pytest.raises(ValueError, match="shape"):
        RunningNormalizer(3).load_state_dict(norm.state_dict())


def test_per_member_normalizer_matches_separate_ones_and_respects_the_mask():
    rng = np.random.default_rng(2)
    data = rng.normal(size=(2, 300, 3)) * np.array([[1.0], [5.0]])[:, :, None]
    stacked, singles = RunningNormalizer(3, members=2), [RunningNormalizer(3) for _ in range(2)]
    for chunk in np.array_split(np.arange(300), 5):
        stacked.update(data[:, chunk])
        for m in range(2):
            singles[m].update(data[m, chunk])
    for m in range(2):
        assert np.allclose(stacked.member(m).mean, singles[m].mean)
        assert np.allclose(stacked.member(m).var, singles[m].var)
    before = stacked.state_dict()
    stacked.update(data[:, :10] + 100, mask=np.array([False, True]))
    assert np.array_equal(stacked.mean[0], before["mean"][0])
    assert not np.array_equal(stacked.mean[1], before["mean"][1])


def test_networks_have_the_paper_shape_and_bounded_actions():
    actor, critic = Actor(9, 3), Critic(9, 3)
    hidden = [m.out_features for m in actor.net if isinstance(m, torch.nn.Linear)]
    assert hidden == [128, 128, 128, 3]
    obs = torch.randn(16, 9) * 100
    action = actor(obs)
    assert action.shape == (16, 3) and action.abs().max() <= 1.0
    assert critic(obs, action).shape == (16,)


def test_actor_actions_are_the_actors_forward_bit_for_bit():
    torch.manual_seed(0)
    actor = Actor(9, 3)
    for rows in (1, 7, 256):
        z = torch.randn(rows, 9) * 3
        with torch.no_grad():
            expected = actor(z)
        assert torch.equal(actor_actions(actor, z), expected)
    with torch.no_grad():  # an in-place update: the cached layers are read again
        actor.net[0].weight.mul_(1.5)
        expected = actor(z)
    assert torch.equal(actor_actions(actor, z), expected)

    class Scaled(Actor):  # another forward: called as it is
        def forward(self, obs):
            return 0.5 * super().forward(obs)

    scaled = Scaled(9, 3)
    with torch.no_grad():
        assert torch.equal(actor_actions(scaled, z), scaled(z))
        assert not torch.equal(actor_actions(scaled, z), Actor.forward(scaled, z))
    assert not actor_actions(actor, z).requires_grad

    seen = []  # a forward hook, on the actor or on one of its layers, still runs
    for module in (actor, actor.net[2]):
        handle = module.register_forward_hook(lambda *args: seen.append(1))
        actor_actions(actor, z)
        handle.remove()
    assert len(seen) == 2
    actor_actions(actor, z)
    assert len(seen) == 2
