"""The compiled gradient steps (skyshield.agents.update_kernels) against autograd's."""

import numpy as np
import pytest
import torch

from skyshield import mlp_kernels
from skyshield.agents import update_kernels
from skyshield.agents.algorithms import make_spec
from skyshield.agents.population import Population, _KernelState
from skyshield.agents.stacked import critic_forward
from skyshield.config import PRESETS

CONFIG = PRESETS["smoke"].replace(hidden=(32, 32, 32), batch_size=16)
#: One member of every kind: DDPG, AR-DDPG (SGLD, averaging), PR-MDP, NR-MDP, AdvDDPG.
MEMBERS = (("ddpg", None, 0), ("ar-ddpg", 0.3, 1), ("pr-mdp", 0.2, 2), ("nr-mdp", 0.1, 3))
MEMBERS += (("adv-ddpg", None, 4),)


def _filled(members, config=CONFIG, seed=0):
    pop = Population([make_spec(a, s, alpha) for a, alpha, s in members], config)
    rng = np.random.default_rng(seed)
    p, rows = len(members), 200
    obs = rng.normal(size=(p, rows, 9))
    pop.normalizer.update(obs)
    terminated = (rng.random((p, rows)) < 0.1).astype(float)
    pop.buffer.add(
        obs, rng.uniform(-1, 1, (p, rows, 3)), rng.normal(size=(p, rows)), obs[:, ::-1], terminated
    )
    return pop


@pytest.fixture
def kernel_calls(monkeypatch):
    """How often each compiled gradient ran."""
    calls = {"critic": 0, "players": 0}

    def spy(name, function):
        def counted(*args, **kwargs):
            calls[name] += 1
            return function(*args, **kwargs)

        return counted

    monkeypatch.setattr(
        update_kernels, "critic_gradient", spy("critic", update_kernels.critic_gradient)
    )
    monkeypatch.setattr(
        update_kernels, "player_gradients", spy("players", update_kernels.player_gradients)
    )
    return calls


def _close(ours, reference):
    scale = float(reference.abs().max())
    assert scale > 0
    assert float((ours - reference).abs().max()) <= 2e-5 * scale


def test_the_compiled_gradients_equal_autograds_for_every_kind_of_member():
    pop = _filled(MEMBERS)
    with torch.no_grad():  # actions away from 0, where tanh's derivative is not 1
        for net in (pop.actor, pop.adversary, pop.actor_target, pop.adversary_target):
            net.params[-2].mul_(300.0)
        pop.actor_inner.copy_(pop.actor)
        pop.adversary_inner.copy_(pop.adversary)
    for _ in range(3):  # targets and averaged copies apart from the online nets
        pop.update(np.ones(len(MEMBERS), dtype=bool))
    with torch.no_grad():
        assert pop.adversary_inner(torch.randn(5, 64, 9)).abs().mean() > 0.1
    z, actions, rewards, z_next, terminated, _ = pop._normalised_batch(None)
    state = _KernelState(pop)
    members = np.arange(len(MEMBERS))
    flags = (state.alpha, state.probabilistic, state.has_adversary)

    y = pop.critic_targets(rewards, z_next, terminated)
    loss = ((critic_forward(pop.critic, z, actions) - y) ** 2).mean(dim=1)
    critic_grad = pop.critic.flat_grad(torch.autograd.grad(loss.sum(), pop.critic.params))
    update_kernels.critic_gradient(
        state.critic, state.critic_target, state.actor_target, state.adversary_target,
        state.actor_widths, state.critic_widths, z.numpy(), actions.numpy(), rewards.numpy(),
        z_next.numpy(), terminated.numpy(), members, *flags, CONFIG.gamma,
        state.critic_grad.numpy(), state.critic_loss,
    )  # fmt: skip
    _close(state.critic_grad, critic_grad)
    _close(torch.from_numpy(state.critic_loss), loss.detach())

    j = pop.player_objective(z)
    actor, adversary = pop.actor_inner, pop.adversary_inner
    grads = torch.autograd.grad(j.sum(), actor.params + adversary.params)
    n = len(actor.params)
    update_kernels.player_gradients(
        state.critic, state.actor, state.adversary, state.actor_widths, state.critic_widths,
        z.numpy(), members, *flags, state.actor_grad.numpy(), state.adversary_grad.numpy(),
        state.objective,
    )  # fmt: skip
    _close(state.actor_grad, -actor.flat_grad(grads[:n]))  # the agent's gradient of −J
    with_adversary = pop.has_adversary
    assert with_adversary.tolist() == [False, True, True, True, False]
    _close(state.adversary_grad[with_adversary], adversary.flat_grad(grads[n:])[with_adversary])
    assert not state.adversary_grad[~with_adversary].any()  # never computed
    _close(torch.from_numpy(state.objective), j.detach())


def test_float32_updates_take_the_kernels_and_others_do_not(kernel_calls):
    pop = _filled(MEMBERS[:2])
    assert pop.compiled()
    pop.update(np.ones(2, dtype=bool))
    assert kernel_calls == {"critic": 1, "players": 1}
    # load(), when the population was made, compiled the argument types updates pass
    parallel = update_kernels.threads(2) > 1
    for name in ("critic", "player"):
        kernel = getattr(update_kernels, f"_{name}_{'parallel' if parallel else 'serial'}")
        assert len(kernel.signatures) == 1
    with mlp_kernels.disabled():
        assert not pop.compiled()
        pop.update(np.ones(2, dtype=bool))
    bf16 = _filled(MEMBERS[:2], config=CONFIG.replace(update_dtype="bfloat16"))
    assert not bf16.compiled()
    bf16.update(np.ones(2, dtype=bool))
    assert kernel_calls == {"critic": 1, "players": 1}


def test_a_compiled_member_updates_bit_for_bit_as_it_does_alone_and_masked_ones_stay():
    crowd = _filled(MEMBERS)
    masks = [np.ones(5, bool), np.array([1, 0, 1, 0, 1], bool), np.ones(5, bool)]
    before = {name: net.flat.clone() for name, net in crowd.networks().items()}
    crowd.update(masks[1])
    for name, net in crowd.networks().items():  # members 1 and 3 did not move
        assert torch.equal(net.flat[[1, 3]], before[name][[1, 3]]), name
    for mask in (masks[0], masks[2]):
        crowd.update(mask)
    assert crowd.compiled()
    for m, member in enumerate(MEMBERS):
        alone = _filled((member,))
        # the single member's replay and normaliser are its rows of the crowd's
        alone.buffer.load_member_state(0, crowd.buffer.member_state(m))
        alone.normalizer.load_state_dict(
            {k: v[m : m + 1] for k, v in crowd.normalizer.state_dict().items()}
        )
        for mask in masks:
            if mask[m]:
                alone.update(np.ones(1, dtype=bool))
        for name, net in alone.networks().items():
            assert torch.equal(net.flat[0], crowd.networks()[name].flat[m]), (member, name)


def test_members_spread_over_threads_update_bit_for_bit_as_on_one():
    threads = torch.get_num_threads()
    pops = {n: _filled(MEMBERS) for n in (1, 2)}
    try:
        for _ in range(2):
            for n, pop in pops.items():
                torch.set_num_threads(n)
                assert update_kernels.threads(len(MEMBERS)) == n
                pop.update(np.ones(len(MEMBERS), dtype=bool))
    finally:
        torch.set_num_threads(threads)
    for name, net in pops[1].networks().items():
        assert torch.equal(net.flat, pops[2].networks()[name].flat), name


def test_the_langevin_draws_reach_the_sgld_kernels_contiguous():
    """Each noisy member draws one row over both players' parameters from its own generator;
    each network's block of it is handed to the SGLD kernels as a contiguous array (on a
    column block of the wider draw their loop does not vectorise)."""
    crowd = _filled(MEMBERS)
    like = [crowd.actor_inner.flat, crowd.adversary_inner.flat]
    sizes = [t.shape[1] for t in like]
    generators = [g.clone_state() for g in crowd.noise_generators]
    mask = torch.tensor([True, True, False, True, True])
    blocks = crowd._noise(like, mask)
    assert blocks is not None and [b.shape for b in blocks] == [t.shape for t in like]
    assert all(b.is_contiguous() for b in blocks)
    noisy = 0
    for m, generator in enumerate(generators):
        if mask[m] and crowd.psi[m] > 0:
            expected = torch.empty(sum(sizes)).normal_(generator=generator).split(sizes)
            noisy += 1
        else:  # no noise, or not drawn: still the rows' zeros
            expected = [torch.zeros(n) for n in sizes]
        for block, row in zip(blocks, expected, strict=True):
            assert torch.equal(block[m], row), m
    assert noisy >= 1
